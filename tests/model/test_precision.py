"""model.training.precision and the network's bfloat16 training convolutions (train.precision)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from model.network import build_model
from model.training.precision import PRECISIONS, autocast_dtype, native_bf16, resolve_precision
from pipeline.params.train import PRECISIONS as PARAMS_PRECISIONS
from tests.fixtures.imports import ROOT
from tests.model.test_model import _camera, batch, tiny

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

CPU = torch.device("cpu")


def test_precision_names_and_resolution() -> None:
    assert PRECISIONS == PARAMS_PRECISIONS  # params.yaml's check and the loop know the same names
    assert resolve_precision("fp32", CPU) == "fp32" and resolve_precision("bf16", CPU) == "bf16"
    assert resolve_precision("auto", CPU) == ("bf16" if native_bf16(CPU) else "fp32")
    assert autocast_dtype("fp32") is None and autocast_dtype("bf16") is torch.bfloat16
    with pytest.raises(ValueError, match="fp16"):
        resolve_precision("fp16", CPU)


def test_auto_never_picks_emulated_bf16() -> None:
    """With oneDNN capped at AVX2 (no bfloat16 instructions) auto is float32."""
    code = (
        "import torch; from model.training.precision import resolve_precision as r; "
        "print(r('auto', torch.device('cpu')))"
    )
    env = {**os.environ, "ONEDNN_MAX_CPU_ISA": "AVX2"}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "fp32"


def _conv_dtypes(model: torch.nn.Module) -> dict[str, torch.dtype]:
    """Output dtype of the first backbone conv, the first detection-head conv and the heads' outputs."""
    seen: dict[str, torch.dtype] = {}

    def hook(name: str):
        def record(_module, _inputs, out) -> None:  # returns None: the output stays as it is
            seen.setdefault(name, out.dtype)

        return record

    model.backbone.body.conv1.register_forward_hook(hook("backbone"))
    model.head.classification_head.cls_logits.register_forward_hook(hook("cls_head"))
    return seen


def test_bf16_training_steps_run_the_convolutions_in_bfloat16_and_evaluation_in_float32() -> None:
    torch.manual_seed(0)
    cfg = tiny(fusion="grounded", camera=True, norm="group", fpn_channels=32, loss_ground=1.0, replay=0)
    model = build_model(cfg).train()
    model.train_autocast = torch.bfloat16
    seen = _conv_dtypes(model)
    images, tokens, mask, targets, joints = batch()
    camera = _camera(2)
    target_boxes = torch.tensor([[10.0, 20.0, 60.0, 70.0], [100.0, 30.0, 140.0, 90.0]])
    losses, pred = model(images, tokens, mask, targets, joints, camera=camera, target_boxes=target_boxes)
    assert seen == {"backbone": torch.bfloat16, "cls_head": torch.bfloat16}
    assert all(v.dtype == torch.float32 and torch.isfinite(v) for v in losses.values())
    assert pred.dtype == torch.float32
    losses["total"].backward()
    conv = model.backbone.body.conv1.weight
    assert conv.dtype == torch.float32 and conv.grad is not None and conv.grad.dtype == torch.float32
    assert float(conv.grad.abs().sum()) > 0
    seen.clear()
    model.eval()
    with torch.no_grad():
        model(list(images), tokens, mask, camera=camera)
    assert seen == {"backbone": torch.float32, "cls_head": torch.float32}
