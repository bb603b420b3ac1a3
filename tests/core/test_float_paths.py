"""core.floatpaths: the data stages' processes use one float path on any AVX2 + FMA machine."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from core import floatpaths
from tests.fixtures.imports import ROOT

# numpy BLAS work whose last bits depend on the kernels (FMA or not, blocking): the kind of
# computation the board pose and the IK's Jacobian solves do
PROBE = """
import pipeline  # pins the float path before numpy loads, as `python -m pipeline.<stage>` does
import numpy as np
rng = np.random.default_rng(0)
a, b = rng.normal(size=(96, 96)), rng.normal(size=(96, 7))
print(np.linalg.solve(a @ a.T + np.eye(96), a @ b).tobytes().hex())
"""


def probe(**env: str) -> str:
    clean = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("OPENBLAS", "OPENCV_CPU", "NPY_DISABLE", floatpaths.OPT_OUT))
    }
    out = subprocess.run(
        [sys.executable, "-c", PROBE], cwd=ROOT, env={**clean, **env}, capture_output=True, text=True, check=True
    )
    return out.stdout.strip()


def test_the_pinned_environment_follows_the_cpu_flags() -> None:
    assert floatpaths.pinned_environment({"sse2", "avx"}) == {}  # no AVX2 / FMA: nothing to pin to
    avx2 = floatpaths.pinned_environment({"avx", "avx2", "fma"})
    assert avx2 == {"OPENBLAS_CORETYPE": "Haswell", "OPENBLAS_NUM_THREADS": "1"}
    avx512 = floatpaths.pinned_environment({"avx", "avx2", "fma", "avx512f", "avx512_vnni"})
    assert avx512["OPENCV_CPU_DISABLE"] == "AVX512-SKX,AVX512-CLX"
    assert avx512["NPY_DISABLE_CPU_FEATURES"] == "X86_V4"
    assert "NPY_DISABLE_CPU_FEATURES" not in avx2
    icl = floatpaths.pinned_environment({"avx2", "fma", "avx512f", "avx512_vbmi2"})
    assert icl["NPY_DISABLE_CPU_FEATURES"] == "X86_V4 AVX512_ICL"
    env: dict[str, str] = {floatpaths.OPT_OUT: "1"}
    assert floatpaths.pin(env, {"avx2", "fma"}) == {} and "OPENBLAS_CORETYPE" not in env
    env = {"OPENBLAS_CORETYPE": "Nehalem"}
    assert floatpaths.pin(env, {"avx2", "fma"})["OPENBLAS_CORETYPE"] == "Haswell" == env["OPENBLAS_CORETYPE"]


@pytest.mark.skipif(not floatpaths.REQUIRED <= floatpaths.cpu_flags(), reason="needs a CPU with AVX2 and FMA")
def test_other_blas_kernels_give_the_same_bytes_once_pinned() -> None:
    """OPENBLAS_CORETYPE=Nehalem stands in for a machine whose OpenBLAS picks other kernels."""
    here = probe()
    assert probe(OPENBLAS_CORETYPE="Nehalem") == here
    assert probe(OPENBLAS_CORETYPE="Sandybridge", OPENBLAS_NUM_THREADS="2") == here
    # the control: unpinned, the other kernels do round differently (else this test proves nothing)
    assert probe(OPENBLAS_CORETYPE="Nehalem", **{floatpaths.OPT_OUT: "1"}) != here


NUMPY_PROBE = """
import pipeline  # pins the float path before numpy loads
import numpy as np
x = np.random.default_rng(0).normal(size=4096) * 10
print(b"".join(f(x).tobytes() for f in (np.sin, np.cos, np.exp, np.log1p, np.tanh)).hex())
"""


@pytest.mark.skipif("avx512f" not in floatpaths.cpu_flags(), reason="needs a CPU with AVX-512")
def test_numpy_rounds_as_on_avx2_once_pinned() -> None:
    """On an AVX-512 CPU numpy's float64 transcendentals take its AVX2 kernels once pinned: the
    bytes of a process told to use no target past AVX2 (NPY_DISABLE_CPU_FEATURES=X86_V4, set by
    hand with the pin off), and other bytes than unpinned (the control)."""

    def run(**env: str) -> str:
        clean = {k: v for k, v in os.environ.items() if not k.startswith(("NPY_DISABLE", floatpaths.OPT_OUT))}
        out = subprocess.run(
            [sys.executable, "-c", NUMPY_PROBE], cwd=ROOT, env={**clean, **env}, capture_output=True, text=True
        )
        assert out.returncode == 0, out.stderr
        return out.stdout.strip()

    pinned = run()
    native = {floatpaths.OPT_OUT: "1"}
    assert pinned == run(**native, NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR")
    assert pinned != run(**native)
