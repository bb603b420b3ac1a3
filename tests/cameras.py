"""Calibration fixtures: a camera looking at the board, written as data/calibration/<id>.json."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np

from pipeline.board import Board
from tests.project import BOARD


def look_at_calibration(board: Board, offset: Iterable[float] = (0.0, 0.45, 0.35)) -> dict[str, Any]:
    """A camera `offset` (m, board frame) from the board's centre looking at it (1920 x 1080)."""
    centre = np.array([board.side / 2, board.side / 2, 0.0])
    eye = centre + np.asarray(list(offset), float)
    z = (centre - eye) / np.linalg.norm(centre - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # board -> camera rotation (rows: camera axes)
    rvec = cv2.Rodrigues(R)[0].ravel()
    tvec = -R @ eye
    K = [[1385.0, 0.0, 964.3], [0.0, 1382.5, 536.8], [0.0, 0.0, 1.0]]
    return {"K": K, "dist": [0.0] * 5, "rvec": rvec.tolist(), "tvec": tvec.tolist(), "image_size": [1920, 1080]}


def write_calibrations(calib_dir: Path, background_ids: Iterable[str], board: Board | None = None) -> Path:
    """<id>.json for every background, each camera a little to the side of the previous."""
    calib_dir.mkdir(parents=True, exist_ok=True)
    board = board or BOARD
    for i, bg in enumerate(background_ids):
        c = look_at_calibration(board, (0.02 * i, 0.45, 0.35))
        (calib_dir / f"{bg}.json").write_text(json.dumps(c))
    return calib_dir
