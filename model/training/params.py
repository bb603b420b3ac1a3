"""How to train: params.yaml `train`, less the model's own keys."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from core.crop import CropJitter
from model.training.refit import RefitParams


@dataclass(frozen=True)
class TrainParams:
    """How to train (params.yaml `train`, less the model's own keys)."""

    iterations: int
    seed: int
    batch_size: int
    lr: float
    betas: tuple[float, float]
    eps: float
    optimizer: str  # adam (the paper) | adamw (decoupled weight decay)
    weight_decay: float
    warmup: int  # iterations of linear learning-rate warm-up from lr / 100
    schedule: str  # plateau (the paper: reduce on plateau) | cosine (to 0 at `iterations`)
    grad_clip: float  # clip the gradients' global norm to this; 0 = off
    plateau_every: int
    plateau_patience: int
    plateau_factor: float
    checkpoint_every: int
    log_every: int
    workers: int
    worker_start: str
    pretrained: str | None
    samples: int  # train on the first N rows of the train split only (0 = all)
    refit: RefitParams  # the cell head's last phase (model.training.refit)
    precision: str  # auto | fp32 | bf16 (model.training.precision); the loop stores the resolved one
    precision_scope: str  # detector | grounding: what `precision` autocasts (model.training.precision)
    crop_jitter: CropJitter  # the training crops' random scale and shift (core.crop.jittered_crop)

    def record(self) -> dict[str, Any]:
        """The settings as config.json and the resume fingerprint hold them: keys added after a
        recorded run only where set (so that an unchanged recipe writes the same bytes)."""
        out = asdict(self)
        if not self.crop_jitter:
            del out["crop_jitter"]
        if self.precision_scope == "detector":
            del out["precision_scope"]
        return out

    @classmethod
    def from_params(cls, train: Mapping[str, Any]) -> TrainParams:
        """From `train` (checked by pipeline.params.train; every key required)."""
        opt = train["optimizer"]
        return cls(
            iterations=int(train["iterations"]),
            seed=int(train["seed"]),
            batch_size=int(train["batch_size"]),
            lr=float(opt["lr"]),
            betas=tuple(float(b) for b in opt["betas"]),  # type: ignore[arg-type]
            eps=float(opt["eps"]),
            optimizer=str(opt["name"]),
            weight_decay=float(opt["weight_decay"]),
            warmup=int(train["warmup"]),
            schedule=str(train["schedule"]),
            grad_clip=float(train["grad_clip"]),
            plateau_every=int(train["plateau_every"]),
            plateau_patience=int(train["plateau_patience"]),
            plateau_factor=float(train["plateau_factor"]),
            checkpoint_every=int(train["checkpoint_every"]),
            log_every=int(train["log_every"]),
            workers=int(train["workers"]),
            worker_start=str(train["worker_start"]),
            pretrained=train["pretrained"] or None,
            samples=int(train["samples"]),
            refit=RefitParams(
                steps=int(train["refit"]["steps"]),
                batch=int(train["refit"]["batch"]),
                lr=float(train["refit"]["lr"]),
                support=bool(train["refit"]["support"]),
            ),
            precision=str(train["precision"]),
            precision_scope=str(train["precision_scope"]),
            crop_jitter=CropJitter(float(train["crop_jitter"]["scale"]), float(train["crop_jitter"]["shift"])),
        )
