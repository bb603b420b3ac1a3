"""The camera model (intrinsics and distortion) and the camera poses around the board."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from core.board import Board
from core.nico_arm import HEAD


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics K (OpenCV pixel convention) plus OpenCV's 5-term distortion."""

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]  # (width, height)

    @classmethod
    def from_params(cls, cam: Mapping[str, Any]) -> CameraModel:
        """From `backgrounds.camera`: size [w, h], fx, fy, cx, cy, dist [k1 k2 p1 p2 k3]."""
        K = np.array([[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]], [0, 0, 1]], float)
        dist = np.asarray(cam["dist"], float)  # 5 terms: pipeline.params.backgrounds
        return cls(K=K, dist=dist, size=(int(cam["size"][0]), int(cam["size"][1])))

    def project(self, T_cw: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted pixel coordinates (N, 2) and depths (N,) of world points seen from T_cw."""
        T_wc = np.linalg.inv(T_cw)
        pc = np.asarray(points_world, float) @ T_wc[:3, :3].T + T_wc[:3, 3]
        rvec, _ = cv2.Rodrigues(T_wc[:3, :3])
        px, _ = cv2.projectPoints(
            np.asarray(points_world, float).reshape(-1, 1, 3), rvec, T_wc[:3, 3], self.K, self.dist
        )
        return px.reshape(-1, 2), pc[:, 2]


def look_at(
    eye: np.ndarray, target: np.ndarray, roll: float = 0.0, up: Sequence[float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """Camera -> world pose (OpenCV axes) at `eye` looking at `target`, image up ~ world `up`,
    then rolled by `roll` radians about the optical axis."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-6:  # looking straight down: any horizontal x will do
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    c, s = np.cos(roll), np.sin(roll)
    R = R @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, eye
    return T


def board_to_camera(board: Board, T_cw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """rvec, tvec (board frame -> camera frame, OpenCV) of a camera pose in the torso frame."""
    T_cb = np.linalg.inv(T_cw) @ board.board_to_torso()
    rvec, _ = cv2.Rodrigues(T_cb[:3, :3])
    return rvec.ravel(), T_cb[:3, 3].copy()


def sheet_outline(board: Board, extra: float = 0.0, n: int = 6) -> np.ndarray:
    """Board-frame points along the edge of the paper sheet grown by `extra` metres."""
    lo, hi = -board.margin - extra, board.side + board.margin + extra
    t = np.linspace(lo, hi, n)
    edges = [
        np.stack([t, np.full(n, lo)], 1),
        np.stack([t, np.full(n, hi)], 1),
        np.stack([np.full(n, lo), t], 1),
        np.stack([np.full(n, hi), t], 1),
    ]
    p = np.concatenate(edges)
    return np.concatenate([p, np.zeros((len(p), 1))], axis=1)


def board_in_view(cam: CameraModel, board: Board, T_cw: np.ndarray, extra: float, margin_px: float) -> bool:
    """Whether the sheet grown by `extra` metres projects inside the image with `margin_px`."""
    px, depth = cam.project(T_cw, board.to_torso(sheet_outline(board, extra)))
    w, h = cam.size
    return bool(
        np.all(depth > 0.05)
        and np.all(px[:, 0] >= margin_px)
        and np.all(px[:, 1] >= margin_px)
        and np.all(px[:, 0] <= w - 1 - margin_px)
        and np.all(px[:, 1] <= h - 1 - margin_px)
    )


def board_centre_world(board: Board) -> np.ndarray:
    return board.to_torso(np.array([board.side / 2, board.side / 2, 0.0]))


def head_eye_position(forward: float = 0.04, up: float = 0.05) -> np.ndarray:
    """NICO's eyes in the torso frame: head_z + head_y joint origins (head at rest), plus a few
    cm forward and up to the eyes' place in the face."""
    return np.add(HEAD[0].xyz, HEAD[1].xyz) + np.array([forward, 0.0, up])


def validation_camera(rng: np.random.Generator, cam: CameraModel, board: Board) -> np.ndarray:
    """A camera at NICO's eyes looking down at the board (small jitter), backed off along its
    line of sight just as far as needed to see the whole sheet plus a margin (the head is so
    close to the board that the sheet would otherwise touch the image border)."""
    for _ in range(200):
        eye = head_eye_position() + rng.uniform(-0.015, 0.015, 3)
        target = board_centre_world(board) + np.r_[rng.uniform(-0.015, 0.015, 2), 0.02]
        roll = np.radians(rng.uniform(-1.5, 1.5))
        back = _unit(eye - target)
        for retreat in np.arange(0.0, 0.30, 0.005):
            T = look_at(eye + retreat * back, target, roll)
            if board_in_view(cam, board, T, extra=0.02, margin_px=50):
                return T
    raise RuntimeError(
        "no validation camera near the head sees the whole board; "
        "check backgrounds.board.origin_in_torso and backgrounds.camera"
    )


def training_camera(rng: np.random.Generator, cam: CameraModel, board: Board) -> np.ndarray:
    """A camera on the robot's side of the board with varied distance, height, yaw and roll."""
    # Board +y points at the robot; yaw 0 = straight behind the board as seen from the robot.
    R_bw = board.board_to_torso()[:3, :3]
    for _ in range(2000):
        dist = rng.uniform(0.40, 0.80)
        elev = np.radians(rng.uniform(36.0, 72.0))
        yaw = np.radians(rng.uniform(-45.0, 45.0))
        dir_b = np.array([np.sin(yaw) * np.cos(elev), np.cos(yaw) * np.cos(elev), np.sin(elev)])
        target = board_centre_world(board) + R_bw @ np.r_[rng.uniform(-0.04, 0.04, 2), 0.0]
        target[2] += rng.uniform(0.0, 0.04)
        eye = target + dist * (R_bw @ dir_b)
        T = look_at(eye, target, np.radians(rng.uniform(-9.0, 9.0)))
        if board_in_view(cam, board, T, extra=0.03, margin_px=40):
            return T
    raise RuntimeError("no training camera pose sees the whole board")


def view_camera(rng: np.random.Generator, cam: CameraModel, board: Board, k: int) -> np.ndarray:
    """A dedicated calibration view: the board tilted and pushed towards image region k of a
    3 x 3 grid, as a careful lab calibration covers the whole frame."""
    w, h = cam.size
    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    R_bw = board.board_to_torso()[:3, :3]
    gu, gv = (k % 3) - 1, ((k // 3) % 3) - 1
    for attempt in range(3000):
        shrink = max(0.35, 1.0 - attempt / 1500)  # fall back towards the centre if needed
        dist = rng.uniform(0.30, 0.55)
        elev = np.radians(rng.uniform(40.0, 80.0))
        yaw = rng.uniform(0, 2 * np.pi)
        dir_b = np.array([np.sin(yaw) * np.cos(elev), np.cos(yaw) * np.cos(elev), np.sin(elev)])
        target = board_centre_world(board)
        T = look_at(target + dist * (R_bw @ dir_b), target, rng.uniform(-np.pi, np.pi))
        # Turn the camera so the board centre appears at the chosen image point.
        u = cx + shrink * (gu * 0.30 * w + rng.uniform(-0.06, 0.06) * w)
        v = cy + shrink * (gv * 0.28 * h + rng.uniform(-0.06, 0.06) * h)
        ray_w = T[:3, :3] @ _unit([(u - cx) / fx, (v - cy) / fy, 1.0])
        T[:3, :3] = _rotation_between(ray_w, T[:3, :3][:, 2]) @ T[:3, :3]
        if board_in_view(cam, board, T, extra=0.005, margin_px=12):
            return T
    raise RuntimeError(f"no calibration view {k} keeps the board inside the frame")


def _unit(v: Sequence[float] | np.ndarray) -> np.ndarray:
    arr = np.asarray(v, float)
    return arr / np.linalg.norm(arr)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b."""
    a, b = _unit(a), _unit(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        return np.eye(3)
    rvec = axis / s * np.arctan2(s, c)
    return cv2.Rodrigues(rvec)[0]
