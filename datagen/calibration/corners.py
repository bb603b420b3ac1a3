"""Checkerboard corner detection (cv2's sector-based detector, then the classic one) to sub-pixel accuracy."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from core.board import Board

SB_FLAGS = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY


class BoardNotFound(RuntimeError):
    """No checkerboard in an image; `tried` lists the detectors that failed."""

    def __init__(self, tried: Sequence[str]):
        self.tried = list(tried)
        super().__init__("checkerboard not found; tried: " + "; ".join(self.tried))


def to_gray(img: np.ndarray) -> np.ndarray:
    """8-bit grey image from a grey, BGR or BGRA image."""
    if img.ndim == 2:
        return img
    return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)


def detect_corners(gray: np.ndarray, board: Board) -> tuple[np.ndarray, str]:
    """Sub-pixel inner corners (N, 2) in the detector's row-major order, and the method used.

    Tries, in order: (1) findChessboardCorners (adaptive threshold) on a half-size image, refined
    by cornerSubPix at full size; (2) findChessboardCornersSB (accuracy mode) at full size;
    (3) SB at half size + cornerSubPix; (4) findChessboardCorners at full size + cornerSubPix.
    (1) first: on the synthetic photos it is both the most accurate (0.06 px RMS against the
    ground truth, SB 0.08 px) and ~100x faster (15 ms vs 1 s). Raises BoardNotFound listing
    what was tried."""
    pattern = board.pattern_size
    n = pattern[0] * pattern[1]
    classic = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    half = cv2.resize(gray, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    tried = []
    ok, c = cv2.findChessboardCorners(half, pattern, flags=classic)
    if ok and c is not None and len(c) == n:
        # half-size pixel centre i sits at full-size coordinate 2 i + 0.5
        return _subpix(gray, c.reshape(-1, 2) * 2 + 0.5), "findChessboardCorners(half)+cornerSubPix"
    tried.append("findChessboardCorners(adaptive threshold) at half size")
    ok, c = cv2.findChessboardCornersSB(gray, pattern, flags=SB_FLAGS)
    if ok and c is not None and len(c) == n:
        return c.reshape(-1, 2).astype(np.float64), "findChessboardCornersSB"
    tried.append("findChessboardCornersSB(normalize, exhaustive, accuracy) at full size")
    ok, c = cv2.findChessboardCornersSB(half, pattern, flags=SB_FLAGS)
    if ok and c is not None and len(c) == n:
        return _subpix(gray, c.reshape(-1, 2) * 2 + 0.5), "findChessboardCornersSB(half)+cornerSubPix"
    tried.append("findChessboardCornersSB at half size")
    ok, c = cv2.findChessboardCorners(gray, pattern, flags=classic)
    if ok and c is not None and len(c) == n:
        return _subpix(gray, c.reshape(-1, 2)), "findChessboardCorners+cornerSubPix"
    tried.append("findChessboardCorners(adaptive threshold) at full size")
    raise BoardNotFound(tried)


def _subpix(gray: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """cornerSubPix with a window of about a quarter of the local square size."""
    pts = np.ascontiguousarray(corners, np.float32).reshape(-1, 1, 2)
    spacing = np.median(np.linalg.norm(np.diff(corners.reshape(-1, 2), axis=0), axis=1))
    win = int(np.clip(spacing / 4, 3, 15))
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    cv2.cornerSubPix(gray, pts, (win, win), (-1, -1), crit)
    return pts.reshape(-1, 2).astype(np.float64)
