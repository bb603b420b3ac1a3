"""The training steps' convolution precision (params.yaml `train.precision`): float32, or bfloat16
autocast of the backbone, FPN and detection heads (model.network's `convolutions`), and with
`train.precision_scope` grounding of the grounded head's conv tower too."""

from __future__ import annotations

import torch

PRECISIONS = ("auto", "fp32", "bf16")


def native_bf16(device: torch.device) -> bool:
    """Whether `device` runs bfloat16 convolutions in hardware: a CUDA GPU that supports it, or a
    CPU with AVX512_BF16 or AMX that oneDNN may use (ONEDNN_MAX_CPU_ISA caps it). Elsewhere oneDNN
    emulates them, ~11 x slower than float32 (an AVX2 cap on an AVX-512 EPYC: 8.9 s/step)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    hardware = torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
    return bool(hardware and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def resolve_precision(name: str, device: torch.device) -> str:
    """fp32 or bf16: `auto` is bf16 where the device runs it natively (native_bf16), else fp32."""
    if name not in PRECISIONS:
        raise ValueError(f"precision {name!r}: expected one of {PRECISIONS}")
    if name == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    return name


def autocast_dtype(precision: str) -> torch.dtype | None:
    """The autocast dtype of a resolved precision (None: float32, no autocast)."""
    return {"fp32": None, "bf16": torch.bfloat16}[precision]
