"""The joint normalisation every package shares: angles (rad) <-> [0, 1] over a range [lower,
upper] per joint (the joint limits, or the training split's label range the shards store)."""

from __future__ import annotations

from typing import Any

import numpy as np


def normalise(q: Any, lower: Any, upper: Any) -> Any:
    """(q - lower) / (upper - lower), per joint; numpy arrays."""
    return (np.asarray(q, float) - lower) / (upper - lower)


def denormalise(q_norm: Any, lower: Any, upper: Any) -> Any:
    """lower + q_norm * (upper - lower), per joint; numpy arrays or torch tensors (the range then
    takes the tensor's dtype and device)."""
    if not isinstance(q_norm, np.ndarray) and hasattr(q_norm, "new_tensor"):  # a torch tensor
        lower, upper = q_norm.new_tensor(lower), q_norm.new_tensor(upper)
    return lower + q_norm * (upper - lower)
