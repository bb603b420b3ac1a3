"""What shows a calibration's quality: pose errors against ground truth and the contact sheet of drawn boards."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from core.board import Board


def pose_errors(est: dict[str, Any], truth: dict[str, Any]) -> tuple[float, float]:
    """Rotation error (degrees) and translation error (metres) of a board pose."""
    Re, _ = cv2.Rodrigues(np.asarray(est["rvec"], float))
    Rt, _ = cv2.Rodrigues(np.asarray(truth["rvec"], float))
    cosang = np.clip((np.trace(Re.T @ Rt) - 1) / 2, -1, 1)
    return float(np.degrees(np.arccos(cosang))), float(np.linalg.norm(np.subtract(est["tvec"], truth["tvec"])))


def draw_check(und: np.ndarray, record: dict[str, Any], board: Board, label: str) -> np.ndarray:
    """The undistorted photo with the detected corners (first one larger), the board outline
    and the board axes (x red, y green, z blue; 3 squares long) drawn with K, rvec, tvec."""
    out = und.copy()
    K = np.asarray(record["K"], float)
    rvec, tvec = np.asarray(record["rvec"], float), np.asarray(record["tvec"], float)
    s, side = board.square_size, board.side
    outline = np.array([[0, 0, 0], [side, 0, 0], [side, side, 0], [0, side, 0]], float)
    px, _ = cv2.projectPoints(outline, rvec, tvec, K, None)
    cv2.polylines(out, [np.round(px.reshape(-1, 2)).astype(np.int32)], True, (255, 200, 0), 3, cv2.LINE_AA)
    for k, (u, v) in enumerate(record["corners_undistorted_px"]):
        col = (0, 0, 255) if k in record["outliers"] else (0, 255, 255)
        cv2.circle(out, (int(round(u)), int(round(v))), 16 if k == 0 else 9, col, 3, cv2.LINE_AA)
    cv2.drawFrameAxes(out, K, None, rvec, tvec, 3 * s, 6)
    cv2.rectangle(out, (0, 0), (out.shape[1], 90), (0, 0, 0), -1)
    cv2.putText(out, label, (20, 65), cv2.FONT_HERSHEY_SIMPLEX, 2.0, (255, 255, 255), 4, cv2.LINE_AA)
    return out


def contact_sheet(tiles: Sequence[np.ndarray], cols: int = 5, tile_w: int = 640) -> np.ndarray:
    """Tiles (same aspect) resized to `tile_w` wide and laid out `cols` per row."""
    h, w = tiles[0].shape[:2]
    tile_h = int(round(tile_w * h / w))
    rows = -(-len(tiles) // cols)
    sheet = np.full((rows * tile_h, cols * tile_w, 3), 255, np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, cols)
        sheet[r * tile_h : (r + 1) * tile_h, c * tile_w : (c + 1) * tile_w] = cv2.resize(
            t, (tile_w, tile_h), interpolation=cv2.INTER_AREA
        )
    return sheet
