"""Speed of the `ik` stage's solves: the 512-cell grid (A-D) and per-sample `actual` targets.

Prints measured wall times and the per-sample rate in 1 and `ik.workers` processes (the baseline
is the single process, measured in the same run), and writes them as JSON to
reports/bench/ik_speed.json (`--json PATH` elsewhere). Usage: python -m bench.ik_speed [n_samples]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import pandas as pd

from bench.figures import write_figures
from core.noise import NoiseRanges
from core.tables import LAYOUTS_NAME, SAMPLES_NAME
from core.workspace import stage_paths
from datagen import ik as nico
from pipeline.params.all_sections import load_all_params


def main(n: int = 600, json_path: Path | None = None) -> None:
    params = load_all_params()
    p = nico.IKParams.from_params(params)
    robot = nico.Robot.from_params(params)
    t = time.perf_counter()
    grid = nico.solve_grid(robot, p, progress=False)
    t_grid = time.perf_counter() - t
    s = nico.summarise(grid, robot.board.levels)
    print(f"grid: 512 cells x 4 steps in {t_grid:.2f} s ({s['reachable']}/512 reachable)")
    figures: dict[str, Any] = {
        "grid": {"cells": 512, "steps": 4, "seconds": t_grid, "reachable": s["reachable"]},
        "actual": [],
    }
    etr = stage_paths("ik")["etr"]  # the workspace's etr tables, as dvc.yaml gives them to ik
    samples = pd.read_parquet(etr / SAMPLES_NAME)
    samples = samples[samples["variant"] > 0].iloc[:n]  # noisy ones: each is a fresh solve
    layouts = pd.read_parquet(etr / LAYOUTS_NAME)
    targets = nico.actual_targets(
        samples,
        layouts,
        robot.board,
        int(params["seed"]),
        NoiseRanges.from_params(params.get("render", {}).get("noise", {})),
    )
    rates = {}
    for workers in sorted({1, p.workers}):
        pw = nico.IKParams(**{**p.__dict__, "workers": workers})
        t = time.perf_counter()
        nico.solve_actual(robot, pw, targets, grid, progress=False)
        dt = time.perf_counter() - t
        rates[workers] = len(targets) / dt
        print(
            f"actual: {len(targets)} noisy samples, {workers} process(es): {dt:.2f} s = {rates[workers]:.0f} samples/s"
        )
        figures["actual"].append(
            {"samples": len(targets), "workers": workers, "seconds": dt, "samples_per_s": rates[workers]}
        )
    if len(rates) > 1:
        speedup, full_s = rates[p.workers] / rates[1], 28125 / rates[p.workers]
        print(f"speed-up {p.workers} vs 1 process: {speedup:.2f}x; full set (28,125 noisy samples) est. {full_s:.0f} s")
        figures["speedup"] = {
            "workers": p.workers,
            "vs_1_process": speedup,
            "full_set_samples": 28125,
            "full_set_est_s": full_s,
        }
    path = write_figures("ik_speed", figures, json_path)
    print(f"wrote {path}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("n_samples", nargs="?", type=int, default=600, help="noisy samples timed (default 600)")
    ap.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="PATH",
        help="where to write the figures (default reports/bench/ik_speed.json)",
    )
    a = ap.parse_args()
    main(a.n_samples, a.json)
