"""Corner ordering in the board frame: which of the grid's 8 symmetries the photo shows (the rule is in
the package's docstring)."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from core.board import Board


def grid_symmetries(n: int) -> dict[str, np.ndarray]:
    """The 8 re-orderings of an n x n row-major grid: name -> index array `p` such that
    corners[p] re-reads the grid rotated / mirrored."""
    idx = np.arange(n * n).reshape(n, n)
    out = {}
    for k in range(4):
        r = np.rot90(idx, k)
        out[f"rot{90 * k}"] = r.ravel()
        out[f"rot{90 * k}_mirror"] = r.T.ravel()
    return out


def square_parity_contrast(gray: np.ndarray, ordered: np.ndarray, board: Board) -> float:
    """Mean brightness of the squares that should be light minus those that should be dark
    (square (i, j) dark when i + j even), for corners in board order. > 0 = consistent."""
    n, s = board.squares, board.square_size
    obj = board.inner_corners()[:, :2]
    H, _ = cv2.findHomography(obj / s, ordered)  # board units: squares
    px = 16  # rectified pixels per square
    A = np.array([[1 / px, 0, 0], [0, 1 / px, 0], [0, 0, 1]])
    rect = cv2.warpPerspective(gray, H @ A, (n * px, n * px), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    cells = rect.reshape(n, px, n, px)[:, 4:-4, :, 4:-4].mean(axis=(1, 3)).T  # [i (x), j (y)]
    dark = (np.add.outer(np.arange(n), np.arange(n)) % 2) == 0
    return float(cells[~dark].mean() - cells[dark].mean())


@dataclass
class Orientation:
    name: str
    order: np.ndarray  # index array into the detected corners
    camera_in_board: np.ndarray  # camera centre, board frame, from a first PnP
    ambiguous: bool = False
    rejected: dict[str, str] = field(default_factory=dict)


def resolve_orientation(
    gray_undist: np.ndarray, corners_undist: np.ndarray, board: Board, K: np.ndarray
) -> Orientation:
    """Pick the symmetric re-ordering of the detected corners that matches the board frame
    (rule in the module docstring); inputs are the undistorted image and corners."""
    obj = board.inner_corners()
    rejected: dict[str, str] = {}
    keep = []
    for name, p in grid_symmetries(board.squares - 1).items():
        ordered = corners_undist[p]
        contrast = square_parity_contrast(gray_undist, ordered, board)
        if contrast <= 0:
            rejected[name] = f"square (0,0) not dark (contrast {contrast:.1f})"
            continue
        ok, rvec, tvec = cv2.solvePnP(obj, ordered, K, None, flags=cv2.SOLVEPNP_IPPE)
        R, _ = cv2.Rodrigues(rvec)
        centre = (-R.T @ tvec).ravel()
        if not ok or centre[2] <= 0:
            rejected[name] = "camera below the board (mirror image)"
            continue
        keep.append((name, p, centre))
    if not keep:
        raise ValueError(
            "no ordering of the corners has a dark square (0,0) and the camera above the board: "
            + "; ".join(f"{k}: {v}" for k, v in rejected.items())
        )
    keep.sort(key=lambda t: -t[2][1])  # robot's side: largest camera y in the board frame
    name, p, centre = keep[0]
    for other in keep[1:]:
        rejected[other[0]] = f"camera on the far side of the board (y = {other[2][1]:.3f} m)"
    ambiguous = abs(centre[1] - board.side / 2) < 0.02
    return Orientation(name, p, centre, ambiguous, rejected)
