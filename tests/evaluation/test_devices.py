"""Issue 20: `evaluate.device: cuda:0` on a machine without CUDA is a one-line params error
before any work (it was a traceback from torch)."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch

from core.params import ParamsError
from evaluation.devices import device_problem
from pipeline import evaluate as stage
from pipeline.params.all_sections import load_all_params

PARAMS = load_all_params(Path(__file__).resolve().parents[2] / "params.yaml")


def test_device_problem(monkeypatch):
    assert device_problem("cpu") is None and device_problem("auto") is None
    assert "not a device name" in str(device_problem("gpu"))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert device_problem("cuda:0") == "no CUDA device on this machine (torch.cuda.is_available() is false)"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert device_problem("cuda:0") is None
    assert device_problem("cuda:3") == "this machine has 1 CUDA device (cuda:0 to cuda:0)"


def test_evaluate_on_a_missing_cuda_device_is_one_line_before_any_work(monkeypatch, tmp_path):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    params = copy.deepcopy(PARAMS)
    params["evaluate"]["device"] = "cuda:0"
    nowhere = tmp_path / "missing"  # no model, no shards: the device is refused first
    with pytest.raises(ParamsError) as e:
        stage.run(params, nowhere, nowhere, nowhere, nowhere, nowhere, tmp_path / "reports", progress=False)
    assert str(e.value) == (
        "params.yaml: evaluate.device: 'cuda:0': no CUDA device on this machine "
        "(torch.cuda.is_available() is false); set auto or cpu"
    )
