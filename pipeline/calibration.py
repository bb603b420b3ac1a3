"""Checkerboard calibration: corner detection, corner ordering in the board frame, intrinsics
(cv2.calibrateCamera), undistortion and the board pose by PnP-RANSAC.

Ordering rule (the board has 8 x 8 squares, so its 7 x 7 inner corners look the same under the
8 symmetries of the square; a detector's corner order is arbitrary among them). Of the 8
re-orderings of the detected grid we keep the one that
  1. puts square (0, 0) (and every square with i + j even) on a dark square of the photo,
  2. puts the camera above the board (camera centre z > 0 in the board frame; this rejects the
     4 mirror images), and
  3. puts the camera on the robot's side of the board: grid y grows towards the robot
     (pipeline/board.py), so the camera centre has y > side / 2. Between the two orderings left
     (180 degrees apart) this is the only difference.
User photos must therefore be taken from the robot's half of the table, the side of the board
nearest NICO, like the paper's photos; a camera straight above the centre is ambiguous and gets
a warning in the log.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import cv2
import numpy as np

from pipeline.board import Board

SB_FLAGS = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY


class BoardNotFound(RuntimeError):
    """No checkerboard in an image; `tried` lists the detectors that failed."""

    def __init__(self, tried: Sequence[str]):
        self.tried = list(tried)
        super().__init__("checkerboard not found; tried: " + "; ".join(self.tried))


# --------------------------------------------------------------------------------------------
# Detection
# --------------------------------------------------------------------------------------------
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


# --------------------------------------------------------------------------------------------
# Ordering
# --------------------------------------------------------------------------------------------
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
    order: np.ndarray           # index array into the detected corners
    camera_in_board: np.ndarray  # camera centre, board frame, from a first PnP
    ambiguous: bool = False
    rejected: dict[str, str] = field(default_factory=dict)


def resolve_orientation(gray_undist: np.ndarray, corners_undist: np.ndarray, board: Board,
                        K: np.ndarray) -> Orientation:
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
        raise ValueError("no ordering of the corners has a dark square (0,0) and the camera above the board: "
                         + "; ".join(f"{k}: {v}" for k, v in rejected.items()))
    keep.sort(key=lambda t: -t[2][1])  # robot's side: largest camera y in the board frame
    name, p, centre = keep[0]
    for other in keep[1:]:
        rejected[other[0]] = f"camera on the far side of the board (y = {other[2][1]:.3f} m)"
    ambiguous = abs(centre[1] - board.side / 2) < 0.02
    return Orientation(name, p, centre, ambiguous, rejected)


# --------------------------------------------------------------------------------------------
# Intrinsics, undistortion, pose
# --------------------------------------------------------------------------------------------
@dataclass
class Intrinsics:
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    views_used: list[str]
    views_skipped: dict[str, str]
    per_view_rms_px: list[float]


def calibrate_intrinsics(views: Sequence[tuple[str, np.ndarray]], board: Board,
                         min_views: int = 3) -> Intrinsics:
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
        raise ValueError(f"only {len(used)} calibration views with a detectable board (need {min_views}); "
                         f"skipped: {skipped}")
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, dist, rvecs, tvecs, _, _, per_view = cv2.calibrateCameraExtended(
        objs, imgs, size, None, None, flags=0, criteria=crit)
    return Intrinsics(K, dist.ravel()[:5], float(rms), used, skipped, [float(v) for v in per_view.ravel()])


def undistort_points(corners: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixel positions in the ideal image cv2.undistort(img, K, dist) makes (same K)."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.undistortPoints(np.ascontiguousarray(corners, np.float64).reshape(-1, 1, 2), K, dist,
                              R=np.eye(3), P=K, criteria=crit)
    return out.reshape(-1, 2)


@dataclass
class Pose:
    rvec: np.ndarray
    tvec: np.ndarray
    inliers: np.ndarray
    rmse_px: float
    residuals_px: np.ndarray


def solve_pose(obj: np.ndarray, img_pts: np.ndarray, K: np.ndarray, threshold_px: float,
               confidence: float, iterations: int) -> Pose:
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
    ok, rvec, tvec, _ = cv2.solvePnPRansac(obj, img_pts, K, None, iterationsCount=iterations,
                                           reprojectionError=threshold_px, confidence=confidence,
                                           flags=cv2.SOLVEPNP_SQPNP)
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


def calibrate_photo(img: np.ndarray, K: np.ndarray, dist: np.ndarray, board: Board,
                    threshold_px: float = 2.0, confidence: float = 0.999,
                    iterations: int = 500) -> tuple[dict[str, Any], np.ndarray, Orientation]:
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
        "K": K.tolist(), "dist": np.asarray(dist).ravel().tolist(),
        "rvec": pose.rvec.tolist(), "tvec": pose.tvec.tolist(),
        "reproj_rmse_px": pose.rmse_px, "inliers": int(len(pose.inliers)),
        "image_size": [int(img.shape[1]), int(img.shape[0])],
        "n_corners": int(len(ordered)), "outliers": [int(i) for i in np.setdiff1d(np.arange(len(ordered)), pose.inliers)],
        "detector": method, "orientation": orient.name, "orientation_ambiguous": orient.ambiguous,
        "camera_in_board": (-R.T @ pose.tvec).tolist(),
        "line_straightness_px": line_straightness(ordered, board.squares - 1),
        "corners_undistorted_px": ordered.tolist(),
        "corners_distorted_px": corners[orient.order].tolist(),
    }
    return record, und, orient


# --------------------------------------------------------------------------------------------
# Accuracy against ground truth and the contact sheet
# --------------------------------------------------------------------------------------------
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
        sheet[r * tile_h:(r + 1) * tile_h, c * tile_w:(c + 1) * tile_w] = cv2.resize(t, (tile_w, tile_h), interpolation=cv2.INTER_AREA)
    return sheet
