"""The optimiser, its learning-rate schedule and the linear warm-up."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from model.training.params import TrainParams


def make_optimizer(model: nn.Module, settings: TrainParams) -> torch.optim.Optimizer:
    """Adam (or AdamW) over the parameters that train (heads of tasks switched off are left out);
    with weight decay, norms and biases are not decayed.

    fused=True: the same update in one kernel; on the CPU it cuts the step of the paper's
    ~390M-parameter model by several seconds (the 365M-weight fusion layer dominates)."""
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if settings.weight_decay > 0:
        groups = [
            {"params": [p for _, p in named if p.ndim > 1], "weight_decay": settings.weight_decay},
            {"params": [p for _, p in named if p.ndim <= 1], "weight_decay": 0.0},
        ]
    else:
        groups = [{"params": [p for _, p in named]}]
    cls = torch.optim.AdamW if settings.optimizer == "adamw" else torch.optim.Adam
    no_decay: dict[str, Any] = {} if settings.weight_decay > 0 else {"weight_decay": 0.0}
    return cls(groups, lr=settings.lr, betas=settings.betas, eps=settings.eps, fused=True, **no_decay)


def make_scheduler(opt: torch.optim.Optimizer, settings: TrainParams) -> Any:
    """plateau: reduce on plateau of the monitored loss, stepped once per `plateau_every`
    iterations (the paper); cosine: per-iteration cosine decay to 0 at `iterations`. Warm-up is
    applied on top by `warmup_factor`."""
    if settings.schedule == "cosine":
        return torch.optim.lr_scheduler.LambdaLR(
            opt, lambda step: 0.5 * (1 + math.cos(math.pi * min(step, settings.iterations) / settings.iterations))
        )
    return torch.optim.lr_scheduler.ReduceLROnPlateau(
        opt, mode="min", factor=settings.plateau_factor, patience=settings.plateau_patience
    )


def warmup_factor(step: int, warmup: int) -> float:
    """Linear warm-up from 1/100 of the learning rate to all of it over `warmup` iterations."""
    if warmup <= 0 or step >= warmup:
        return 1.0
    return 0.01 + 0.99 * step / warmup
