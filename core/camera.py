"""Camera maths shared by the renderer, the shards and prediction: the calibration files'
one reader, intrinsics of a resized image, the board -> camera transform of a calibration (OpenCV
convention) and its OpenGL counterpart, pinhole projection."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from core.errors import InputError


def scale_intrinsics(K: np.ndarray, src_size: Sequence[int], dst_size: Sequence[int]) -> np.ndarray:
    """K of an image resized from src (w, h) to dst (w, h), per axis (pixel centres preserved
    the way cv2.resize maps them: u' = (u + 0.5) * s - 0.5)."""
    sx, sy = dst_size[0] / src_size[0], dst_size[1] / src_size[1]
    K2 = np.asarray(K, float).copy()
    K2[0, :] *= sx
    K2[1, :] *= sy
    K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K2


def board_to_camera(rvec: npt.ArrayLike, tvec: npt.ArrayLike) -> np.ndarray:
    """4 x 4 transform from the board frame into the OpenCV camera frame."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, float).ravel()
    return T


# OpenCV camera axes (x right, y down, z forward) -> OpenGL's (x right, y up, z backward).
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def opengl_camera_pose(T_board_to_cv: np.ndarray) -> np.ndarray:
    """Pose (camera -> board) of the OpenGL camera that sees what the OpenCV camera sees."""
    return np.linalg.inv(T_board_to_cv) @ CV_TO_GL


def project(K: np.ndarray, T_board_to_cv: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Board-frame points (..., 3) to pixel coordinates (..., 2) of a distortion-free camera."""
    p = np.asarray(pts, float) @ T_board_to_cv[:3, :3].T + T_board_to_cv[:3, 3]
    uv = p @ np.asarray(K, float).T
    return uv[..., :2] / uv[..., 2:3]


def read_calibration(path: str | os.PathLike) -> dict[str, Any]:
    """A data/calibration/<id>.json file (DESIGN.md: K, dist, rvec, tvec, image_size, ...) as its
    dict, checked: K a 3 x 3 camera matrix with positive focal lengths, rvec and tvec finite
    3-vectors with the board in front of the camera, image_size two integers."""
    try:
        with open(path) as f:
            c = json.load(f)
    except FileNotFoundError as e:
        raise InputError(path, "file", "missing (has the calibrate stage run for this background?)") from e
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(path, "file", f"cannot read calibration: {e}") from e
    if not isinstance(c, dict):
        raise InputError(path, "file", "not a JSON object")
    for key in ("K", "rvec", "tvec", "image_size"):
        if key not in c:
            raise InputError(path, key, "missing")
    try:
        K = np.asarray(c["K"], float)
        rvec = np.asarray(c["rvec"], float).ravel()
        tvec = np.asarray(c["tvec"], float).ravel()
        size = [int(v) for v in c["image_size"]]
    except (TypeError, ValueError) as e:
        raise InputError(path, "K/rvec/tvec/image_size", f"not numbers: {e}") from e
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(path, "K", f"not a 3 x 3 camera matrix with positive focal lengths: {c['K']}")
    if rvec.shape != (3,) or tvec.shape != (3,) or not np.all(np.isfinite(np.r_[rvec, tvec])):
        raise InputError(path, "rvec/tvec", "expected two finite 3-vectors")
    if tvec[2] <= 0:
        raise InputError(path, "tvec", f"board origin behind the camera (z = {tvec[2]})")
    if len(size) != 2 or min(size) <= 0:
        raise InputError(path, "image_size", f"expected [width, height], got {c['image_size']}")
    return c
