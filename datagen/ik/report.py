"""What the ik stage shows: the reachability summary and the picture of the arm over the grid (reports/ik.png)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from datagen.ik.arm import Robot
from datagen.ik.grasp import STEPS, target_torso
from datagen.ik.view import renderer


def summarise(grid: pd.DataFrame, levels: int) -> dict[str, Any]:
    """Reachability and error figures of the grid at step D."""
    d = grid[grid["step"] == "D"]
    ok = d["reachable"].to_numpy()
    err = d["error_m"].to_numpy()
    per_level = d.groupby("z")["reachable"].mean()
    return {
        "cells": int(len(d)),
        "reachable": int(ok.sum()),
        "reachable_fraction": float(ok.mean()),
        "error_max_m": float(err.max()),
        "error_mean_m": float(err.mean()),
        "error_max_reachable_m": float(err[ok].max()) if ok.any() else None,
        "reachable_per_level": {int(z): float(v) for z, v in per_level.items()},
        "unreachable_cells": d.loc[~d["reachable"], ["x", "y", "z"]].astype(int).values.tolist(),
        "step_reachable_fraction": {s: float(grid.loc[grid["step"] == s, "reachable"].mean()) for s in STEPS},
        "levels": levels,
    }


def render_arm(
    robot: Robot,
    q: np.ndarray,
    target: np.ndarray | None,
    size: tuple[int, int] = (360, 480),
    azimuth: float = 200.0,
    elevation: float = -22.0,
    distance: float = 0.8,
    show_grid: bool = False,
) -> np.ndarray:
    """MuJoCo's off-screen rendering (EGL) of the arm at q, with the target block at `target`."""
    import mujoco  # after datagen.ik, which prepares MuJoCo's EGL backend

    m = robot.model
    d = mujoco.MjData(m)
    d.qpos[:] = q
    if target is not None:
        d.mocap_pos[0] = target
    else:
        d.mocap_pos[0] = [0.0, 0.0, -1.0]  # out of sight, under the floor
    mujoco.mj_forward(m, d)
    cam = mujoco.MjvCamera()
    cam.lookat[:] = robot.board.to_torso([robot.board.side / 2, robot.board.side / 2, 0.15])
    cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
    opt = mujoco.MjvOption()
    opt.sitegroup[3] = int(show_grid)
    with renderer(m, size[0], size[1]) as r:
        r.update_scene(d, cam, opt)
        return r.render().copy()


def plot_report(robot: Robot, grid: pd.DataFrame, path: Path) -> None:
    """reports/ik.png: the four steps for one cell, step D for a few cells, reachability per level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    b = robot.board
    g = {(int(r.x), int(r.y), int(r.z), r.step): r for r in grid.itertuples(index=False)}
    show = (3, 4, 1)
    cells = [(0, 0, 0), (7, 0, 0), (0, 7, 0), (7, 7, 0)]  # the four corners of the board, level 0
    fig = plt.figure(figsize=(16, 9.8))
    gs = fig.add_gridspec(
        3, 8, height_ratios=[3.0, 3.0, 2.0], hspace=0.12, wspace=0.06, left=0.01, right=0.9, top=0.94, bottom=0.01
    )
    for k, s in enumerate(STEPS):
        ax = fig.add_subplot(gs[0, 2 * k : 2 * k + 2])
        r = g[(*show, s)]
        ax.imshow(render_arm(robot, np.array(r.q), target_torso(b, show), show_grid=(k == 0)))
        ax.set_title(f"cell {show} step {s}: error {r.error_m * 1000:.2f} mm", fontsize=10)
        ax.axis("off")
    for k, c in enumerate(cells):
        ax = fig.add_subplot(gs[1, 2 * k : 2 * k + 2])
        r = g[(*c, "D")]
        ax.imshow(render_arm(robot, np.array(r.q), target_torso(b, c), azimuth=160.0, elevation=-30.0))
        ax.set_title(
            f"cell {c} step D: {'reachable' if r.reachable else 'UNREACHABLE'}, {r.error_m * 1000:.2f} mm", fontsize=10
        )
        ax.axis("off")
    d = grid[grid["step"] == "D"]
    for z in range(b.levels):
        ax = fig.add_subplot(gs[2, z])
        e = np.full((b.squares, b.squares), np.nan)
        bad = np.zeros((b.squares, b.squares), bool)
        lv = d[d["z"] == z]
        e[lv["y"].to_numpy(), lv["x"].to_numpy()] = lv["error_m"].to_numpy() * 1000
        bad[lv["y"].to_numpy(), lv["x"].to_numpy()] = ~lv["reachable"].to_numpy()
        # Seen from the robot: grid x grows to its left, y towards it -> flip x so the picture is
        # the robot's view from behind (its left on the left), nearest row at the bottom.
        im = ax.imshow(np.log10(np.maximum(e, 1e-3)), cmap="RdYlGn_r", vmin=-3, vmax=2, origin="upper")
        for yy, xx in zip(*np.nonzero(bad)):
            ax.text(xx, yy, "x", ha="center", va="center", fontsize=8, color="k")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"level {z}: {lv['reachable'].mean() * 100:.0f}%", fontsize=9)
        ax.invert_xaxis()
    cax = fig.add_axes((0.91, 0.02, 0.01, 0.2))
    cb = fig.colorbar(im, cax=cax)
    cb.set_label("log10 error (mm)")
    summary = summarise(grid, b.levels)
    fig.suptitle(
        f"NICO left arm, MuJoCo + mink IK: {summary['reachable']}/{summary['cells']} cells reachable "
        f"(error <= 1 mm at D). Bottom: step-D error per level seen from the robot (its left on the left, "
        f"nearest row at the bottom; x = unreachable)",
        fontsize=11,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    from core.files import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=80, bbox_inches="tight")
    plt.close(fig)
