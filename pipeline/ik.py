"""Stage `ik`: joint-angle labels of NICO's left arm for every grid cell (and, with
`ik.target: actual`, for every sample's noisy target pose) through the paper's grasp sequence.

Steps (column `step`, letters): A lift the hand from the rest pose to the prepare point above the
board; B move it over the target, `hover.B` above it; C lower it to `hover.C` above the target;
D put the grasp site on the target (the label). Each step is warm-started from the one before,
and its posture task pulls towards the previous step's angles, so the arm moves continuously.
The `reachable` flag of a row says whether that step's target was met within `reach_tol`; a
cell or sample counts as reachable when its step D is.

Writes data/ik/grid.parquet (x, y, z, step, q, q_norm, error_m, reachable; 512 x 4 rows),
data/ik/summary.json, reports/ik.png, and with `ik.target: actual` also data/ik/actual.parquet
(sample_id, step, q, q_norm, error_m, reachable, target_board).
"""
from __future__ import annotations

import dataclasses

import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd
from tqdm import tqdm

from pipeline import robot as rb
from pipeline.board import Board
from pipeline.common import stage_main, InputError, Stopwatch, get_logger, write_json, write_parquet
from pipeline.noise import NoiseRanges, block_noise
from pipeline.params.reader import ParamsError
from pipeline.params import backgrounds as backgrounds_params, render as render_params, ik as ik_params, load_params

STEPS = ("A", "B", "C", "D")
OUT_DIR = Path("data/ik")
REPORT = Path("reports/ik.png")
SAMPLES = Path("data/etr/samples.parquet")
LAYOUTS = Path("data/etr/layouts.parquet")
CHUNK = 64  # targets per task handed to a worker process


@dataclass(frozen=True)
class IKParams:
    """params.yaml `ik` (the solver settings live in pipeline.robot.IKSettings)."""

    target: str
    rest: tuple[float, ...]
    prepare_in_board: tuple[float, float, float]
    hover_b: float
    hover_c: float
    reach_tol: float
    workers: int

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> "IKParams":
        """From `ik` (checked by pipeline.params.ik); the rest pose must lie within the limits."""
        p = params["ik"]
        rest = tuple(float(v) for v in p["rest"])
        if np.any(np.array(rest) < rb.LOWER) or np.any(np.array(rest) > rb.UPPER):
            raise ParamsError("ik.rest", f"{list(rest)}: expected 6 angles within the joint limits "
                              f"{np.round(rb.LOWER, 3).tolist()} .. {np.round(rb.UPPER, 3).tolist()} rad")
        return cls(target=str(p["target"]), rest=rest,
                   prepare_in_board=tuple(float(v) for v in p["prepare_in_board"]),  # type: ignore[arg-type]
                   hover_b=float(p["hover"]["B"]), hover_c=float(p["hover"]["C"]),
                   reach_tol=float(p["reach_tol"]), workers=int(p["workers"]))


# ---- the grasp sequence ---------------------------------------------------------------------

