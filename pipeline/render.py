"""Stage `render`: every sample of the etr folder's samples.parquet drawn onto its background's
undistorted photo -> RENDERS/<background_id>.parquet (one row per sample, sample order).

    python -m pipeline.render --etr ETR --calibration CALIBRATION --out RENDERS   # every background
    python -m pipeline.render ... --background bg03    # one (the DVC foreach runs one per id)
    python -m pipeline.render ... --sheet PNG          # only the contact sheet, from the calibration

Columns: sample_id, image (JPEG bytes, 990 x 540), boxes (per block, in block order:
[x1, y1, x2, y2] pixel edges of its visible part, or null when no pixel of it is visible),
classes, block_ids, visible (visible fraction of the unoccluded silhouette, 0 when hidden),
present (False = fully occluded or outside the image: no box), target_block_id.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from core.cli import stage_main
from core.errors import InputError
from core.files import remove_stale_temps
from core.log import Stopwatch, get_logger
from core.tables import LAYOUTS_NAME, SAMPLES_NAME, read_samples, read_table
from datagen import render as ar_render
from datagen.render.backgrounds import render_background, write_sheet
from pipeline.params import backgrounds as backgrounds_params
from pipeline.params import load_params
from pipeline.params import render as render_params

log = get_logger("render")


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--etr", type=Path, required=True, help="the etr folder (samples, layouts)")
    ap.add_argument("--calibration", type=Path, required=True, help="the calibration folder")
    ap.add_argument("--out", type=Path, required=True, help="the renders folder")
    ap.add_argument("--background", action="append", help="background id (repeatable); default all")
    ap.add_argument("--sheet", type=Path, help="only write this contact sheet (clean and noisy samples)")
    args = ap.parse_args(argv)
    samples_path, layouts_path, out = args.etr / SAMPLES_NAME, args.etr / LAYOUTS_NAME, args.out
    clock = Stopwatch()
    params = load_params(backgrounds_params.SECTION, render_params.SECTION)
    cfg = ar_render.RenderConfig.from_params(params)
    seed = int(params["seed"])
    ids = list(params["backgrounds"]["ids"])
    wanted = args.background or ids
    unknown = [b for b in wanted if b not in ids]
    if unknown:
        raise InputError("params.yaml", "backgrounds.ids", f"{unknown} are not listed")

    samples = read_samples(samples_path)
    layouts = read_table(layouts_path)
    log.info(
        f"read {samples_path} ({len(samples)} samples), {layouts_path} "
        f"({layouts['layout_id'].nunique()} layouts, {len(layouts)} blocks)"
    )
    blocks = ar_render.layout_blocks(layouts, cfg.board, str(layouts_path))
    stray = sorted(set(samples["background_id"]) - set(ids))
    if stray:
        raise InputError(samples_path, "background_id", f"{stray} are not in params backgrounds.ids")
    if args.sheet:
        write_sheet(args.sheet, samples, str(samples_path), blocks, cfg, seed, wanted, args.calibration)
        log.info(f"wrote {args.sheet} in {clock.seconds:.1f} s")
        return
    # a run killed mid-write (older versions wrote the temporary file beside the output)
    for stale in remove_stale_temps(out, [f"{bg}.parquet" for bg in wanted], legacy=True):
        log.info(f"removed {stale}, left by an interrupted run")
    n_workers = ar_render.resolve_workers(cfg.workers, len(samples))
    for bg in wanted:
        sel = samples[samples["background_id"] == bg]
        specs = ar_render.sample_specs(sel, blocks, str(samples_path))
        t = Stopwatch()
        n = render_background(bg, specs, cfg, seed, args.calibration, out)
        if n == 0:
            log.info(f"{bg}: no samples (subset); wrote an empty {out / bg}.parquet")
        else:
            log.info(
                f"{bg}: wrote {n} samples to {out / bg}.parquet in {t.seconds:.1f} s "
                f"({1000 * t.seconds / n:.1f} ms/sample, {min(n_workers, n)} workers)"
            )
    log.info(
        f"done: {len(wanted)} background(s), skipped {len(ids) - len(wanted)} (not asked for), {clock.seconds:.1f} s"
    )


if __name__ == "__main__":
    stage_main("render", main)
