"""Speed of the `ik` stage's solves: the 512-cell grid (A-D) and per-sample `actual` targets.

Prints measured wall times and the per-sample rate in 1 and `ik.workers` processes (the baseline
is the single process, measured in the same run). Usage: python bench/ik_speed.py [n_samples]
"""
from __future__ import annotations

import sys
import time

import pandas as pd

from pipeline import ik
from pipeline import robot as rb
from pipeline.noise import NoiseRanges
from pipeline.params.all_sections import load_all_params


def main(n: int = 600) -> None:
    params = load_all_params()
    p = ik.IKParams.from_params(params)
    robot = rb.Robot.from_params(params)
    t = time.perf_counter()
    grid = ik.solve_grid(robot, p, progress=False)
    t_grid = time.perf_counter() - t
    s = ik.summarise(grid, robot.board.levels)
    print(f"grid: 512 cells x 4 steps in {t_grid:.2f} s ({s['reachable']}/512 reachable)")
    samples = pd.read_parquet(ik.SAMPLES)
    samples = samples[samples["variant"] > 0].iloc[:n]  # noisy ones: each is a fresh solve
    layouts = pd.read_parquet(ik.LAYOUTS)
    targets = ik.actual_targets(samples, layouts, robot.board, int(params["seed"]),
                                NoiseRanges.from_params(params.get("render", {}).get("noise", {})))
    rates = {}
    for workers in sorted({1, p.workers}):
        pw = ik.IKParams(**{**p.__dict__, "workers": workers})
        t = time.perf_counter()
        ik.solve_actual(robot, pw, targets, grid, progress=False)
        dt = time.perf_counter() - t
        rates[workers] = len(targets) / dt
        print(f"actual: {len(targets)} noisy samples, {workers} process(es): {dt:.2f} s = {rates[workers]:.0f} samples/s")
    if len(rates) > 1:
        print(f"speed-up {p.workers} vs 1 process: {rates[p.workers] / rates[1]:.2f}x; "
              f"full set (28,125 noisy samples) est. {28125 / rates[p.workers]:.0f} s")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 600)
