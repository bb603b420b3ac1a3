"""The paper's per-block pose noise for the noisy variants (1-3), drawn from (seed, sample id).

`render` draws blocks with it and `ik` (with `ik.target: actual`) labels the same noisy poses,
so both must get identical numbers from this one function.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.rng import rng_for


@dataclass(frozen=True)
class NoiseRanges:
    scale: float  # +- fraction per dimension
    rot_xy_deg: float  # +- about the block's x and y axes (through its centroid)
    rot_z_deg: float  # +- about z
    displacement: float  # +- metres along each board axis

    @classmethod
    def from_params(cls, p: Mapping[str, Any]) -> NoiseRanges:
        """From `render.noise` (every key required)."""
        return cls(**{k: float(p[k]) for k in cls.__dataclass_fields__})


@dataclass(frozen=True)
class BlockNoise:
    """Per-block noise arrays, each (n_blocks, 3): scale factors, rotation (rad, about x y z),
    displacement (metres, board frame)."""

    scale: np.ndarray
    rotation: np.ndarray
    displacement: np.ndarray


def block_noise(seed: int, sample_id: str, variant: int, n_blocks: int, ranges: NoiseRanges) -> BlockNoise:
    """Noise of every block of one sample, in block order. Variant 0 (clean) gets none."""
    if variant == 0:
        return BlockNoise(np.ones((n_blocks, 3)), np.zeros((n_blocks, 3)), np.zeros((n_blocks, 3)))
    rng = rng_for(seed, "block-noise", sample_id)
    u = rng.uniform(-1.0, 1.0, size=(n_blocks, 9))
    scale = 1.0 + ranges.scale * u[:, 0:3]
    rot_limits = np.deg2rad([ranges.rot_xy_deg, ranges.rot_xy_deg, ranges.rot_z_deg])
    rotation = u[:, 3:6] * rot_limits
    displacement = ranges.displacement * u[:, 6:9]
    return BlockNoise(scale, rotation, displacement)
