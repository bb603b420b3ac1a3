"""Per-sample grasp targets (`ik.target: actual`): each block's noisy pose, solved in worker processes."""

from __future__ import annotations

import multiprocessing as mp
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from core.board import Board
from core.errors import InputError
from core.noise import NoiseRanges, block_noise
from core.tables import LAYOUTS_NAME, SAMPLES_NAME, check_layouts, require_columns
from datagen.ik.arm import IKResult, IKSettings, Robot
from datagen.ik.grasp import STEPS, IKParams, _rows, solve_approach, solve_prepare, target_torso

CHUNK = 64  # targets per task handed to a worker process


def actual_targets(
    samples: pd.DataFrame,
    layouts: pd.DataFrame,
    board: Board,
    seed: int,
    ranges: NoiseRanges,
    samples_path: Path = Path(SAMPLES_NAME),
    layouts_path: Path = Path(LAYOUTS_NAME),
) -> pd.DataFrame:
    """sample_id, cell (x, y, z) and displacement (board frame, m) of every sample's target block,
    from the same noise draw as `render` (core.noise.block_noise)."""
    require_columns(samples, samples_path, ("sample_id", "layout_id", "variant", "target_block_id"))
    by_layout = check_layouts(layouts, layouts_path, board)
    rows = []
    for s in samples.itertuples(index=False):
        blocks = by_layout.get(int(s.layout_id))
        if blocks is None:
            raise InputError(samples_path, f"sample {s.sample_id!r}", f"layout {s.layout_id} not in {layouts_path}")
        t = int(s.target_block_id)
        if not 0 <= t < len(blocks):
            raise InputError(samples_path, f"sample {s.sample_id!r}", f"target block {t} not in layout {s.layout_id}")
        noise = block_noise(seed, str(s.sample_id), int(s.variant), len(blocks), ranges)
        rows.append({"sample_id": str(s.sample_id), "cell": blocks[t].cell, "displacement": noise.displacement[t]})
    return pd.DataFrame(rows)


_WORKER: dict[str, Any] = {}


def _init_worker(
    board: Board, settings: IKSettings | None, p: IKParams, step_a_q: list[float], step_a_err: float
) -> None:
    _WORKER["robot"] = Robot(board, settings)
    _WORKER["p"] = p
    _WORKER["a"] = IKResult(np.array(step_a_q), step_a_err, 0)


def _solve_chunk(targets: list[list[float]]) -> list[list[tuple[list[float], float]]]:
    r, p, a = _WORKER["robot"], _WORKER["p"], _WORKER["a"]
    return [[(x.q.tolist(), x.error_m) for x in solve_approach(r, np.asarray(t), a, p)] for t in targets]


def solve_actual(
    robot: Robot, p: IKParams, targets: pd.DataFrame, grid: pd.DataFrame, progress: bool = True
) -> pd.DataFrame:
    """Rows of actual.parquet: A-D per sample towards its noisy target. Targets without noise
    (variant 0) are the grid's cell centres and reuse the grid's rows (the same computation);
    the others are solved in `p.workers` processes."""
    b = robot.board
    step_a = solve_prepare(robot, p)
    tgt = [target_torso(b, c, d) for c, d in zip(targets["cell"], targets["displacement"])]
    grid_d = {(int(r.x), int(r.y), int(r.z), r.step): r for r in grid.itertuples(index=False)}
    solved: dict[bytes, list[IKResult]] = {}
    for c in set(targets["cell"]):
        solved[target_torso(b, c).tobytes()] = [
            IKResult(np.array(grid_d[(*c, s)].q), float(grid_d[(*c, s)].error_m), 0) for s in STEPS[1:]
        ]
    todo = list({t.tobytes(): t for t in tgt if t.tobytes() not in solved}.values())
    chunks = [todo[i : i + CHUNK] for i in range(0, len(todo), CHUNK)]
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
            solved[t.tobytes()] = [IKResult(np.array(q), e, 0) for q, e in r]
    rows: list[dict[str, Any]] = []
    for sid, t in zip(targets["sample_id"], tgt):
        tb = (np.linalg.inv(b.board_to_torso()) @ np.append(t, 1.0))[:3].tolist()
        rows += _rows({"sample_id": sid, "target_board": tb}, [step_a, *solved[t.tobytes()]], p.reach_tol)
    return pd.DataFrame(rows)
