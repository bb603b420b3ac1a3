"""The checkerboard and the 8 x 8 x 8 block grid on it: the one geometry that
`backgrounds`, `calibrate`, `render`, `ik` and `evaluate` share.

Board frame (metres, right-handed): origin at the outer corner of square (0, 0), x along grid x,
y along grid y, z up, out of the table. Square (i, j) is dark when i + j is even.
Seen from the robot, grid x grows towards the robot's left and grid y towards the robot, so cell
(7, 7) is the nearest leftmost one (the paper's 1-based (8, 8)) and (0, 0) the farthest rightmost.
In the torso frame (x forward, y left, z up) the board's x axis is torso +y and its y axis torso -x.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import numpy.typing as npt

# Rotation of the board frame in the torso frame: columns are the board axes in torso coordinates.
BOARD_AXES_IN_TORSO = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Board:
    """Checkerboard sheet, block grid and the board's placement in front of the robot."""

    squares: int  # squares per side; the block grid is squares x squares cells
    square_size: float  # metres
    margin: float  # white border of the sheet around the squares, metres
    block_size: float  # cube edge (also pyramid base and height), metres
    levels: int  # stack levels of the grid
    origin_in_torso: tuple[float, float, float]  # board origin, torso frame

    @classmethod
    def from_params(cls, board: Mapping[str, Any]) -> Board:
        """Build from the `backgrounds.board` section of params.yaml (checked by
        pipeline.params.backgrounds; every key is required: params.yaml is the one source)."""
        return cls(
            squares=int(board["squares"]),
            square_size=float(board["square_size"]),
            margin=float(board["margin"]),
            block_size=float(board["block_size"]),
            levels=int(board["levels"]),
            origin_in_torso=cast("tuple[float, float, float]", tuple(float(v) for v in board["origin_in_torso"])),
        )

    @property
    def pattern_size(self) -> tuple[int, int]:
        """Inner corners per row and per column, as OpenCV's chessboard functions take them."""
        return (self.squares - 1, self.squares - 1)

    @property
    def side(self) -> float:
        """Edge length of the squared area, metres."""
        return self.squares * self.square_size

    def inner_corners(self) -> np.ndarray:
        """(N, 3) board-frame points of the inner corners; index k = row * (squares-1) + col is
        the corner at ((col + 1) * s, (row + 1) * s, 0)."""
        n = self.squares - 1
        col, row = np.meshgrid(np.arange(1, n + 1), np.arange(1, n + 1))
        pts = np.stack([col.ravel(), row.ravel(), np.zeros(n * n)], axis=1) * self.square_size
        return pts.astype(np.float64)

    def cell_centre(self, x: Any, y: Any, z: Any = 0) -> np.ndarray:
        """Board-frame centre of a block at grid cell (x, y), level z (0 = on the board).

        Accepts scalars or arrays; returns (..., 3)."""
        x, y, z = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float), np.asarray(z, float))
        s, b = self.square_size, self.block_size
        return np.stack([(x + 0.5) * s, (y + 0.5) * s, (z + 0.5) * b], axis=-1)

    def board_to_torso(self) -> np.ndarray:
        """4 x 4 homogeneous transform from the board frame to the robot's torso frame."""
        T = np.eye(4)
        T[:3, :3] = BOARD_AXES_IN_TORSO
        T[:3, 3] = self.origin_in_torso
        return T

    def to_torso(self, points_board: npt.ArrayLike) -> np.ndarray:
        """Board-frame points (..., 3) in the torso frame."""
        p = np.asarray(points_board, float)
        return p @ BOARD_AXES_IN_TORSO.T + np.asarray(self.origin_in_torso)
