"""Stage `shards`: join renders, IK labels and samples into train/val Parquet shards + a manifest.

    python -m pipeline.shards

Reads data/etr/{samples,layouts}.parquet, data/renders/<background>.parquet,
data/calibration/<background>.json (each photo's camera, written into the shard metadata) and
data/ik/grid.parquet (or data/ik/actual.parquet when `ik.target: actual`); writes
data/shards/{train,val}/part-NNNNN.parquet and data/shards/manifest.json.

Joints: `joints` in radians and `joints_norm` scaled to [0, 1] by the min/max of the training
split's labels (the original code's normalisation; the min, max and the limits go into the shard
metadata, see `joint_range`).

Two passes keep memory bounded by one part's images: pass 1 reads every column of the renders
except the images, validates them against the samples, layouts and labels, decides what is
excluded (and why) and where each kept sample goes (split, part, row); pass 2 streams the images
through per-part spool files, then writes each part in its planned row order.
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from core.cli import stage_main
from core.errors import InputError
from core.files import write_json
from core.log import Stopwatch, get_logger
from core.shards import SPLITS
from datagen.shards.config import STAGE, ShardParams, params_hash
from datagen.shards.inputs import (
    check_actual_noise,
    load_actual_labels,
    load_grid_labels,
    load_layout_blocks,
    load_samples,
)
from datagen.shards.plan import plan_shards
from datagen.shards.writer import _swap_in, build_manifest, normalise_plan, write_shards
from pipeline.params import backgrounds as backgrounds_params
from pipeline.params import ik as ik_params
from pipeline.params import load_params
from pipeline.params import render as render_params
from pipeline.params import shards as shards_params


def run(
    params: Mapping[str, Any],
    etr_dir: Path = Path("data/etr"),
    renders_dir: Path = Path("data/renders"),
    ik_dir: Path = Path("data/ik"),
    out_dir: Path = Path("data/shards"),
    calib_dir: Path = Path("data/calibration"),
) -> dict[str, Any]:
    """The whole stage on explicit folders; returns the manifest."""
    log = get_logger(STAGE)
    clock = Stopwatch()
    sp = ShardParams.from_params(params)
    seed = int(params["seed"])
    bg_ids = list(params["backgrounds"]["ids"])
    target_mode = params["ik"]["target"]
    samples = load_samples(etr_dir / "samples.parquet")
    layouts = load_layout_blocks(etr_dir / "layouts.parquet")
    if target_mode == "grid":
        labels_path = ik_dir / "grid.parquet"
        labels: Mapping[Any, Any] = load_grid_labels(labels_path)
        key = "cell"
    elif target_mode == "actual":
        labels_path = ik_dir / "actual.parquet"
        check_actual_noise(ik_dir / "summary.json", params["render"]["noise"])
        labels = load_actual_labels(labels_path)
        key = "sample"
    else:
        raise InputError("params.yaml", "ik.target", f"{target_mode!r} is neither 'grid' nor 'actual'")
    log.info(
        "read %d samples, %d layouts, %d labels from %s (ik.target %s)",
        len(samples),
        len(layouts),
        len(labels),
        labels_path,
        target_mode,
    )
    plan = plan_shards(samples, layouts, renders_dir, bg_ids, labels, key, labels_path, sp, seed)
    normalise_plan(plan, calib_dir)
    assert plan.joint_min is not None and plan.joint_max is not None  # set by normalise_plan
    log.info(
        "joints normalised by the training split's min/max (rad): min %s, max %s; cameras of %d backgrounds from %s",
        np.round(plan.joint_min, 4).tolist(),
        np.round(plan.joint_max, 4).tolist(),
        len(plan.cameras),
        calib_dir,
    )
    phash = params_hash(params)
    files, tmp = write_shards(plan, out_dir, sp, phash)
    try:
        man = build_manifest(plan, files, phash, sp, f"{labels_path} (ik.target {target_mode})")
        write_json(tmp / "manifest.json", man)
        _swap_in(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    size = sum(f["bytes"] for v in files.values() for f in v)
    log.info(
        "wrote %s: %s, %d files, %.1f MB (%.1f MB per 1,000 samples)",
        out_dir,
        ", ".join(f"{s} {man['splits'][s]}" for s in SPLITS),
        sum(len(v) for v in files.values()),
        size / 1e6,
        size / 1e3 / max(1, len(plan.meta)),
    )
    reasons: dict[str, int] = {}
    for e in plan.excluded:
        kind = re.sub(r"\(?-?[\d.]+(, -?[\d.]+)*\)?", "#", e["reason"])
        reasons[kind] = reasons.get(kind, 0) + 1
    log.info(
        "skipped %d samples (listed in manifest.excluded)%s",
        len(plan.excluded),
        "".join(f"; {n}x {r}" for r, n in sorted(reasons.items())),
    )
    log.info("done in %.1f s", clock.seconds)
    return man


def main() -> None:
    run(load_params(backgrounds_params.SECTION, render_params.SECTION, ik_params.SECTION, shards_params.SECTION))


if __name__ == "__main__":
    stage_main("shards", main)
