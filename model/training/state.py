"""The resume state: everything a rerun needs to continue an interrupted run exactly."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import torch
from torch import nn

from core.errors import InputError
from model.checkpoint import check_checksum, save_record, unwrap
from model.training.batches import Batches
from model.training.distributed import Dist, all_gather

STATE_FILE = "state.pt"


STATE_FORMAT = "nico-visuomotor-train-state/1"


def save_state(
    path: Path,
    model: nn.Module,
    opt: torch.optim.Optimizer,
    sched: Any,
    step: int,
    batches: Batches,
    window: dict[str, float],
    fp: str,
    d: Dist,
) -> None:
    """The resume state (rank 0 writes it; every rank's data position and RNG are gathered)."""
    cuda_rng = torch.cuda.get_rng_state() if torch.cuda.is_available() else None  # dropout on the GPU
    positions = all_gather((batches.epoch, batches.position, torch.get_rng_state(), cuda_rng), d)
    if not d.main:
        return
    save_record(
        path,
        {
            "format": STATE_FORMAT,
            "fingerprint": fp,
            "model": {k: v.detach().cpu() for k, v in unwrap(model).state_dict().items()},
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "step": step,
            "epochs": [p[0] for p in positions],
            "positions": [p[1] for p in positions],
            "rng": [p[2] for p in positions],
            "cuda_rng": [p[3] for p in positions],
            "window": dict(window),
        },
    )


def read_state(path: Path) -> dict[str, Any]:
    """A resume state written by save_state."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as e:
        raise InputError(path, "resume state", f"cannot read (delete it to start afresh): {e}") from e
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise InputError(path, "format", f"not a {STATE_FORMAT} file (delete it to start afresh)")
    check_checksum(state, path, required=False)  # states written before checksums have none
    return state
