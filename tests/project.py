"""The project's params.yaml, checked, and what the stages build from it: the one source of the
values the tests use (the code has no defaults for them)."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from pipeline.board import Board
from pipeline.noise import NoiseRanges
from pipeline.params.all_sections import load_all_params

REPO = Path(__file__).resolve().parents[1]
PARAMS = load_all_params(REPO / "params.yaml")
BOARD = Board.from_params(PARAMS["backgrounds"]["board"])
NOISE = NoiseRanges.from_params(PARAMS["render"]["noise"])


def train_params(**overrides: Any):
    """params.yaml's TrainParams with some fields replaced."""
    from pipeline.train import TrainParams

    return dataclasses.replace(TrainParams.from_params(PARAMS["train"]), **overrides)


def eval_params(**overrides: Any):
    """params.yaml's EvalParams with some fields replaced."""
    from pipeline.evaluate import EvalParams

    return dataclasses.replace(EvalParams.from_params(PARAMS), **overrides)


def merged(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """`base` with `overrides` laid over it, nested mappings merged key by key."""
    out = dict(base)
    for k, v in overrides.items():
        out[k] = merged(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out
