"""The render stage's parameters (params section `render`, plus the board) and the output image size."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from core.board import Board
from core.noise import NoiseRanges
from core.renders import OUTPUT_SIZE


def _pair(p: Mapping[str, Any], key: str) -> tuple[float, float]:
    """A [low, high] range of params (ordered: pipeline.params.render) as a tuple."""
    return float(p[key][0]), float(p[key][1])


@dataclass(frozen=True)
class LightRanges:
    """Per-sample variation of the directional light and of the photo (params `render.light`,
    `render.background`); intensities are multiplied by the photo's exposure factor."""

    elevation_deg: tuple[float, float]  # light above the board plane
    azimuth_deg: tuple[float, float]  # about the board's z axis
    intensity: tuple[float, float]
    ambient: tuple[float, float]
    tint: float  # +- per-channel light colour factor
    contrast: tuple[float, float]  # photo contrast factor about its mean
    lightness: tuple[float, float]  # photo brightness offset, 8-bit levels


@dataclass(frozen=True)
class RenderConfig:
    """Everything `render` reads from params (section `render`) plus the board."""

    board: Board
    noise: NoiseRanges
    light: LightRanges
    jpeg_quality: int
    roughness: float
    grain: float  # std of the grain texture (fraction of full brightness)
    shadow: tuple[float, float]  # darkening of the photo in a block's cast shadow
    shadow_blur_px: float  # softness of the shadow edge, output pixels
    workers: int
    output_size: tuple[int, int] = OUTPUT_SIZE

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> RenderConfig:
        """From the whole params dict: `render` section and `backgrounds.board`."""
        r = params["render"]  # checked by pipeline.params.render: every key present
        lp, bp = r["light"], r["background"]
        light = LightRanges(
            elevation_deg=_pair(lp, "elevation_deg"),
            azimuth_deg=_pair(lp, "azimuth_deg"),
            intensity=_pair(lp, "intensity"),
            ambient=_pair(lp, "ambient"),
            tint=float(lp["tint"]),
            contrast=_pair(bp, "contrast"),
            lightness=_pair(bp, "lightness"),
        )
        material_ranges, shadow_ranges = r["material"], r["shadow"]
        cfg = cls(
            board=Board.from_params(params["backgrounds"]["board"]),
            noise=NoiseRanges.from_params(r["noise"]),
            light=light,
            jpeg_quality=int(r["jpeg_quality"]),
            roughness=float(material_ranges["roughness"]),
            grain=float(material_ranges["grain"]),
            shadow=_pair(shadow_ranges, "strength"),
            shadow_blur_px=float(shadow_ranges["blur_px"]),
            workers=int(r["workers"]),
        )
        return cfg
