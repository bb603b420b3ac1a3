"""The photo side of a render: its exposure, its contrast/lightness adjustment and the blocks'
cast shadows on it."""

from __future__ import annotations

import cv2
import numpy as np

from core.board import Board
from core.camera import project


def board_polygon(board: Board, K: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Image polygon (4, 2) of the board's squared area."""
    s = board.side
    return project(K, T, np.array([[0, 0, 0], [s, 0, 0], [s, s, 0], [0, s, 0]], float))


def exposure_factor(photo: np.ndarray, board_poly: np.ndarray) -> float:
    """How bright the photo's white squares are, relative to a well-exposed white (linear light):
    scales the virtual light so blocks match the photo's exposure."""
    mask = np.zeros(photo.shape[:2], np.uint8)
    cv2.fillConvexPoly(mask, np.round(board_poly).astype(np.int32), 1)
    grey = cv2.cvtColor(photo, cv2.COLOR_BGR2GRAY)[mask > 0]
    if grey.size < 100:
        return 1.0
    white = float(np.percentile(grey, 90))
    return float(np.clip((white / 230.0) ** 2.2, 0.35, 1.4))


def adjust_photo(photo: np.ndarray, contrast: float, lightness: float, mean: float) -> np.ndarray:
    """Contrast about the photo's mean level and a lightness offset (8-bit), saturating."""
    return cv2.convertScaleAbs(photo, alpha=contrast, beta=(1.0 - contrast) * mean + lightness)


def shadow_polygons(verts_board: np.ndarray, light_dir: np.ndarray) -> np.ndarray:
    """Board-plane points (n, k, 3) where the blocks' vertices (n, k, 3) cast their shadow along
    the directional light (towards the light: light_dir, z > 0)."""
    t = np.maximum(verts_board[..., 2:3], 0.0) / light_dir[2]
    p = verts_board - t * light_dir
    p[..., 2] = 0.0
    return p
