"""What one sample is: its blocks, and its appearance (light, photo adjustment, mesh textures)
drawn from (seed, sample id)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.blocks import class_name
from core.rng import rng_for
from datagen.render.config import RenderConfig

MESH_VARIANTS = 4  # differently textured meshes per class (which atlas windows the faces use)


@dataclass(frozen=True)
class BlockSpec:
    block_id: int
    shape: str  # 'cube' | 'prism' (ETR names)
    colour: str
    x: int
    y: int
    z: int

    @property
    def class_name(self) -> str:
        return class_name(self.shape, self.colour)


@dataclass(frozen=True)
class SampleSpec:
    sample_id: str
    variant: int
    target_block_id: int
    blocks: tuple[BlockSpec, ...]


@dataclass(frozen=True)
class Appearance:
    """Per-sample light and photo adjustment (board frame light direction towards the light)."""

    light_dir: np.ndarray
    intensity: float
    light_colour: np.ndarray
    ambient: float
    contrast: float
    lightness: float
    shadow: float
    textures: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # mesh variant per block


def draw_appearance(seed: int, sample_id: str, n_blocks: int, cfg: RenderConfig) -> Appearance:
    """The sample's light, photo adjustment and texture choice, from (seed, sample id) only."""
    rng = rng_for(seed, "render-appearance", sample_id)
    lr = cfg.light
    el = np.deg2rad(rng.uniform(*lr.elevation_deg))
    az = np.deg2rad(rng.uniform(*lr.azimuth_deg))
    light_dir = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return Appearance(
        light_dir=light_dir,
        intensity=float(rng.uniform(*lr.intensity)),
        light_colour=1.0 + lr.tint * rng.uniform(-1.0, 1.0, 3),
        ambient=float(rng.uniform(*lr.ambient)),
        contrast=float(rng.uniform(*lr.contrast)),
        lightness=float(rng.uniform(*lr.lightness)),
        shadow=float(rng.uniform(*cfg.shadow)),
        textures=rng.integers(0, MESH_VARIANTS, n_blocks),
    )
