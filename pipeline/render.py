"""Stage `render`: every sample of data/etr/samples.parquet drawn onto its background's
undistorted photo -> data/renders/<background_id>.parquet (one row per sample, sample order).

    python -m pipeline.render                      # all backgrounds of params backgrounds.ids
    python -m pipeline.render --background bg03    # one (the DVC foreach runs one per id)
    python -m pipeline.render --sheet              # reports/renders.png from existing renders

Columns: sample_id, image (JPEG bytes, 990 x 540), boxes (per block, in block order:
[x1, y1, x2, y2] pixel edges of its visible part, or null when no pixel of it is visible),
classes, block_ids, visible (visible fraction of the unoccluded silhouette, 0 when hidden),
present (False = fully occluded or outside the image: no box), target_block_id.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import pandas as pd

from core.cli import stage_main
from core.errors import InputError
from core.files import remove_stale_temps
from core.log import Stopwatch, get_logger
from core.renders import write_renders
from core.tables import LAYOUTS_FILE, SAMPLES_FILE, read_samples, read_table
from datagen import render as ar_render
from pipeline.params import backgrounds as backgrounds_params
from pipeline.params import load_params
from pipeline.params import render as render_params

SAMPLES = SAMPLES_FILE
LAYOUTS = LAYOUTS_FILE
CALIBRATION = Path("data/calibration")
OUT_DIR = Path("data/renders")
SHEET = Path("reports/renders.png")
log = get_logger("render")


def read_photo(path: Path) -> Any:
    photo = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if photo is None:
        raise InputError(path, "file", "missing or not an image (the undistorted photo of calibrate)")
    return photo


def render_background(
    bg: str,
    specs: Sequence[ar_render.SampleSpec],
    cfg: ar_render.RenderConfig,
    seed: int,
    calibration_dir: Path = CALIBRATION,
    out_dir: Path = OUT_DIR,
) -> int:
    """Render one background's samples into out_dir/<bg>.parquet; returns the row count."""
    photo = read_photo(calibration_dir / f"{bg}.png")
    calib = ar_render.read_calibration(calibration_dir / f"{bg}.json", photo.shape)
    rows = ar_render.render_samples(cfg, seed, photo, calib, specs, progress=f"render {bg}")
    return write_renders(out_dir / f"{bg}.parquet", rows)


def write_sheet(
    samples: pd.DataFrame, blocks: dict, cfg: ar_render.RenderConfig, seed: int, backgrounds: Sequence[str]
) -> None:
    """reports/renders.png: clean + noisy samples of a few backgrounds, rendered exactly as the
    stage renders them (rows depend only on seed, sample id and inputs)."""
    have = [b for b in backgrounds if (CALIBRATION / f"{b}.json").exists()]
    skipped = sorted(set(backgrounds) - set(have))
    if skipped:
        log.info(f"sheet: skipped {skipped} (no calibration yet)")
    tiles = []
    for bg, ids in ar_render.pick_sheet_samples(samples, have, {k: len(v) for k, v in blocks.items()}):
        photo = read_photo(CALIBRATION / f"{bg}.png")
        calib = ar_render.read_calibration(CALIBRATION / f"{bg}.json", photo.shape)
        specs = ar_render.sample_specs(samples.set_index("sample_id").loc[ids].reset_index(), blocks, str(SAMPLES))
        tiles.append(list(ar_render.render_samples(cfg, seed, photo, calib, specs, workers=1)))
    ar_render.write_contact_sheet(tiles, SHEET)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--background", action="append", help="background id (repeatable); default all")
    ap.add_argument(
        "--sheet",
        action="store_true",
        help="only write reports/renders.png (clean and noisy samples of the backgrounds)",
    )
    args = ap.parse_args(argv)
    clock = Stopwatch()
    params = load_params(backgrounds_params.SECTION, render_params.SECTION)
    cfg = ar_render.RenderConfig.from_params(params)
    seed = int(params["seed"])
    ids = list(params["backgrounds"]["ids"])
    wanted = args.background or ids
    unknown = [b for b in wanted if b not in ids]
    if unknown:
        raise InputError("params.yaml", "backgrounds.ids", f"{unknown} are not listed")

    samples = read_samples(SAMPLES)
    layouts = read_table(LAYOUTS)
    log.info(
        f"read {SAMPLES} ({len(samples)} samples), {LAYOUTS} "
        f"({layouts['layout_id'].nunique()} layouts, {len(layouts)} blocks)"
    )
    blocks = ar_render.layout_blocks(layouts, cfg.board, str(LAYOUTS))
    stray = sorted(set(samples["background_id"]) - set(ids))
    if stray:
        raise InputError(SAMPLES, "background_id", f"{stray} are not in params backgrounds.ids")
    if args.sheet:
        write_sheet(samples, blocks, cfg, seed, wanted)
        log.info(f"wrote {SHEET} in {clock.seconds:.1f} s")
        return
    # a run killed mid-write (older versions wrote the temporary file beside the output)
    for stale in remove_stale_temps(OUT_DIR, [f"{bg}.parquet" for bg in wanted], legacy=True):
        log.info(f"removed {stale}, left by an interrupted run")
    n_workers = ar_render.resolve_workers(cfg.workers, len(samples))
    for bg in wanted:
        sel = samples[samples["background_id"] == bg]
        specs = ar_render.sample_specs(sel, blocks, str(SAMPLES))
        t = Stopwatch()
        n = render_background(bg, specs, cfg, seed)
        if n == 0:
            log.info(f"{bg}: no samples (subset); wrote an empty {OUT_DIR / bg}.parquet")
        else:
            log.info(
                f"{bg}: wrote {n} samples to {OUT_DIR / bg}.parquet in {t.seconds:.1f} s "
                f"({1000 * t.seconds / n:.1f} ms/sample, {min(n_workers, n)} workers)"
            )
    log.info(
        f"done: {len(wanted)} background(s), skipped {len(ids) - len(wanted)} (not asked for), {clock.seconds:.1f} s"
    )


if __name__ == "__main__":
    stage_main("render", main)
