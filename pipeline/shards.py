"""Stage `shards`: join renders, IK labels and samples into train/val Parquet shards + a manifest.

    python -m pipeline.shards --etr ETR --renders RENDERS --ik IK --calibration CALIBRATION --out SHARDS

Reads ETR/{samples,layouts}.parquet, RENDERS/<background>.parquet, CALIBRATION/<background>.json
(each photo's camera, written into the shard metadata) and IK/grid.parquet (or IK/actual.parquet
when `ik.target: actual`); writes SHARDS/{train,val}/part-NNNNN.parquet and SHARDS/manifest.json
(the work: datagen/shards/build.py).

Joints: `joints` in radians and `joints_norm` scaled to [0, 1] by the min/max of the training
split's labels (the original code's normalisation; the min, max and the limits go into the shard
metadata, see datagen.shards.writer.training_joint_range).

Two passes keep memory bounded by one part's images: pass 1 reads every column of the renders
except the images, validates them against the samples, layouts and labels, decides what is
excluded (and why) and where each kept sample goes (split, part, row); pass 2 streams the images
through per-part spool files, then writes each part in its planned row order.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from core.cli import stage_main
from datagen.shards.build import build_shards
from pipeline.params import backgrounds as backgrounds_params
from pipeline.params import ik as ik_params
from pipeline.params import load_params
from pipeline.params import render as render_params
from pipeline.params import shards as shards_params


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for name, what in (
        ("--etr", "the etr folder (samples, layouts)"),
        ("--renders", "the renders folder"),
        ("--ik", "the ik folder (the labels)"),
        ("--calibration", "the calibration folder (the cameras)"),
        ("--out", "the shards folder"),
    ):
        ap.add_argument(name, type=Path, required=True, help=what)
    args = ap.parse_args(argv)
    params = load_params(backgrounds_params.SECTION, render_params.SECTION, ik_params.SECTION, shards_params.SECTION)
    build_shards(params, args.etr, args.renders, args.ik, args.calibration, args.out)


if __name__ == "__main__":
    stage_main("shards", main)
