"""The shards stage's work: the inputs read and checked, the plan, the parts written into a
temporary folder, the manifest, the folder swapped in."""

from __future__ import annotations

import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import InputError
from core.files import write_json
from core.log import Stopwatch, get_logger
from core.tables import LAYOUTS_NAME, SAMPLES_NAME, SPLITS
from datagen.shards.config import STAGE, ShardParams, params_hash
from datagen.shards.inputs import (
    check_actual_noise,
    load_actual_labels,
    load_grid_labels,
    load_layout_blocks,
    load_samples,
)
from datagen.shards.plan import plan_shards
from datagen.shards.writer import build_manifest, normalise_plan, swap_in, write_shards


def build_shards(
    params: Mapping[str, Any], etr_dir: Path, renders_dir: Path, ik_dir: Path, calib_dir: Path, out_dir: Path
) -> dict[str, Any]:
    """The shards of `out_dir` from the etr, renders, ik and calibration folders; returns the manifest."""
    log = get_logger(STAGE)
    clock = Stopwatch()
    shard_params = ShardParams.from_params(params)
    seed = int(params["seed"])
    bg_ids = list(params["backgrounds"]["ids"])
    target_mode = params["ik"]["target"]
    samples = load_samples(etr_dir / SAMPLES_NAME)
    layouts = load_layout_blocks(etr_dir / LAYOUTS_NAME)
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
    plan = plan_shards(samples, layouts, renders_dir, bg_ids, labels, key, labels_path, shard_params, seed)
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
    files, tmp = write_shards(plan, out_dir, shard_params, phash)
    try:
        man = build_manifest(plan, files, phash, shard_params, f"{labels_path} (ik.target {target_mode})")
        write_json(tmp / "manifest.json", man)
        swap_in(tmp, out_dir)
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
