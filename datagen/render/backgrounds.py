"""One background's samples rendered from its calibrated photo into its renders file, and the
contact sheet of a few backgrounds."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import pandas as pd

from core.errors import InputError
from core.log import get_logger
from core.renders import write_renders
from datagen.render.config import RenderConfig
from datagen.render.contact_sheet import pick_sheet_samples, write_contact_sheet
from datagen.render.inputs import photo_calibration, sample_specs
from datagen.render.pool import render_samples
from datagen.render.specs import SampleSpec

log = get_logger("render")


def read_photo(path: Path) -> Any:
    photo = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if photo is None:
        raise InputError(path, "file", "missing or not an image (the undistorted photo of calibrate)")
    return photo


def render_background(
    bg: str, specs: Sequence[SampleSpec], cfg: RenderConfig, seed: int, calibration: Path, out: Path
) -> int:
    """Render one background's samples into `out`/<bg>.parquet; returns the row count."""
    photo = read_photo(calibration / f"{bg}.png")
    calib = photo_calibration(calibration / f"{bg}.json", photo.shape)
    rows = render_samples(cfg, seed, photo, calib, specs, progress=f"render {bg}")
    return write_renders(out / f"{bg}.parquet", rows)


def write_sheet(
    path: Path,
    samples: pd.DataFrame,
    samples_file: str,
    blocks: dict,
    cfg: RenderConfig,
    seed: int,
    backgrounds: Sequence[str],
    calibration: Path,
) -> None:
    """Clean + noisy samples of a few backgrounds, rendered exactly as the stage renders them
    (rows depend only on seed, sample id and inputs), as one PNG at `path`."""
    have = [b for b in backgrounds if (calibration / f"{b}.json").exists()]
    skipped = sorted(set(backgrounds) - set(have))
    if skipped:
        log.info(f"sheet: skipped {skipped} (no calibration yet)")
    tiles = []
    for bg, ids in pick_sheet_samples(samples, have, {k: len(v) for k, v in blocks.items()}):
        photo = read_photo(calibration / f"{bg}.png")
        calib = photo_calibration(calibration / f"{bg}.json", photo.shape)
        specs = sample_specs(samples.set_index("sample_id").loc[ids].reset_index(), blocks, samples_file)
        tiles.append(list(render_samples(cfg, seed, photo, calib, specs, workers=1)))
    write_contact_sheet(tiles, path)