def target_torso(board: Board, cell: Sequence[int], displacement: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Torso-frame grasp target: the cell's block centre plus a board-frame displacement."""
    return board.to_torso(board.cell_centre(*cell) + np.asarray(displacement, float))


def solve_prepare(robot: rb.Robot, p: IKParams) -> rb.IKResult:
    """Step A: from the rest pose, lift the hand to the prepare point (same for every cell)."""
    return robot.solve_ik(robot.board.to_torso(np.asarray(p.prepare_in_board)), np.asarray(p.rest))


def solve_approach(robot: rb.Robot, target: np.ndarray, step_a: rb.IKResult, p: IKParams) -> list[rb.IKResult]:
    """Steps B, C, D towards a torso-frame target, each warm-started from (and pulled towards)
    the previous step's angles."""
    out, q = [], step_a.q
    for h in (p.hover_b, p.hover_c, 0.0):
        res = robot.solve_ik(target + np.array([0.0, 0.0, h]), q, posture=q)
        out.append(res)
        q = res.q
    return out


def _rows(key: Mapping[str, Any], results: Sequence[rb.IKResult], tol: float) -> list[dict[str, Any]]:
    return [{**key, "step": s, "q": r.q.tolist(), "q_norm": np.clip(rb.normalise(r.q), 0.0, 1.0).tolist(),
             "error_m": r.error_m, "reachable": bool(r.error_m <= tol)} for s, r in zip(STEPS, results)]


def solve_grid(robot: rb.Robot, p: IKParams, progress: bool = True) -> pd.DataFrame:
    """All cells of the 8 x 8 x levels grid through A-D: the rows of grid.parquet."""
    b = robot.board
    step_a = solve_prepare(robot, p)
    cells = [(x, y, z) for x in range(b.squares) for y in range(b.squares) for z in range(b.levels)]
    rows: list[dict[str, Any]] = []
    for cell in tqdm(cells, desc="ik grid", unit="cell", disable=not progress):
        res = [step_a, *solve_approach(robot, target_torso(b, cell), step_a, p)]
        rows += _rows(dict(zip("xyz", cell)), res, p.reach_tol)
    return pd.DataFrame(rows)


# ---- per-sample targets (ik.target: actual) ---------------------------------------------------

def actual_targets(samples: pd.DataFrame, layouts: pd.DataFrame, board: Board, seed: int,
                   ranges: NoiseRanges, samples_path: Path = SAMPLES, layouts_path: Path = LAYOUTS) -> pd.DataFrame:
    """sample_id, cell (x, y, z) and displacement (board frame, m) of every sample's target block,
    from the same noise draw as `render` (pipeline.noise.block_noise)."""
    for path, df, cols in ((samples_path, samples, ("sample_id", "layout_id", "variant", "target_block_id")),
                           (layouts_path, layouts, ("layout_id", "block_id", "x", "y", "z"))):
        missing = [c for c in cols if c not in df.columns]
        if missing:
            raise InputError(path, "columns", f"missing {missing}")
    by_layout = {int(k): g.sort_values("block_id") for k, g in layouts.groupby("layout_id")}
    rows = []
    for s in samples.itertuples(index=False):
        g = by_layout.get(int(s.layout_id))
        if g is None:
            raise InputError(samples_path, f"sample {s.sample_id!r}", f"layout {s.layout_id} not in {layouts_path}")
        ids = g["block_id"].to_numpy()
        if not np.array_equal(ids, np.arange(len(ids))):
            raise InputError(layouts_path, f"layout {s.layout_id}", f"block ids {ids.tolist()} are not 0..n-1")
        t = int(s.target_block_id)
        if not 0 <= t < len(ids):
            raise InputError(samples_path, f"sample {s.sample_id!r}", f"target block {t} not in layout {s.layout_id}")
        cell = tuple(int(v) for v in g.iloc[t][["x", "y", "z"]])
        if not (all(0 <= c < board.squares for c in cell[:2]) and 0 <= cell[2] < board.levels):
            raise InputError(layouts_path, f"layout {s.layout_id} block {t}", f"cell {cell} outside the grid")
        noise = block_noise(seed, str(s.sample_id), int(s.variant), len(ids), ranges)
        rows.append({"sample_id": str(s.sample_id), "cell": cell, "displacement": noise.displacement[t]})
    return pd.DataFrame(rows)


_WORKER: dict[str, Any] = {}


def _init_worker(board: Board, settings: rb.IKSettings, p: IKParams, step_a_q: list[float], step_a_err: float) -> None:
    _WORKER["robot"] = rb.Robot(board, settings)
    _WORKER["p"] = p
    _WORKER["a"] = rb.IKResult(np.array(step_a_q), step_a_err, 0)


def _solve_chunk(targets: list[list[float]]) -> list[list[tuple[list[float], float]]]:
    r, p, a = _WORKER["robot"], _WORKER["p"], _WORKER["a"]
    return [[(x.q.tolist(), x.error_m) for x in solve_approach(r, np.asarray(t), a, p)] for t in targets]


def solve_actual(robot: rb.Robot, p: IKParams, targets: pd.DataFrame, grid: pd.DataFrame,
                 progress: bool = True) -> pd.DataFrame:
    """Rows of actual.parquet: A-D per sample towards its noisy target. Targets without noise
    (variant 0) are the grid's cell centres and reuse the grid's rows (the same computation);
    the others are solved in `p.workers` processes."""
    b = robot.board
    step_a = solve_prepare(robot, p)
    tgt = [target_torso(b, c, d) for c, d in zip(targets["cell"], targets["displacement"])]
    grid_d = {(int(r.x), int(r.y), int(r.z), r.step): r for r in grid.itertuples(index=False)}
    solved: dict[bytes, list[rb.IKResult]] = {}
    for c in set(targets["cell"]):
        solved[target_torso(b, c).tobytes()] = [
            rb.IKResult(np.array(grid_d[(*c, s)].q), float(grid_d[(*c, s)].error_m), 0) for s in STEPS[1:]]
    todo = list({t.tobytes(): t for t in tgt if t.tobytes() not in solved}.values())
    chunks = [todo[i:i + CHUNK] for i in range(0, len(todo), CHUNK)]
    args = (b, robot.settings, p, step_a.q.tolist(), step_a.error_m)
    bar = tqdm(total=len(todo), desc="ik actual", unit="target", disable=not progress)
    if p.workers > 1 and len(chunks) > 1:
        with mp.get_context("spawn").Pool(p.workers, initializer=_init_worker, initargs=args) as pool:
            results = []
            for res in pool.imap(_solve_chunk, [[t.tolist() for t in ch] for ch in chunks]):
                results.append(res)
                bar.update(len(res))
    else:
        _init_worker(*args)
        results = []
        for ch in chunks:
            results.append(_solve_chunk([t.tolist() for t in ch]))
            bar.update(len(ch))
    bar.close()
    for ch, res in zip(chunks, results):
        for t, r in zip(ch, res):
            solved[t.tobytes()] = [rb.IKResult(np.array(q), e, 0) for q, e in r]
    rows: list[dict[str, Any]] = []
    for sid, t in zip(targets["sample_id"], tgt):
        tb = (np.linalg.inv(b.board_to_torso()) @ np.append(t, 1.0))[:3].tolist()
        rows += _rows({"sample_id": sid, "target_board": tb}, [step_a, *solved[t.tobytes()]], p.reach_tol)
    return pd.DataFrame(rows)


# ---- summary and report -----------------------------------------------------------------------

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


def render_arm(robot: rb.Robot, q: np.ndarray, target: np.ndarray | None, size: tuple[int, int] = (360, 480),
               azimuth: float = 200.0, elevation: float = -22.0, distance: float = 0.8,
               show_grid: bool = False) -> np.ndarray:
    """MuJoCo's off-screen rendering (EGL) of the arm at q, with the target block at `target`."""
    import mujoco  # after pipeline.robot, which prepares MuJoCo's EGL backend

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
    with rb.renderer(m, size[0], size[1]) as r:
        r.update_scene(d, cam, opt)
        return r.render().copy()


def plot_report(robot: rb.Robot, grid: pd.DataFrame, path: Path = REPORT) -> None:
    """reports/ik.png: the four steps for one cell, step D for a few cells, reachability per level."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    b = robot.board
    g = {(int(r.x), int(r.y), int(r.z), r.step): r for r in grid.itertuples(index=False)}
    show = (3, 4, 1)
    cells = [(0, 0, 0), (7, 0, 0), (0, 7, 0), (7, 7, 0)]  # the four corners of the board, level 0
    fig = plt.figure(figsize=(16, 9.8))
    gs = fig.add_gridspec(3, 8, height_ratios=[3.0, 3.0, 2.0], hspace=0.12, wspace=0.06,
                          left=0.01, right=0.9, top=0.94, bottom=0.01)
    for k, s in enumerate(STEPS):
        ax = fig.add_subplot(gs[0, 2 * k:2 * k + 2])
        r = g[(*show, s)]
        ax.imshow(render_arm(robot, np.array(r.q), target_torso(b, show), show_grid=(k == 0)))
        ax.set_title(f"cell {show} step {s}: error {r.error_m * 1000:.2f} mm", fontsize=10)
        ax.axis("off")
    for k, c in enumerate(cells):
        ax = fig.add_subplot(gs[1, 2 * k:2 * k + 2])
        r = g[(*c, "D")]
        ax.imshow(render_arm(robot, np.array(r.q), target_torso(b, c), azimuth=160.0, elevation=-30.0))
        ax.set_title(f"cell {c} step D: {'reachable' if r.reachable else 'UNREACHABLE'}, "
                     f"{r.error_m * 1000:.2f} mm", fontsize=10)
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
        ax.set_xticks([]); ax.set_yticks([])
        ax.set_title(f"level {z}: {lv['reachable'].mean() * 100:.0f}%", fontsize=9)
        ax.invert_xaxis()
    cax = fig.add_axes([0.91, 0.02, 0.01, 0.2])
    cb = fig.colorbar(im, cax=cax)
    cb.set_label("log10 error (mm)")
    s = summarise(grid, b.levels)
    fig.suptitle(f"NICO left arm, MuJoCo + mink IK: {s['reachable']}/{s['cells']} cells reachable (error <= 1 mm at D). "
                 f"Bottom: step-D error per level seen from the robot (its left on the left, nearest row at the "
                 f"bottom; x = unreachable)", fontsize=11)
    path.parent.mkdir(parents=True, exist_ok=True)
    from pipeline.common import atomic_path
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=80, bbox_inches="tight")
    plt.close(fig)


# ---- stage ------------------------------------------------------------------------------------

def main() -> None:
    log = get_logger("ik")
    clock = Stopwatch()
    params = load_params(backgrounds_params.SECTION, render_params.SECTION, ik_params.SECTION)
    p = IKParams.from_params(params)
    robot = rb.Robot.from_params(params)
    log.info("read params.yaml: ik (target %s), backgrounds.board (origin_in_torso %s)",
             p.target, list(robot.board.origin_in_torso))
    grid = solve_grid(robot, p)
    write_parquet(OUT_DIR / "grid.parquet", grid)
    s = summarise(grid, robot.board.levels)
    log.info("wrote %s: %d rows (%d cells x %d steps)", OUT_DIR / "grid.parquet", len(grid), s["cells"], len(STEPS))
    log.info("reachable cells (step D error <= %.1f mm): %d/%d = %.3f; error max %.2e m, mean %.2e m",
             p.reach_tol * 1000, s["reachable"], s["cells"], s["reachable_fraction"], s["error_max_m"], s["error_mean_m"])
    log.info("reachable per level: %s", {z: round(v, 3) for z, v in s["reachable_per_level"].items()})
    log.info("unreachable cells (x, y, z): %s", s["unreachable_cells"])
    log.info("grid wall time %.1f s", clock.seconds)
    actual_path = OUT_DIR / "actual.parquet"
    if p.target == "actual":
        samples, layouts = _read(SAMPLES), _read(LAYOUTS)
        log.info("read %s (%d samples), %s (%d blocks)", SAMPLES, len(samples), LAYOUTS, len(layouts))
        ranges = NoiseRanges.from_params(params["render"]["noise"])
        targets = actual_targets(samples, layouts, robot.board, int(params["seed"]), ranges)
        actual = solve_actual(robot, p, targets, grid)
        write_parquet(actual_path, actual)
        d = actual[actual["step"] == "D"]
        s["actual"] = {"samples": int(len(d)), "reachable": int(d["reachable"].sum()),
                       "error_max_m": float(d["error_m"].max()), "error_mean_m": float(d["error_m"].mean()),
                       # render.noise is not a declared param of this stage (see dvc.yaml): shards
                       # compares this record with the noise the renders were drawn with
                       "noise": dataclasses.asdict(ranges)}
        log.info("wrote %s: %d rows; reachable samples %d/%d; error max %.2e m, mean %.2e m", actual_path,
                 len(actual), s["actual"]["reachable"], len(d), s["actual"]["error_max_m"], s["actual"]["error_mean_m"])
    elif actual_path.exists():
        actual_path.unlink()  # a stale per-sample table from an earlier `actual` run
        log.info("removed stale %s (ik.target is grid)", actual_path)
    else:
        log.info("skipped per-sample labels (ik.target is grid)")
    write_json(OUT_DIR / "summary.json", s)
    plot_report(robot, grid)
    log.info("wrote %s, %s", OUT_DIR / "summary.json", REPORT)
    log.info("wall time %.1f s", clock.seconds)


def _read(path: Path) -> pd.DataFrame:
    if not path.exists():
        raise InputError(path, "file", "missing (run the etr stage first)")
    try:
        return pd.read_parquet(path)
    except Exception as e:  # pyarrow raises several types for a corrupt file
        raise InputError(path, "file", f"unreadable Parquet: {e}") from e


if __name__ == "__main__":
    stage_main("ik", main)
