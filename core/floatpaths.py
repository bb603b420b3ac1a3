"""One float path on every x86-64 machine with AVX2 and FMA, so that a data stage writes the same
bytes on any of them.

The libraries that pick their kernels by CPU at load time round differently on different CPUs:
OpenBLAS (numpy's linear algebra: the board pose, the IK's Jacobian solves), OpenCV's
dispatched SIMD code (calibration, undistortion) and numpy's own (float64 sin, cos, exp on
AVX-512: the synthetic photos' ground truth). Measured here (docs/determinism.md): other BLAS
kernels move the calibration JSON's floats by up to 6e-10 (relative) and the IK table's joints by
up to 7e-8 rad; OpenCV without its dispatched code moves the distortion by 8e-6. `pin()` selects
OpenBLAS's Haswell kernels single-threaded and turns off OpenCV's and numpy's code for CPU features
past AVX2, before numpy or cv2 load (`pipeline/__init__.py` calls it, so every `python -m pipeline.<stage>`
runs pinned). On a CPU without AVX2 and FMA nothing is pinned: its bytes may differ within the
bounds above. `VISUOMOTOR_NATIVE_FLOATS=1` turns the pin off (each library's own choice).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, MutableMapping
from pathlib import Path

OPT_OUT = "VISUOMOTOR_NATIVE_FLOATS"
REQUIRED = frozenset({"avx2", "fma"})
# OpenCV's dispatched features past AVX2 (cv2.getCPUFeaturesLine() names) by /proc/cpuinfo flag
OPENCV_PAST_AVX2 = (("avx_vnni", "AVX_VNNI"), ("avx512f", "AVX512-SKX"), ("avx512_vnni", "AVX512-CLX"))
# numpy's (2.x) dispatched targets past AVX2 (NPY_DISABLE_CPU_FEATURES names) by /proc/cpuinfo flag:
# its float64 sin/cos/exp/log1p/tanh/arctan2 round otherwise on AVX-512 (docs/determinism.md)
NUMPY_PAST_AVX2 = (("avx512f", "X86_V4"), ("avx512_vbmi2", "AVX512_ICL"), ("avx512_fp16", "AVX512_SPR"))


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The CPU's feature flags (Linux; empty elsewhere)."""
    try:
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("flags"):
                return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def pinned_environment(flags: Iterable[str]) -> dict[str, str]:
    """The environment that selects the AVX2 float path on a CPU with `flags` ({} without AVX2/FMA)."""
    have = frozenset(flags)
    if not REQUIRED <= have:
        return {}
    env = {"OPENBLAS_CORETYPE": "Haswell", "OPENBLAS_NUM_THREADS": "1"}
    disable = [name for flag, name in OPENCV_PAST_AVX2 if flag in have]
    if disable:
        env["OPENCV_CPU_DISABLE"] = ",".join(disable)
    numpy_disable = [name for flag, name in NUMPY_PAST_AVX2 if flag in have]
    if numpy_disable:
        env["NPY_DISABLE_CPU_FEATURES"] = " ".join(numpy_disable)
    return env


def pin(environ: MutableMapping[str, str] = os.environ, flags: Iterable[str] | None = None) -> dict[str, str]:
    """Set the pinned environment (unless VISUOMOTOR_NATIVE_FLOATS is set); returns what it set.
    Takes effect only before numpy and cv2 are imported."""
    if environ.get(OPT_OUT, "") not in ("", "0"):
        return {}
    env = pinned_environment(cpu_flags() if flags is None else flags)
    environ.update(env)
    return env
