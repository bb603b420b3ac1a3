"""How to evaluate: params.yaml `evaluate` (and the reach radius, device, sample caps)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from core.errors import quote
from core.params import ParamsError


@dataclass(frozen=True)
class EvalParams:
    """params.yaml `evaluate`."""

    batch_size: int
    workers: int
    device: str
    iou_threshold: float
    score_threshold: float
    max_detections: int
    reach_radius: float  # success radius, in block edges
    examples: int
    example_score: float
    max_samples: int  # validation samples evaluated: the first N of the val split (a seeded order); 0 = all
    train_samples: int  # training samples evaluated beside them (fitting vs generalising); 0 = none

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> EvalParams:
        """From `evaluate` (checked by pipeline.params.evaluate; every key required)."""
        p = cls(**{k: params["evaluate"][k] for k in cls.__dataclass_fields__})
        if p.device not in ("auto", "cpu") and not p.device.startswith("cuda"):
            raise ParamsError("evaluate.device", f"{quote(p.device)}: expected auto, cpu or cuda[:N]")
        return p
