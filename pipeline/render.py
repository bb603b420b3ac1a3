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
import json
from pathlib import Path
from typing import Any, Iterable, Sequence

import cv2
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import ar_render
from pipeline.common import stage_main, InputError, Stopwatch, atomic_path, get_logger, remove_stale_temps
from pipeline.params import backgrounds as backgrounds_params, render as render_params, load_params

SAMPLES = Path("data/etr/samples.parquet")
LAYOUTS = Path("data/etr/layouts.parquet")
CALIBRATION = Path("data/calibration")
OUT_DIR = Path("data/renders")
SHEET = Path("reports/renders.png")
ROW_GROUP = 64

SCHEMA = pa.schema(
    [
        ("sample_id", pa.string()),
        ("image", pa.binary()),
        ("boxes", pa.list_(pa.list_(pa.float64()))),
        ("classes", pa.list_(pa.string())),
        ("block_ids", pa.list_(pa.int64())),
        ("visible", pa.list_(pa.float64())),
        ("present", pa.list_(pa.bool_())),
        ("target_block_id", pa.int64()),
    ],
    metadata={"render": json.dumps({
        "image_size": list(ar_render.OUTPUT_SIZE),
        "image_format": "jpeg",
        "boxes": "[x1, y1, x2, y2] pixel-edge coordinates of the visible part in the output image "
                 "(x2, y2 exclusive); null where present is false",
        "order": "per-block lists follow block_id order of the layout",
    })},
)

log = get_logger("render")


def write_rows(path: Path, rows: Iterable[dict[str, Any]]) -> int:
    """Stream rows into `path` atomically (row groups of ROW_GROUP); returns the row count."""
    count = 0
    with atomic_path(path) as tmp:
        with pq.ParquetWriter(tmp, SCHEMA, compression={"image": "NONE"} | {
                c: "SNAPPY" for c in SCHEMA.names if c != "image"}) as writer:
            batch: list[dict[str, Any]] = []
            for row in rows:
                batch.append(row)
                if len(batch) == ROW_GROUP:
                    writer.write_table(pa.Table.from_pylist(batch, schema=SCHEMA))
                    count += len(batch)
                    batch = []
            if batch or count == 0:
                writer.write_table(pa.Table.from_pylist(batch, schema=SCHEMA))
                count += len(batch)
    return count


def read_photo(path: Path) -> Any:
    photo = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if photo is None:
        raise InputError(path, "file", "missing or not an image (the undistorted photo of calibrate)")
    return photo


def render_background(bg: str, specs: Sequence[ar_render.SampleSpec], cfg: ar_render.RenderConfig,
                      seed: int, calibration_dir: Path = CALIBRATION, out_dir: Path = OUT_DIR) -> int:
    """Render one background's samples into out_dir/<bg>.parquet; returns the row count."""
    photo = read_photo(calibration_dir / f"{bg}.png")
    calib = ar_render.read_calibration(calibration_dir / f"{bg}.json", photo.shape)
    rows = ar_render.render_samples(cfg, seed, photo, calib, specs, progress=f"render {bg}")
    return write_rows(out_dir / f"{bg}.parquet", rows)


def write_sheet(samples: pd.DataFrame, blocks: dict, cfg: ar_render.RenderConfig, seed: int,
                backgrounds: Sequence[str]) -> None:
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
    ap.add_argument("--sheet", action="store_true",
                    help="only write reports/renders.png (clean and noisy samples of the backgrounds)")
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

    samples = pd.read_parquet(SAMPLES)
    layouts = pd.read_parquet(LAYOUTS)
    log.info(f"read {SAMPLES} ({len(samples)} samples), {LAYOUTS} "
             f"({layouts['layout_id'].nunique()} layouts, {len(layouts)} blocks)")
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
            log.info(f"{bg}: wrote {n} samples to {OUT_DIR / bg}.parquet in {t.seconds:.1f} s "
                     f"({1000 * t.seconds / n:.1f} ms/sample, {min(n_workers, n)} workers)")
    log.info(f"done: {len(wanted)} background(s), skipped {len(ids) - len(wanted)} "
             f"(not asked for), {clock.seconds:.1f} s")


if __name__ == "__main__":
    stage_main("render", main)
