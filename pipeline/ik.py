"""Stage `ik`: joint-angle labels of NICO's left arm for every grid cell (and, with
`ik.target: actual`, for every sample's noisy target pose) through the paper's grasp sequence.

Steps (column `step`, letters): A lift the hand from the rest pose to the prepare point above the
board; B move it over the target, `hover.B` above it; C lower it to `hover.C` above the target;
D put the grasp site on the target (the label). Each step is warm-started from the one before,
and its posture task pulls towards the previous step's angles, so the arm moves continuously.
The `reachable` flag of a row says whether that step's target was met within `reach_tol`; a
cell or sample counts as reachable when its step D is.

    python -m pipeline.ik --etr ETR --out IK --report PNG

Writes IK/grid.parquet (x, y, z, step, q, q_norm, error_m, reachable; 512 x 4 rows),
IK/summary.json, the report PNG, and with `ik.target: actual` also IK/actual.parquet
(sample_id, step, q, q_norm, error_m, reachable, target_board), from ETR's samples and layouts.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from pathlib import Path

from core.cli import stage_main
from core.files import write_json, write_parquet
from core.log import Stopwatch, get_logger
from core.noise import NoiseRanges
from core.tables import LAYOUTS_NAME, SAMPLES_NAME, read_table
from datagen.ik import Robot
from datagen.ik.grasp import STEPS, IKParams, solve_grid
from datagen.ik.report import plot_report, summarise
from datagen.ik.targets import actual_targets, solve_actual
from pipeline.params import backgrounds as backgrounds_params
from pipeline.params import ik as ik_params
from pipeline.params import load_params
from pipeline.params import render as render_params

log = get_logger("ik")


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--etr", type=Path, required=True, help="the etr folder (read with ik.target: actual)")
    ap.add_argument("--out", type=Path, required=True, help="the ik folder")
    ap.add_argument("--report", type=Path, required=True, help="the report PNG")
    args = ap.parse_args(argv)
    out = args.out
    samples_path, layouts_path = args.etr / SAMPLES_NAME, args.etr / LAYOUTS_NAME
    clock = Stopwatch()
    params = load_params(backgrounds_params.SECTION, render_params.SECTION, ik_params.SECTION)
    ik_settings = IKParams.from_params(params)
    robot = Robot.from_params(params)
    log.info(
        "read params.yaml: ik (target %s), backgrounds.board (origin_in_torso %s)",
        ik_settings.target,
        list(robot.board.origin_in_torso),
    )
    grid = solve_grid(robot, ik_settings)
    write_parquet(out / "grid.parquet", grid)
    s = summarise(grid, robot.board.levels)
    log.info("wrote %s: %d rows (%d cells x %d steps)", out / "grid.parquet", len(grid), s["cells"], len(STEPS))
    log.info(
        "reachable cells (step D error <= %.1f mm): %d/%d = %.3f; error max %.2e m, mean %.2e m",
        ik_settings.reach_tol * 1000,
        s["reachable"],
        s["cells"],
        s["reachable_fraction"],
        s["error_max_m"],
        s["error_mean_m"],
    )
    log.info("reachable per level: %s", {z: round(v, 3) for z, v in s["reachable_per_level"].items()})
    log.info("unreachable cells (x, y, z): %s", s["unreachable_cells"])
    log.info("grid wall time %.1f s", clock.seconds)
    actual_path = out / "actual.parquet"
    if ik_settings.target == "actual":
        samples, layouts = read_table(samples_path), read_table(layouts_path)
        log.info("read %s (%d samples), %s (%d blocks)", samples_path, len(samples), layouts_path, len(layouts))
        ranges = NoiseRanges.from_params(params["render"]["noise"])
        targets = actual_targets(samples, layouts, robot.board, int(params["seed"]), ranges, samples_path, layouts_path)
        actual = solve_actual(robot, ik_settings, targets, grid)
        write_parquet(actual_path, actual)
        final = actual[actual["step"] == "D"]
        s["actual"] = {
            "samples": int(len(final)),
            "reachable": int(final["reachable"].sum()),
            "error_max_m": float(final["error_m"].max()),
            "error_mean_m": float(final["error_m"].mean()),
            # render.noise is not a declared param of this stage (see dvc.yaml): shards
            # compares this record with the noise the renders were drawn with
            "noise": dataclasses.asdict(ranges),
        }
        log.info(
            "wrote %s: %d rows; reachable samples %d/%d; error max %.2e m, mean %.2e m",
            actual_path,
            len(actual),
            s["actual"]["reachable"],
            len(final),
            s["actual"]["error_max_m"],
            s["actual"]["error_mean_m"],
        )
    elif actual_path.exists():
        actual_path.unlink()  # a stale per-sample table from an earlier `actual` run
        log.info("removed stale %s (ik.target is grid)", actual_path)
    else:
        log.info("skipped per-sample labels (ik.target is grid)")
    write_json(out / "summary.json", s)
    plot_report(robot, grid, args.report)
    log.info("wrote %s, %s", out / "summary.json", args.report)
    log.info("wall time %.1f s", clock.seconds)


if __name__ == "__main__":
    stage_main("ik", main)
