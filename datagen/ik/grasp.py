"""The paper's grasp sequence (steps A-D) and its joint labels for every grid cell of the board."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from core.board import Board
from core.params import ParamsError
from datagen.ik.arm import IKResult, Robot, normalise
from datagen.ik.mjcf import LOWER, UPPER

STEPS = ("A", "B", "C", "D")


@dataclass(frozen=True)
class IKParams:
    """params.yaml `ik` (the solver settings live in datagen.ik.IKSettings)."""

    target: str
    rest: tuple[float, ...]
    prepare_in_board: tuple[float, float, float]
    hover_b: float
    hover_c: float
    reach_tol: float
    workers: int

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> IKParams:
        """From `ik` (checked by pipeline.params.ik); the rest pose must lie within the limits."""
        p = params["ik"]
        rest = tuple(float(v) for v in p["rest"])
        if np.any(np.array(rest) < LOWER) or np.any(np.array(rest) > UPPER):
            raise ParamsError(
                "ik.rest",
                f"{list(rest)}: expected 6 angles within the joint limits "
                f"{np.round(LOWER, 3).tolist()} .. {np.round(UPPER, 3).tolist()} rad",
            )
        return cls(
            target=str(p["target"]),
            rest=rest,
            prepare_in_board=tuple(float(v) for v in p["prepare_in_board"]),  # type: ignore[arg-type]
            hover_b=float(p["hover"]["B"]),
            hover_c=float(p["hover"]["C"]),
            reach_tol=float(p["reach_tol"]),
            workers=int(p["workers"]),
        )


def target_torso(board: Board, cell: Sequence[int], displacement: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Torso-frame grasp target: the cell's block centre plus a board-frame displacement."""
    return board.to_torso(board.cell_centre(*cell) + np.asarray(displacement, float))


def solve_prepare(robot: Robot, p: IKParams) -> IKResult:
    """Step A: from the rest pose, lift the hand to the prepare point (same for every cell)."""
    return robot.solve_ik(robot.board.to_torso(np.asarray(p.prepare_in_board)), np.asarray(p.rest))


def solve_approach(robot: Robot, target: np.ndarray, step_a: IKResult, p: IKParams) -> list[IKResult]:
    """Steps B, C, D towards a torso-frame target, each warm-started from (and pulled towards)
    the previous step's angles."""
    out, q = [], step_a.q
    for h in (p.hover_b, p.hover_c, 0.0):
        res = robot.solve_ik(target + np.array([0.0, 0.0, h]), q, posture=q)
        out.append(res)
        q = res.q
    return out


def _rows(key: Mapping[str, Any], results: Sequence[IKResult], tol: float) -> list[dict[str, Any]]:
    return [
        {
            **key,
            "step": s,
            "q": r.q.tolist(),
            "q_norm": np.clip(normalise(r.q), 0.0, 1.0).tolist(),
            "error_m": r.error_m,
            "reachable": bool(r.error_m <= tol),
        }
        for s, r in zip(STEPS, results)
    ]


def solve_grid(robot: Robot, p: IKParams, progress: bool = True) -> pd.DataFrame:
    """All cells of the 8 x 8 x levels grid through A-D: the rows of grid.parquet."""
    b = robot.board
    step_a = solve_prepare(robot, p)
    cells = [(x, y, z) for x in range(b.squares) for y in range(b.squares) for z in range(b.levels)]
    rows: list[dict[str, Any]] = []
    for cell in tqdm(cells, desc="ik grid", unit="cell", disable=not progress):
        res = [step_a, *solve_approach(robot, target_torso(b, cell), step_a, p)]
        rows += _rows(dict(zip("xyz", cell)), res, p.reach_tol)
    return pd.DataFrame(rows)
