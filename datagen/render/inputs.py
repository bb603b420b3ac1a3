"""The render stage's inputs: samples and layouts as block/sample specs, and a photo's calibration,
checked."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from core import camera
from core.board import Board
from core.errors import InputError
from core.tables import check_layouts, require_columns
from datagen.render.specs import BlockSpec, SampleSpec

RENDER_COLUMNS = (  # the samples' columns render reads
    "sample_id",
    "layout_id",
    "background_id",
    "variant",
    "target_block_id",
)


def layout_blocks(layouts: Any, board: Board, file: str = "layouts.parquet") -> dict[int, tuple[BlockSpec, ...]]:
    """Blocks of every layout (sorted by block id), checked against the grid (core.tables)."""
    return {
        lid: tuple(BlockSpec(b.block_id, b.shape, b.colour, *b.cell) for b in blocks)
        for lid, blocks in check_layouts(layouts, file, board).items()
    }


def sample_specs(
    samples: Any, blocks_by_layout: Mapping[int, tuple[BlockSpec, ...]], file: str = "samples.parquet"
) -> list[SampleSpec]:
    """One SampleSpec per row of `samples` (in row order), checked against the layouts."""
    require_columns(samples, file, RENDER_COLUMNS)
    if samples["sample_id"].duplicated().any():
        dup = samples.loc[samples["sample_id"].duplicated(), "sample_id"].iloc[0]
        raise InputError(file, f"sample {dup}", "duplicate sample_id")
    specs = []
    for r in samples.itertuples(index=False):
        where = f"sample {r.sample_id}"
        blocks = blocks_by_layout.get(int(r.layout_id))
        if blocks is None:
            raise InputError(file, where, f"layout {r.layout_id} is not in the layouts file")
        if int(r.variant) not in (0, 1, 2, 3):
            raise InputError(file, where, f"variant {r.variant} not in 0..3")
        if int(r.target_block_id) not in {b.block_id for b in blocks}:
            raise InputError(file, where, f"target block {r.target_block_id} is not a block of layout {r.layout_id}")
        specs.append(SampleSpec(str(r.sample_id), int(r.variant), int(r.target_block_id), blocks))
    return specs


@dataclass(frozen=True)
class Calibration:
    K: np.ndarray
    rvec: np.ndarray
    tvec: np.ndarray
    image_size: tuple[int, int]


def photo_calibration(json_path: str | os.PathLike, photo_shape: Sequence[int]) -> Calibration:
    """The calibration of an undistorted photo (its `dist` is not used: the photo is ideal
    pinhole), read by core.camera.read_calibration and checked against the photo's size."""
    c = camera.read_calibration(json_path)
    K = np.asarray(c["K"], float)
    rvec = np.asarray(c["rvec"], float).ravel()
    tvec = np.asarray(c["tvec"], float).ravel()
    size = tuple(int(v) for v in c["image_size"])
    if size != (photo_shape[1], photo_shape[0]):
        raise InputError(
            json_path, "image_size", f"{list(size)} but the undistorted photo is {photo_shape[1]} x {photo_shape[0]}"
        )
    return Calibration(K, rvec, tvec, size)
