"""Pixel labels: which block every rendered pixel shows, and the image hulls of the blocks."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from datagen.render.geometry import signed_distance

LABEL_TOLERANCE = 0.0015  # m: a depth-buffer point this close to a block's surface belongs to it
BELOW_BOARD = 0.0005  # m: points this far below the board plane are hidden by the table


def pixel_rays(K: np.ndarray, T_board_to_cv: np.ndarray, size: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (3,) and per-pixel ray (h, w, 3) in the board frame, scaled so that
    centre + depth * ray is the board point at camera-z `depth` (OpenCV pixel centres)."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    xy1 = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    R, t = T_board_to_cv[:3, :3], T_board_to_cv[:3, 3]
    return -R.T @ t, (xy1 @ R).astype(np.float32)  # rows: R^T @ xy1


def label_pixels(
    depth: np.ndarray,
    origin: tuple[int, int],
    centre: np.ndarray,
    rays: np.ndarray,
    transforms: np.ndarray,
    shapes: Sequence[str],
    size: float,
    windows: Sequence[tuple[int, int, int, int]],
) -> tuple[np.ndarray, np.ndarray]:
    """Block index per pixel of a region of the depth buffer (`depth`, its top-left pixel at
    `origin` of the image; rays: the whole image's, see pixel_rays).

    Each rendered pixel is unprojected to a board-frame point and given to the block whose
    surface it lies on (within LABEL_TOLERANCE; the nearest surface wins at seams), looking only
    inside each block's own window (x0, y0, x1, y1 in image pixels, inside the region: its
    projected hull's bounding box). Points below the board plane are hidden by the table.
    Returns (label (h, w) int16 with -1 = no block, below (h, w) bool)."""
    ox, oy = origin
    hh, ww = depth.shape
    below = (depth > 0) & (centre[2] + depth * rays[oy : oy + hh, ox : ox + ww, 2] < -BELOW_BOARD)
    label = np.full(depth.shape, -1, np.int16)
    best = np.full(depth.shape, LABEL_TOLERANCE, np.float32)
    inv = np.linalg.inv(transforms)
    for i, shape in enumerate(shapes):
        wx0, wy0, wx1, wy1 = windows[i]
        if wx1 <= wx0 or wy1 <= wy0:
            continue
        sl = (slice(wy0 - oy, wy1 - oy), slice(wx0 - ox, wx1 - ox))
        dw = depth[sl]
        p = centre + dw[..., None] * rays[wy0:wy1, wx0:wx1]
        q = p @ inv[i, :3, :3].T.astype(np.float32) + inv[i, :3, 3].astype(np.float32)
        sd = np.abs(signed_distance(shape, size, q))
        better = (sd < best[sl]) & (dw > 0)
        best[sl][better] = sd[better]
        label[sl][better] = i
    label[below] = -1
    return label, below


def hull_of(points_uv: np.ndarray) -> np.ndarray:
    """Convex hull (k, 2) float32 of projected points."""
    return cv2.convexHull(points_uv.astype(np.float32)).reshape(-1, 2)
