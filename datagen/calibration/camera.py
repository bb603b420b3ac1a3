"""Intrinsics (cv2.calibrateCamera over views), undistortion and the board pose by PnP-RANSAC of one photo."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from core.board import Board
from datagen.calibration.corners import BoardNotFound, detect_corners, to_gray
from datagen.calibration.orientation import Orientation, resolve_orientation


@dataclass
class Intrinsics:
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    views_used: list[str]
    views_skipped: dict[str, str]
    per_view_rms_px: list[float]


def calibrate_intrinsics(views: Sequence[tuple[str, np.ndarray]], board: Board, min_views: int = 3) -> Intrinsics:
    """cv2.calibrateCamera (k1 k2 p1 p2 k3) over checkerboard views [(name, image)]; views where
    the board is not found are skipped and listed; fewer than `min_views` is an error."""
    obj = board.inner_corners().astype(np.float32)
    objs, imgs, used, skipped = [], [], [], {}
    size = None
    for name, img in views:
        gray = to_gray(img)
        if size is None:
            size = gray.shape[::-1]
        elif gray.shape[::-1] != size:
            skipped[name] = f"size {gray.shape[::-1]} differs from {size}"
            continue
        try:
            corners, _ = detect_corners(gray, board)
        except BoardNotFound as e:
            skipped[name] = str(e)
            continue
        objs.append(obj)
        imgs.append(corners.astype(np.float32).reshape(-1, 1, 2))
        used.append(name)
    if len(used) < min_views:
        raise ValueError(
            f"only {len(used)} calibration views with a detectable board (need {min_views}); skipped: {skipped}"
        )
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    # cv2 stubs want arrays for cameraMatrix / distCoeffs, but OpenCV takes None (estimate them)
    rms, K, dist, rvecs, tvecs, _, _, per_view = cv2.calibrateCameraExtended(  # type: ignore[call-overload]
        objs, imgs, size, None, None, flags=0, criteria=crit
    )
    return Intrinsics(K, dist.ravel()[:5], float(rms), used, skipped, [float(v) for v in per_view.ravel()])


def undistort_points(corners: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixel positions in the ideal image cv2.undistort(img, K, dist) makes (same K)."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.undistortPoints(
        np.ascontiguousarray(corners, np.float64).reshape(-1, 1, 2), K, dist, R=np.eye(3), P=K, criteria=crit
    )
    return out.reshape(-1, 2)


@dataclass
class Pose:
    rvec: np.ndarray
    tvec: np.ndarray
    inliers: np.ndarray
    rmse_px: float
    residuals_px: np.ndarray


def solve_pose(
    obj: np.ndarray, img_pts: np.ndarray, K: np.ndarray, threshold_px: float, confidence: float, iterations: int
) -> Pose:
    """Board pose from undistorted corners (dist = 0): cv2.solvePnPRansac, then
    Levenberg-Marquardt refinement on the inliers; RMSE over the inliers.

    OpenCV 5.1's solvePnPRansac is unreliable on these planar 7 x 7 grids (measured on the
    synthetic photos: with the ITERATIVE/AP3P minimal solvers it returns poses 14-100 px off, and
    with every solver an inlier list that does not match its own pose). So: RANSAC with SQPNP
    proposes a pose, IPPE on all corners proposes another, each is refined by LM on the corners
    within `threshold_px` of it (inliers recomputed from our own residuals, twice), and the one
    with more inliers, then lower RMSE, wins."""
    obj = np.ascontiguousarray(obj, np.float64)
    img_pts = np.ascontiguousarray(img_pts, np.float64)
    starts = []
    ok, rvec, tvec, _ = cv2.solvePnPRansac(
        obj,
        img_pts,
        K,
        None,
        iterationsCount=iterations,
        reprojectionError=threshold_px,
        confidence=confidence,
        flags=cv2.SOLVEPNP_SQPNP,
    )
    if ok:
        starts.append((rvec, tvec))
    ok, rvec, tvec = cv2.solvePnP(obj, img_pts, K, None, flags=cv2.SOLVEPNP_IPPE)
    if ok:
        starts.append((rvec, tvec))
    best: Pose | None = None
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    for rvec, tvec in starts:
        rvec, tvec = rvec.reshape(3, 1).copy(), tvec.reshape(3, 1).copy()
        for _ in range(2):
            inl = np.flatnonzero(_residuals(obj, img_pts, K, rvec, tvec) < threshold_px)
            if len(inl) < 6:
                break
            rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img_pts[inl], K, None, rvec, tvec, crit)
        res = _residuals(obj, img_pts, K, rvec, tvec)
        inl = np.flatnonzero(res < threshold_px)
        if len(inl) < 6:
            continue
        pose = Pose(rvec.ravel(), tvec.ravel(), inl, float(np.sqrt(np.mean(res[inl] ** 2))), res)
        if best is None or (len(inl), -pose.rmse_px) > (len(best.inliers), -best.rmse_px):
            best = pose
    if best is None:
        raise ValueError(f"PnP found no pose with at least 6 corners within {threshold_px} px")
    return best


def _residuals(obj: np.ndarray, img_pts: np.ndarray, K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
    return np.linalg.norm(proj.reshape(-1, 2) - img_pts, axis=1)


def line_straightness(grid_pts: np.ndarray, n: int) -> float:
    """Largest distance (px) of a corner from the least-squares line through its row or column
    of an n x n grid: 0 for a perfect pinhole image of a flat board."""
    g = np.asarray(grid_pts, float).reshape(n, n, 2)
    worst = 0.0
    for line in [*g, *g.transpose(1, 0, 2)]:
        c = line - line.mean(0)
        _, _, vt = np.linalg.svd(c)
        worst = max(worst, float(np.abs(c @ vt[1]).max()))
    return worst


def calibrate_photo(
    img: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    board: Board,
    threshold_px: float = 2.0,
    confidence: float = 0.999,
    iterations: int = 500,
) -> tuple[dict[str, Any], np.ndarray, Orientation]:
    """Detect, undistort, order and solve one photo. Returns the calibration record (the
    contract keys plus diagnostics), the undistorted image and the orientation decision."""
    gray = to_gray(img)
    corners, method = detect_corners(gray, board)
    und = cv2.undistort(img, K, dist)
    und_pts = undistort_points(corners, K, dist)
    orient = resolve_orientation(to_gray(und), und_pts, board, K)
    ordered = und_pts[orient.order]
    pose = solve_pose(board.inner_corners(), ordered, K, threshold_px, confidence, iterations)
    R, _ = cv2.Rodrigues(pose.rvec)
    record = {
        "K": K.tolist(),
        "dist": np.asarray(dist).ravel().tolist(),
        "rvec": pose.rvec.tolist(),
        "tvec": pose.tvec.tolist(),
        "reproj_rmse_px": pose.rmse_px,
        "inliers": int(len(pose.inliers)),
        "image_size": [int(img.shape[1]), int(img.shape[0])],
        "n_corners": int(len(ordered)),
        "outliers": [int(i) for i in np.setdiff1d(np.arange(len(ordered)), pose.inliers)],
        "detector": method,
        "orientation": orient.name,
        "orientation_ambiguous": orient.ambiguous,
        "camera_in_board": (-R.T @ pose.tvec).tolist(),
        "line_straightness_px": line_straightness(ordered, board.squares - 1),
        "corners_undistorted_px": ordered.tolist(),
        "corners_distorted_px": corners[orient.order].tolist(),
    }
    return record, und, orient
