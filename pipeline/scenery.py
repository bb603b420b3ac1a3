"""Procedural, photo-like lab scenes for the synthetic backgrounds: a checkerboard sheet on a
table, a cluttered room, varied lights, optional distractor toys, camera placement, and a real
camera's flaws (lens distortion, blur, vignetting, sensor noise).

World frame = NICO's torso frame (x forward, y left, z up, metres); the board sits where
`Board.board_to_torso()` puts it, so the table top is the plane z = origin_in_torso[2].
Camera poses are 4 x 4 camera -> world transforms with OpenCV camera axes (x right, y down,
z forward); pyrender's OpenGL camera is that pose times diag(1, -1, -1, 1).

Rendering: pyrender draws an ideal pinhole image (4x MSAA, optionally supersampled) that covers the
whole distorted field of view; `PhotoRenderer` then warps it into the distorted photo through the
exact inverse of OpenCV's distortion model, so the ground-truth K/dist/rvec/tvec reproduce every
pixel of the photo (cv2.projectPoints(board point, rvec, tvec, K, dist) lands on it).
"""
from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import cv2
import numpy as np

if not hasattr(np, "infty"):  # pyrender 0.1.45 still uses the alias NumPy 2 removed
    np.infty = np.inf  # type: ignore[attr-defined]

import pyrender  # noqa: E402
import pyrender.light  # noqa: E402
import pyrender.renderer  # noqa: E402
import trimesh  # noqa: E402

# Shadow maps at 1024^2 instead of pyrender's fixed 2048^2: on a software GL (llvmpipe, the CI
# machine) the 2048 shadow pass costs as much as the whole frame; 1024 still resolves the toys'
# and furniture's shadows on the table. Both modules copied the constant at import.
pyrender.light.SHADOW_TEX_SZ = pyrender.renderer.SHADOW_TEX_SZ = 1024

from collections.abc import MutableSet  # noqa: E402

from pipeline.board import Board  # noqa: E402
from pipeline.common import rng_for  # noqa: E402
from pipeline.nico_arm import HEAD  # noqa: E402

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
TABLE_KINDS = ("wood", "laminate", "cloth", "melamine", "linoleum")
TOY_KINDS = ("ball", "ring", "can", "capsule", "duck")

# --------------------------------------------------------------------------------------------
# A pyrender scene that draws the same way in every run
# --------------------------------------------------------------------------------------------
class _InsertionOrderedSet(MutableSet):
    """A set that iterates in insertion order (a dict's keys); set operators keep that order."""

    def __init__(self, items=()):
        self._items = dict.fromkeys(items)

    def __contains__(self, item) -> bool:
        return item in self._items

    def __iter__(self):
        return iter(list(self._items))

    def __len__(self) -> int:
        return len(self._items)

    def add(self, item) -> None:
        self._items[item] = None

    def discard(self, item) -> None:
        self._items.pop(item, None)

    def remove(self, item) -> None:
        del self._items[item]

    def copy(self) -> "_InsertionOrderedSet":
        return _InsertionOrderedSet(self._items)


class OrderedScene(pyrender.Scene):
    """A pyrender.Scene (0.1.45) whose node collections iterate in the order nodes were added.

    pyrender keeps a scene's nodes in plain sets of objects hashed by id(), so their iteration
    order follows memory addresses and changes from run to run. Two things in its renderer follow
    that order: the draw order of opaque meshes at the same distance from the camera (it sorts
    by the distance of each node's origin, and a mesh with its geometry in the vertices sits at
    the origin: most of a room), which decides which of two surfaces meeting at an edge or in a
    plane wins the depth test; and the order of the lights in the shader's sum (float
    rounding). Both changed a few pixels of a photo (up to ~50 levels) between identical runs.
    Here the draw order is pyrender's distance sort with ties in insertion order, and the lights
    are summed in insertion order (point, spot, then directional lights)."""

    _SETS = ("_nodes", "_mesh_nodes", "_point_light_nodes", "_spot_light_nodes",
             "_directional_light_nodes", "_camera_nodes")

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)  # no nodes yet: they are added (in order) afterwards
        self._ordered_sets()

    def _ordered_sets(self) -> None:
        for name in self._SETS:
            setattr(self, name, _InsertionOrderedSet(getattr(self, name)))

    def clear(self) -> None:
        super().clear()
        self._ordered_sets()


# --------------------------------------------------------------------------------------------
# Camera model and poses
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics K (OpenCV pixel convention) plus OpenCV's 5-term distortion."""

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]  # (width, height)

    @classmethod
    def from_params(cls, cam: Mapping[str, Any]) -> "CameraModel":
        """From `backgrounds.camera`: size [w, h], fx, fy, cx, cy, dist [k1 k2 p1 p2 k3]."""
        K = np.array([[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]], [0, 0, 1]], float)
        dist = np.asarray(cam["dist"], float)  # 5 terms: pipeline.params.backgrounds
        return cls(K=K, dist=dist, size=(int(cam["size"][0]), int(cam["size"][1])))

    def project(self, T_cw: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted pixel coordinates (N, 2) and depths (N,) of world points seen from T_cw."""
        T_wc = np.linalg.inv(T_cw)
        pc = np.asarray(points_world, float) @ T_wc[:3, :3].T + T_wc[:3, 3]
        rvec, _ = cv2.Rodrigues(T_wc[:3, :3])
        px, _ = cv2.projectPoints(np.asarray(points_world, float).reshape(-1, 1, 3), rvec,
                                  T_wc[:3, 3], self.K, self.dist)
        return px.reshape(-1, 2), pc[:, 2]


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0,
            up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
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
    edges = [np.stack([t, np.full(n, lo)], 1), np.stack([t, np.full(n, hi)], 1),
             np.stack([np.full(n, lo), t], 1), np.stack([np.full(n, hi), t], 1)]
    p = np.concatenate(edges)
    return np.concatenate([p, np.zeros((len(p), 1))], axis=1)


def board_in_view(cam: CameraModel, board: Board, T_cw: np.ndarray, extra: float,
                  margin_px: float) -> bool:
    """Whether the sheet grown by `extra` metres projects inside the image with `margin_px`."""
    px, depth = cam.project(T_cw, board.to_torso(sheet_outline(board, extra)))
    w, h = cam.size
    return bool(np.all(depth > 0.05) and np.all(px[:, 0] >= margin_px) and np.all(px[:, 1] >= margin_px)
                and np.all(px[:, 0] <= w - 1 - margin_px) and np.all(px[:, 1] <= h - 1 - margin_px))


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
    raise RuntimeError("no validation camera near the head sees the whole board; "
                       "check backgrounds.board.origin_in_torso and backgrounds.camera")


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


def _unit(v: Sequence[float]) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b."""
    a, b = _unit(a), _unit(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        return np.eye(3)
    rvec = axis / s * np.arctan2(s, c)
    return cv2.Rodrigues(rvec)[0]


# --------------------------------------------------------------------------------------------
# Procedural textures (float32 RGB in [0, 1], rows = v, columns = u)
# --------------------------------------------------------------------------------------------
def fbm(rng: np.random.Generator, shape: tuple[int, int], cells: float, octaves: int = 5,
        gain: float = 0.5, stretch: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Fractal value noise in [0, 1]: `cells` features across the larger side at octave 0;
    `stretch` (u, v) > 1 elongates features along that axis (wood grain, fibres)."""
    h, w = shape
    out = np.zeros(shape, np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        n = cells * 2 ** o
        gw = max(2, int(round(n * w / max(h, w) / stretch[0])) + 1)
        gh = max(2, int(round(n * h / max(h, w) / stretch[1])) + 1)
        small = rng.random((gh, gw), dtype=np.float32)
        out += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= gain
    out /= total
    lo, hi = np.percentile(out.ravel()[::97], [1, 99])  # a subsample: sorting 5 M values is slow
    return np.clip((out - np.float32(lo)) / np.float32(max(hi - lo, 1e-6)), 0, 1).astype(np.float32)


def _lerp(a: Sequence[float], b: Sequence[float], t: np.ndarray) -> np.ndarray:
    """RGB image a + (b - a) t, channel by channel (a broadcast over (h, w, 3) is ~10x slower)."""
    t = np.asarray(t, np.float32)
    if t.ndim < 2:
        return np.asarray(a, np.float32) + (np.asarray(b, np.float32) - np.asarray(a, np.float32)) * t
    return cv2.merge([np.float32(ac) + np.float32(bc - ac) * t for ac, bc in zip(map(float, a), map(float, b))])


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    """An RGB colour in [0, 1] from hue (degrees), saturation and value."""
    px = np.uint8([[[int(h / 2) % 180, int(s * 255), int(v * 255)]]])
    return cv2.cvtColor(px, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255


def wood_texture(rng: np.random.Generator, shape: tuple[int, int], plank_px: int) -> np.ndarray:
    """Planks with warped growth rings, fine stretched grain, per-plank tint and dark seams."""
    h, w = shape
    light = _hsv(rng.uniform(18, 34), rng.uniform(0.5, 0.75), rng.uniform(0.6, 0.88))
    dark = light * np.float32(rng.uniform(0.55, 0.75))
    yy = np.arange(h, dtype=np.float32)[:, None]
    n_planks = h // plank_px + 1
    # each plank its own ring pattern: shift the warp field per plank
    warp = fbm(rng, shape, 3, 4, stretch=(4, 1)) * 5.0 + (yy // plank_px) * 1.7
    rings = (0.5 + 0.5 * np.sin(2 * np.pi * (yy / rng.uniform(25, 60) + warp))) ** 3
    grain = fbm(rng, shape, 90, 3, stretch=(30, 1))
    t = np.clip(0.35 + 0.4 * grain + 0.25 * (1 - rings), 0, 1)
    img = _lerp(dark, light, t)
    tint = rng.uniform(0.85, 1.1, n_planks).astype(np.float32)
    row = tint[(yy // plank_px).astype(int).ravel()] * np.where((yy.ravel() % plank_px) < 2, 0.5, 1.0)
    img *= row.astype(np.float32)[:, None, None]  # per-plank tint and dark seams, one factor per row
    return np.clip(img, 0, 1)


def laminate_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Plastic laminate: one colour, fine speckle, faint cloudy variation."""
    base = _hsv(rng.uniform(0, 360), rng.uniform(0.1, 0.45), rng.uniform(0.45, 0.8))
    cloud = fbm(rng, shape, 4, 4)
    speck = rng.random(shape, dtype=np.float32)
    t = 0.92 + 0.1 * cloud + 0.06 * (speck - 0.5)
    return np.clip(base * t[..., None], 0, 1)


def cloth_texture(rng: np.random.Generator, shape: tuple[int, int], period: float) -> np.ndarray:
    """Woven tablecloth: warp and weft threads with uneven thickness and a few folds."""
    h, w = shape
    base = _hsv(rng.uniform(0, 360), rng.uniform(0.35, 0.75), rng.uniform(0.35, 0.7))
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    warp = 0.5 + 0.5 * np.sin(2 * np.pi * u / period)
    weft = 0.5 + 0.5 * np.sin(2 * np.pi * v / period)
    thread_u = rng.uniform(0.85, 1.1, w).astype(np.float32)[None, :]
    thread_v = rng.uniform(0.85, 1.1, h).astype(np.float32)[:, None]
    weave = 0.75 + 0.25 * (warp * thread_u + weft * thread_v) / 2
    folds = 0.85 + 0.15 * fbm(rng, shape, 3, 3, stretch=(1, 4))
    return np.clip(base * (weave * folds)[..., None], 0, 1)


def melamine_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Near-white melamine with smudges: low contrast against the sheet's white margin."""
    base = np.float32(rng.uniform(0.78, 0.9)) * _hsv(rng.uniform(30, 60), 0.06, 1.0)
    smudge = fbm(rng, shape, 8, 5)
    return np.clip(base * (0.95 + 0.07 * smudge)[..., None], 0, 1)


def linoleum_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Speckled linoleum: a base colour with flecks of two other colours."""
    base = _hsv(rng.uniform(0, 360), rng.uniform(0.15, 0.45), rng.uniform(0.4, 0.7))
    img = np.broadcast_to(base, (*shape, 3)).copy()
    for _ in range(2):
        fleck = _hsv(rng.uniform(0, 360), rng.uniform(0.1, 0.5), rng.uniform(0.2, 0.95))
        mask = fbm(rng, shape, 220, 2) > rng.uniform(0.8, 0.9)
        img[mask] = fleck
    return np.clip(img * (0.93 + 0.1 * fbm(rng, shape, 5, 3))[..., None], 0, 1)


def table_texture(rng: np.random.Generator, kind: str, shape: tuple[int, int]) -> np.ndarray:
    """One of TABLE_KINDS."""
    if kind == "wood":
        return wood_texture(rng, shape, plank_px=int(rng.uniform(0.12, 0.2) * shape[0]))
    if kind == "laminate":
        return laminate_texture(rng, shape)
    if kind == "cloth":
        return cloth_texture(rng, shape, period=rng.uniform(3.5, 5.0))
    if kind == "melamine":
        return melamine_texture(rng, shape)
    if kind == "linoleum":
        return linoleum_texture(rng, shape)
    raise ValueError(f"unknown table kind {kind!r}; expected one of {TABLE_KINDS}")


_WORDS = ("LAB", "ROBOT", "NICO", "SEMINAR", "Neural Nets", "Exit", "Vision", "2019", "Talk",
          "Grasping", "Poster", "Hamburg", "Deep Learning", "WTM", "Meeting 10:00")


def wall_texture(rng: np.random.Generator, shape: tuple[int, int], metres: float) -> np.ndarray:
    """Painted wall with posters, a whiteboard or a notice board; `metres` = wall width."""
    h, w = shape
    paint = _hsv(rng.uniform(0, 360), rng.uniform(0.03, 0.25), rng.uniform(0.65, 0.9))
    img = paint * (0.94 + 0.08 * fbm(rng, shape, 6, 4))[..., None]
    img = np.ascontiguousarray(np.clip(img, 0, 1) * 255).astype(np.uint8)  # cv2 text needs uint8

    def c8(rgb: Any) -> list[float]:
        return [float(x) * 255 for x in rgb]
    ppm = w / metres
    for _ in range(int(rng.integers(2, 6))):
        pw, ph = int(rng.uniform(0.35, 1.0) * ppm), int(rng.uniform(0.45, 0.9) * ppm)
        x0, y0 = int(rng.uniform(0, w - pw)), int(rng.uniform(0.1 * h, 0.6 * h))
        kind = rng.integers(3)
        if kind == 0:   # poster: coloured panel, title and text lines
            bg = _hsv(rng.uniform(0, 360), rng.uniform(0.2, 0.8), rng.uniform(0.5, 0.95))
            cv2.rectangle(img, (x0, y0), (x0 + pw, y0 + ph), c8(bg), -1)
            cv2.rectangle(img, (x0 + pw // 10, y0 + ph // 3), (x0 + pw // 2, y0 + 2 * ph // 3),
                          c8(_hsv(rng.uniform(0, 360), 0.6, 0.6)), -1)
            cv2.putText(img, str(rng.choice(_WORDS)), (x0 + pw // 12, y0 + ph // 5),
                        cv2.FONT_HERSHEY_SIMPLEX, pw / 400, c8((0.1, 0.1, 0.1)), max(1, pw // 150))
            for k in range(5):
                yl = y0 + ph // 3 + k * ph // 12
                cv2.line(img, (x0 + pw // 2 + 10, yl), (x0 + pw - 10, yl), c8((0.2, 0.2, 0.2)), 2)
        elif kind == 1:  # whiteboard with scribbles
            cv2.rectangle(img, (x0, y0), (x0 + pw, y0 + ph), c8((0.6, 0.6, 0.62)), -1)
            cv2.rectangle(img, (x0 + 6, y0 + 6), (x0 + pw - 6, y0 + ph - 6), c8((0.93, 0.94, 0.95)), -1)
            for _ in range(6):
                pts = np.stack([rng.uniform(x0 + 20, x0 + pw - 20, 5),
                                rng.uniform(y0 + 20, y0 + ph - 20, 5)], 1).astype(np.int32)
                col = [(0.1, 0.2, 0.7), (0.7, 0.1, 0.1), (0.1, 0.1, 0.1)][int(rng.integers(3))]
                cv2.polylines(img, [pts], False, c8(col), 3)
        else:            # cork notice board with pinned notes
            cv2.rectangle(img, (x0, y0), (x0 + pw, y0 + ph), c8((0.6, 0.45, 0.3)), -1)
            for _ in range(8):
                nw, nh = int(rng.uniform(0.08, 0.2) * ppm), int(rng.uniform(0.1, 0.25) * ppm)
                nx, ny = int(rng.uniform(x0, x0 + pw - nw)), int(rng.uniform(y0, y0 + ph - nh))
                col = _hsv(rng.uniform(0, 360), rng.uniform(0, 0.5), rng.uniform(0.8, 1.0))
                cv2.rectangle(img, (nx, ny), (nx + nw, ny + nh), c8(col), -1)
    # skirting board
    cv2.rectangle(img, (0, int(0.95 * h)), (w, h), c8(paint * 0.5), -1)
    return img.astype(np.float32) / 255


def floor_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Parquet, carpet or tiles."""
    kind = int(rng.integers(3))
    if kind == 0:
        return wood_texture(rng, shape, plank_px=max(8, shape[0] // 20))
    if kind == 1:
        base = _hsv(rng.uniform(0, 360), rng.uniform(0.1, 0.4), rng.uniform(0.25, 0.5))
        return np.clip(base * (0.8 + 0.3 * fbm(rng, shape, 200, 3))[..., None], 0, 1)
    img = laminate_texture(rng, shape)
    step = shape[0] // 8
    img[::step, :] *= 0.6
    img[:, ::step] *= 0.6
    return img


# --------------------------------------------------------------------------------------------
# Meshes
# --------------------------------------------------------------------------------------------
def srgb_to_linear(rgb: Any) -> np.ndarray:
    """Linear-light values of sRGB colours: pyrender treats factors and vertex colours as linear
    (only textures are decoded from sRGB) and gamma-encodes its output."""
    c = np.clip(np.asarray(rgb, np.float64), 0, 1)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _material(rgb: Sequence[float] = (1, 1, 1), roughness: float = 0.8, metallic: float = 0.0,
              texture: np.ndarray | None = None, emissive: Sequence[float] | None = None
              ) -> pyrender.MetallicRoughnessMaterial:
    tex = None
    if texture is not None:
        # RGBA: 4-byte texels keep every row 4-byte aligned (GL's default unpack alignment);
        # RGB rows of a width not divisible by 4 come out sheared and colour-shifted.
        rgb8 = (np.clip(texture, 0, 1) * 255 + 0.5).astype(np.uint8)
        tex = pyrender.Texture(source=cv2.cvtColor(rgb8, cv2.COLOR_RGB2RGBA), source_channels="RGBA")
    return pyrender.MetallicRoughnessMaterial(
        baseColorFactor=[*map(float, srgb_to_linear(rgb)), 1.0], baseColorTexture=tex, metallicFactor=metallic,
        roughnessFactor=roughness, emissiveFactor=None if emissive is None else list(emissive),
        emissiveTexture=tex if emissive is not None else None)


def quad_mesh(corners: np.ndarray, material: pyrender.Material) -> pyrender.Mesh:
    """A textured quad; corners (4, 3) in order (u0v0, u1v0, u1v1, u0v1), counter-clockwise
    seen from the side it faces. Texture row 0 is v = 1 (top of the image at the far edge)."""
    corners = np.asarray(corners, np.float32)
    n = np.cross(corners[1] - corners[0], corners[3] - corners[0])
    n = (n / np.linalg.norm(n)).astype(np.float32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    prim = pyrender.Primitive(positions=corners, normals=np.tile(n, (4, 1)), texcoord_0=uv,
                              indices=np.array([[0, 1, 2], [0, 2, 3]], np.uint32), material=material)
    return pyrender.Mesh([prim])


def trimesh_node(mesh: trimesh.Trimesh, rgb: Sequence[float], roughness: float = 0.7,
                 smooth: bool = False, metallic: float = 0.0) -> pyrender.Mesh:
    return pyrender.Mesh.from_trimesh(mesh, material=_material(rgb, roughness, metallic), smooth=smooth)


class BoxBatch:
    """Flat-coloured boxes collected into one vertex-coloured mesh per roughness: shelves full
    of books would otherwise cost a draw call and a material each."""

    def __init__(self) -> None:
        self.parts: dict[float, list[trimesh.Trimesh]] = {}

    def add(self, extents: Sequence[float], centre: Sequence[float], rgb: Sequence[float],
            yaw: float = 0.0, roughness: float = 0.75) -> None:
        T = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])
        T[:3, 3] = centre
        m = trimesh.creation.box(extents, transform=T)
        # pyrender multiplies the shaded linear colour by COLOR_0, hence linear vertex colours
        lin = np.r_[srgb_to_linear(rgb), 1.0]
        m.visual.vertex_colors = np.tile((lin * 255 + 0.5).astype(np.uint8), (len(m.vertices), 1))
        self.parts.setdefault(round(float(roughness), 2), []).append(m)

    def add_to(self, scene: pyrender.Scene) -> None:
        for rough, parts in self.parts.items():
            merged = trimesh.util.concatenate(parts)
            scene.add(pyrender.Mesh.from_trimesh(merged, material=_material((1, 1, 1), rough), smooth=False))


def board_mesh(board: Board, white: float, black: float) -> pyrender.Mesh:
    """The paper sheet at board z = 0: each square and each margin strip its own flat-coloured
    quad, so edges are exact geometry (sharp, unbiased corners) rather than a filtered texture."""
    n, s, m = board.squares, board.square_size, board.margin
    quads, cols = [], []
    for i in range(n):
        for j in range(n):
            quads.append([(i * s, j * s), ((i + 1) * s, j * s), ((i + 1) * s, (j + 1) * s), (i * s, (j + 1) * s)])
            cols.append(black if (i + j) % 2 == 0 else white)
    lo, hi = -m, board.side + m
    for a, b in [((lo, lo), (hi, 0.0)), ((lo, board.side), (hi, hi)),
                 ((lo, 0.0), (0.0, board.side)), ((board.side, 0.0), (hi, board.side))]:
        quads.append([(a[0], a[1]), (b[0], a[1]), (b[0], b[1]), (a[0], b[1])])
        cols.append(white)
    q = np.asarray(quads, np.float32)                       # (Q, 4, 2)
    pos = np.concatenate([q, np.zeros((*q.shape[:2], 1), np.float32)], axis=2).reshape(-1, 3)
    T = board.board_to_torso()
    pos = (pos @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    normal = T[:3, 2].astype(np.float32)
    col = np.repeat(srgb_to_linear(np.asarray(cols)).astype(np.float32), 4)
    rgba = np.stack([col, col, col * 0.97, np.ones_like(col)], axis=1)
    base = np.arange(len(q), dtype=np.uint32)[:, None] * 4
    idx = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]]).astype(np.uint32)
    prim = pyrender.Primitive(positions=pos, normals=np.tile(normal, (len(pos), 1)), color_0=rgba,
                              indices=idx, material=_material((1, 1, 1), roughness=0.9))
    return pyrender.Mesh([prim])


# --------------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------------
@dataclass
class SceneSpec:
    """What a background shows; everything drawn from one seeded generator."""

    table_kind: str
    distractors: bool
    light_scale: float = 1.0
    notes: dict[str, Any] = field(default_factory=dict)


def _colour_temperature(rng: np.random.Generator) -> np.ndarray:
    """Lamp colours from warm tungsten to cool daylight."""
    warm, cool = np.array([1.0, 0.78, 0.55]), np.array([0.82, 0.9, 1.0])
    return _lerp(warm, cool, np.array(rng.uniform(0, 1)))[()]


def _gl_pose_looking(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Pose whose -z axis points from eye to target (pyrender lights and cameras)."""
    return look_at(eye, target) @ GL_FROM_CV


def build_scene(rng: np.random.Generator, board: Board, spec: SceneSpec, T_cw: np.ndarray,
                cam: CameraModel) -> pyrender.Scene:
    """Table with the checkerboard sheet, room, furniture, lights and (optionally) toys."""
    z0 = board.origin_in_torso[2]
    centre = board_centre_world(board)
    ambient = rng.uniform(0.12, 0.3) * _colour_temperature(rng)
    scene = OrderedScene(ambient_light=ambient, bg_color=[0.3, 0.3, 0.3, 1.0])

    # Table: top quad with a procedural surface, slightly below the sheet (paper thickness).
    tx0, tx1 = centre[0] - rng.uniform(0.4, 0.5), centre[0] + rng.uniform(0.45, 0.65)
    ty0, ty1 = centre[1] - rng.uniform(0.5, 0.7), centre[1] + rng.uniform(0.5, 0.7)
    zt = z0 - 0.0003
    tex_h = 2048
    tex_w = int(tex_h * (ty1 - ty0) / (tx1 - tx0))
    top = table_texture(rng, spec.table_kind, (tex_h, min(tex_w, 4096)))
    rough = {"wood": 0.75, "laminate": 0.6, "cloth": 0.95, "melamine": 0.55, "linoleum": 0.75}
    scene.add(quad_mesh([[tx1, ty0, zt], [tx1, ty1, zt], [tx0, ty1, zt], [tx0, ty0, zt]],
                        _material(roughness=rough[spec.table_kind], texture=top)))
    boxes = BoxBatch()
    edge_rgb = top.reshape(-1, 3)[::101].mean(0) * 0.7
    thick = 0.03
    boxes.add([tx1 - tx0, ty1 - ty0, thick], [(tx0 + tx1) / 2, (ty0 + ty1) / 2, zt - thick / 2 - 1e-4], edge_rgb)
    floor_z = z0 - rng.uniform(0.68, 0.76)
    for lx in (tx0 + 0.04, tx1 - 0.04):
        for ly in (ty0 + 0.04, ty1 - 0.04):
            leg_top = zt - thick - 0.001  # below the top slab: no z-fighting with the surface
            boxes.add([0.04, 0.04, leg_top - floor_z], [lx, ly, (leg_top + floor_z) / 2], edge_rgb * 0.8)
    scene.add(board_mesh(board, white=rng.uniform(0.82, 0.95), black=rng.uniform(0.03, 0.08)))

    # Room: floor, walls, ceiling.
    rx0, rx1 = -rng.uniform(1.5, 2.2), rng.uniform(1.8, 2.8)
    ry0, ry1 = -rng.uniform(1.8, 2.6), rng.uniform(1.8, 2.6)
    ceil_z = z0 + rng.uniform(1.7, 2.1)
    scene.add(quad_mesh([[rx0, ry0, floor_z], [rx1, ry0, floor_z], [rx1, ry1, floor_z], [rx0, ry1, floor_z]],
                        _material(roughness=0.8, texture=floor_texture(rng, (1024, 1024)))))
    scene.add(quad_mesh([[rx0, ry0, ceil_z], [rx0, ry1, ceil_z], [rx1, ry1, ceil_z], [rx1, ry0, ceil_z]],
                        _material(_hsv(0, 0, rng.uniform(0.8, 0.95)), roughness=0.9)))
    wall_h = ceil_z - floor_z
    walls = [  # (bottom-left, bottom-right) seen from inside the room
        ((rx1, ry1), (rx1, ry0)), ((rx1, ry0), (rx0, ry0)), ((rx0, ry0), (rx0, ry1)), ((rx0, ry1), (rx1, ry1))]
    for k, ((ax, ay), (bx, by)) in enumerate(walls):
        width = float(np.hypot(bx - ax, by - ay))
        tex = wall_texture(rng, (512, int(512 * width / wall_h)), width)
        scene.add(quad_mesh([[ax, ay, floor_z], [bx, by, floor_z], [bx, by, ceil_z], [ax, ay, ceil_z]],
                            _material(roughness=0.9, texture=tex)))
        if k in (0, 3) and rng.random() < 0.7:  # a bright window in the front or left wall
            f = rng.uniform(0.2, 0.6)
            a, b = np.array([ax, ay, 0.0]), np.array([bx, by, 0.0])
            inward = _unit(np.cross(b - a, [0.0, 0.0, 1.0])) * 0.01
            p0, p1 = a + (b - a) * f + inward, a + (b - a) * (f + 0.3) + inward
            zlo, zhi = floor_z + 0.9, min(ceil_z - 0.2, floor_z + 2.1)
            sky = np.ascontiguousarray(_lerp([0.95, 0.97, 1.0], [0.55, 0.7, 0.95],
                                             np.linspace(1, 0, 64, dtype=np.float32)[:, None].repeat(64, 1)))
            sky[:, 30:34] = 0.85   # window bars
            sky[30:34, :] = 0.85
            scene.add(quad_mesh([p0 + [0, 0, zlo], p1 + [0, 0, zlo], p1 + [0, 0, zhi], p0 + [0, 0, zhi]],
                                _material(roughness=1.0, texture=sky, emissive=[0.9, 0.9, 0.9])))

    _add_furniture(rng, scene, boxes, (rx0, rx1, ry0, ry1), floor_z, (tx0, tx1, ty0, ty1), zt)
    spec.notes["table_clutter"] = _add_table_clutter(rng, scene, boxes, board, (tx0, tx1, ty0, ty1), zt)
    if spec.distractors:
        spec.notes["toys"] = _add_toys(rng, scene, board, (tx0, tx1, ty0, ty1), zt, T_cw, cam)

    boxes.add_to(scene)

    # Lights: a ceiling spot that casts shadows (the only shadow pass: it dominates render time
    # on a software GL), maybe a second lamp and window daylight, and a weak fill.
    eye = np.array([centre[0] + rng.uniform(-0.9, 0.9), centre[1] + rng.uniform(-1.0, 1.0), ceil_z - 0.05])
    aim = centre + np.r_[rng.uniform(-0.25, 0.25, 2), 0.0]
    d2 = float(np.sum((eye - aim) ** 2))
    scene.add(pyrender.SpotLight(color=_colour_temperature(rng), intensity=rng.uniform(2.0, 4.0) * d2 * spec.light_scale,
                                 innerConeAngle=0.45, outerConeAngle=0.85), pose=_gl_pose_looking(eye, aim))
    if rng.random() < 0.5:
        lamp = np.array([centre[0] + rng.uniform(-0.8, 0.8), centre[1] + rng.uniform(-1.0, 1.0), ceil_z - 0.3])
        d2 = float(np.sum((lamp - centre) ** 2))
        scene.add(pyrender.PointLight(color=_colour_temperature(rng), intensity=rng.uniform(0.5, 1.5) * d2 * spec.light_scale),
                  pose=_translation(lamp))
    if rng.random() < 0.6:
        sun_dir = _unit([rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(0.8, 2.0)])
        scene.add(pyrender.DirectionalLight(color=[1.0, 0.97, 0.92], intensity=rng.uniform(0.5, 2.0) * spec.light_scale),
                  pose=_gl_pose_looking(centre - sun_dir, centre))
    fill = np.array([centre[0] - rng.uniform(0.3, 0.8), centre[1] + rng.uniform(-0.8, 0.8), z0 + rng.uniform(0.6, 1.0)])
    scene.add(pyrender.PointLight(color=_colour_temperature(rng), intensity=rng.uniform(0.2, 0.6) * spec.light_scale),
              pose=_translation(fill))
    return scene


def _translation(p: Sequence[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def _add_furniture(rng: np.random.Generator, scene: pyrender.Scene, boxes: BoxBatch, room: tuple[float, ...],
                   floor_z: float, table: tuple[float, ...], zt: float) -> None:
    """Shelves with books, cabinets, a desk with a monitor, chairs, plants, boxes: room clutter
    along the walls, clear of the table."""
    rx0, rx1, ry0, ry1 = room
    tx0, tx1, ty0, ty1 = table
    slots = []
    for _ in range(int(rng.integers(6, 11))):
        side = int(rng.integers(3))
        if side == 0:   # along the front wall
            x, y, yaw = rx1 - 0.3, rng.uniform(ry0 + 0.5, ry1 - 0.5), np.pi / 2
        elif side == 1:
            x, y, yaw = rng.uniform(tx1 + 0.3, rx1 - 0.5), ry0 + 0.3, 0.0
        else:
            x, y, yaw = rng.uniform(tx1 + 0.3, rx1 - 0.5), ry1 - 0.3, 0.0
        if any(np.hypot(x - a, y - b) < 0.7 for a, b in slots):
            continue
        slots.append((x, y))
        kind = int(rng.integers(5))
        wood = _hsv(rng.uniform(20, 40), rng.uniform(0.2, 0.6), rng.uniform(0.3, 0.8))
        if kind == 0:   # shelf with books
            hgt, wid, dep = rng.uniform(1.2, 2.0), rng.uniform(0.6, 1.0), 0.3
            frame = wood if rng.random() < 0.5 else _hsv(0, 0, rng.uniform(0.6, 0.95))
            for sgn in (-1, 1):
                boxes.add([dep, 0.02, hgt] if yaw else [0.02, dep, hgt], [x + (0 if yaw else sgn * wid / 2), y + (sgn * wid / 2 if yaw else 0), floor_z + hgt / 2], frame)
            n_shelf = int(hgt / 0.35)
            for k in range(n_shelf + 1):
                zk = floor_z + 0.05 + k * (hgt - 0.05) / n_shelf
                boxes.add([dep, wid, 0.02] if yaw else [wid, dep, 0.02], [x, y, zk], frame)
                if k < n_shelf:
                    pos = -wid / 2 + 0.03
                    while pos < wid / 2 - 0.06:
                        bw, bh = rng.uniform(0.02, 0.06), rng.uniform(0.18, 0.3)
                        c = _hsv(rng.uniform(0, 360), rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.9))
                        off = pos + bw / 2
                        boxes.add([0.2, bw, bh] if yaw else [bw, 0.2, bh], [x + (0 if yaw else off), y + (off if yaw else 0), zk + 0.01 + bh / 2], c)
                        pos += bw + 0.003
        elif kind == 1:  # cabinet
            e = [rng.uniform(0.4, 0.6), rng.uniform(0.6, 1.2), rng.uniform(0.7, 1.1)]
            boxes.add(e, [x, y, floor_z + e[2] / 2], _hsv(rng.uniform(0, 360), rng.uniform(0, 0.3), rng.uniform(0.4, 0.9)), yaw=yaw)
        elif kind == 2:  # desk with monitor
            boxes.add([0.7, 1.2, 0.03], [x, y, floor_z + 0.72], wood, yaw=yaw)
            boxes.add([0.05, 0.05, 0.72], [x, y, floor_z + 0.36], wood * 0.6)
            boxes.add([0.03, 0.55, 0.33], [x, y, floor_z + 0.95], (0.05, 0.05, 0.06), yaw=yaw, roughness=0.3)
        elif kind == 3:  # plant
            pot = trimesh.creation.cylinder(radius=0.15, height=0.3)
            pot.apply_translation([x, y, floor_z + 0.15])
            scene.add(trimesh_node(pot, _hsv(rng.uniform(0, 40), 0.5, 0.6), smooth=True))
            for _ in range(8):
                leaf = trimesh.creation.icosphere(2, radius=rng.uniform(0.08, 0.16))
                leaf.apply_translation([x + rng.uniform(-0.15, 0.15), y + rng.uniform(-0.15, 0.15), floor_z + rng.uniform(0.4, 0.9)])
                scene.add(trimesh_node(leaf, _hsv(rng.uniform(90, 140), 0.6, rng.uniform(0.25, 0.5)), smooth=True))
        else:            # stacked cardboard boxes
            zc = floor_z
            for _ in range(int(rng.integers(1, 4))):
                e = [rng.uniform(0.3, 0.5), rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.4)]
                boxes.add(e, [x, y, zc + e[2] / 2], _hsv(rng.uniform(25, 35), 0.45, rng.uniform(0.5, 0.7)), yaw=rng.uniform(-0.3, 0.3))
                zc += e[2]
    # chairs near the table's far side
    for _ in range(int(rng.integers(0, 3))):
        cx, cy = tx1 + rng.uniform(0.15, 0.35), rng.uniform(ty0, ty1)
        c = _hsv(rng.uniform(0, 360), rng.uniform(0.2, 0.7), rng.uniform(0.2, 0.6))
        seat_z = floor_z + 0.45
        boxes.add([0.42, 0.42, 0.05], [cx, cy, seat_z], c)
        boxes.add([0.04, 0.42, 0.45], [cx + 0.2, cy, seat_z + 0.25], c)
        boxes.add([0.04, 0.04, 0.45], [cx, cy, floor_z + 0.22], (0.2, 0.2, 0.2), roughness=0.3)


def _far_from_sheet(board: Board, p_board: np.ndarray, clearance: float) -> bool:
    lo, hi = -board.margin - clearance, board.side + board.margin + clearance
    return not (lo < p_board[0] < hi and lo < p_board[1] < hi)


def _add_table_clutter(rng: np.random.Generator, scene: pyrender.Scene, boxes: BoxBatch, board: Board,
                       table: tuple[float, ...], zt: float) -> int:
    """A mug, a laptop, a pen or loose papers at the table's far end, well clear of the sheet
    (everyday room clutter, not the paper's distractor toys); returns how many."""
    tx0, tx1, ty0, ty1 = table
    T_wb = np.linalg.inv(board.board_to_torso())
    count = 0
    for _ in range(int(rng.integers(0, 4))):
        for _try in range(30):
            p = np.array([rng.uniform(tx0 + 0.1, tx1 - 0.1), rng.uniform(ty0 + 0.1, ty1 - 0.1), zt])
            pb = T_wb[:3, :3] @ p + T_wb[:3, 3]
            if _far_from_sheet(board, pb, 0.22) and pb[1] < board.side * 0.6:
                break
        else:
            continue
        count += 1
        kind = int(rng.integers(4))
        if kind == 0:
            mug = trimesh.creation.cylinder(radius=0.04, height=0.1)
            mug.apply_translation(p + [0, 0, 0.05])
            scene.add(trimesh_node(mug, _hsv(rng.uniform(0, 360), rng.uniform(0, 0.7), rng.uniform(0.4, 0.95)), 0.3, smooth=True))
        elif kind == 1:
            yaw = rng.uniform(-0.5, 0.5)
            boxes.add([0.24, 0.33, 0.02], p + [0, 0, 0.01], (0.55, 0.56, 0.58), yaw=yaw, roughness=0.35)
        elif kind == 2:
            pen = trimesh.creation.cylinder(radius=0.005, height=0.14)
            pen.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [np.cos(rng.uniform(0, 3)), np.sin(rng.uniform(0, 3)), 0]))
            pen.apply_translation(p + [0, 0, 0.005])
            scene.add(trimesh_node(pen, _hsv(rng.uniform(0, 360), 0.8, 0.6), 0.3, smooth=True))
        else:
            boxes.add([0.21, 0.297, 0.0005], p + [0, 0, 0.0003], (0.9, 0.9, 0.88), yaw=rng.uniform(-0.6, 0.6), roughness=0.9)
    return count


def toy_mesh(rng: np.random.Generator, kind: str) -> tuple[list[trimesh.Trimesh], list[np.ndarray], float, float]:
    """A toy that is neither a cube nor a pyramid: parts (resting on z = 0), their colours,
    its bounding radius and height."""
    c = _hsv(rng.uniform(0, 360), rng.uniform(0.6, 1.0), rng.uniform(0.6, 1.0))
    if kind == "ball":
        r = rng.uniform(0.02, 0.035)
        m = trimesh.creation.icosphere(3, radius=r)
        m.apply_translation([0, 0, r])
        return [m], [c], r, 2 * r
    if kind == "ring":
        R, r = rng.uniform(0.025, 0.035), rng.uniform(0.008, 0.012)
        m = trimesh.creation.torus(major_radius=R, minor_radius=r)
        m.apply_translation([0, 0, r])
        return [m], [c], R + r, 2 * r
    if kind == "can":
        r, h = rng.uniform(0.015, 0.025), rng.uniform(0.04, 0.07)
        m = trimesh.creation.cylinder(radius=r, height=h)
        m.apply_translation([0, 0, h / 2])
        lid = trimesh.creation.cylinder(radius=r * 1.05, height=0.006)
        lid.apply_translation([0, 0, h + 0.003])
        return [m, lid], [c, _hsv(rng.uniform(0, 360), 0.8, 0.9)], r, h + 0.006
    if kind == "capsule":
        r, h = rng.uniform(0.01, 0.016), rng.uniform(0.03, 0.05)
        m = trimesh.creation.capsule(height=h, radius=r)
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        m.apply_translation([0, 0, r])
        return [m], [c], h / 2 + r, 2 * r
    if kind == "duck":
        body = trimesh.creation.icosphere(3, radius=0.025)
        body.apply_scale([1.3, 1.0, 0.8])
        body.apply_translation([0, 0, 0.02])
        head = trimesh.creation.icosphere(3, radius=0.014)
        head.apply_translation([0.022, 0, 0.048])
        beak = trimesh.creation.capsule(height=0.01, radius=0.005)
        beak.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
        beak.apply_translation([0.04, 0, 0.046])
        yellow = np.array([0.95, 0.8, 0.1], np.float32)
        return [body, head, beak], [yellow, yellow, np.array([0.95, 0.4, 0.05], np.float32)], 0.04, 0.062
    raise ValueError(f"unknown toy {kind!r}; expected one of {TOY_KINDS}")


def _add_toys(rng: np.random.Generator, scene: pyrender.Scene, board: Board, table: tuple[float, ...],
              zt: float, T_cw: np.ndarray, cam: CameraModel) -> list[str]:
    """2-4 distractor toys on the table beside the sheet, visible to the camera, never hiding
    any part of the squared area (checked against the lines of sight to its outer corners)."""
    T_bw = board.board_to_torso()
    eye = T_cw[:3, 3]
    s = board.side
    sight = board.to_torso(np.array([[u, v, 0.0] for u in np.linspace(0, s, 5) for v in np.linspace(0, s, 5)]))
    placed: list[tuple[np.ndarray, float]] = []
    names: list[str] = []
    for _ in range(int(rng.integers(2, 5))):
        kind = TOY_KINDS[int(rng.integers(len(TOY_KINDS)))]
        parts, cols, radius, height = toy_mesh(rng, kind)
        for _try in range(200):
            pb = np.array([rng.uniform(-0.22, s + 0.22), rng.uniform(-0.18, s * 0.8), 0.0])
            if not _far_from_sheet(board, pb, radius + 0.01):
                continue
            p = T_bw[:3, :3] @ pb + T_bw[:3, 3]
            p[2] = zt
            centre = p + [0, 0, height / 2]
            px, depth = cam.project(T_cw, centre[None])
            w, h = cam.size
            if not (depth[0] > 0 and 80 < px[0, 0] < w - 80 and 80 < px[0, 1] < h - 80):
                continue
            if any(np.linalg.norm(centre[:2] - q[:2]) < radius + r + 0.01 for q, r in placed):
                continue
            bound = np.hypot(radius, height / 2) + 0.005
            if _segments_hit_sphere(eye, sight, centre, bound):
                continue
            yaw = trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 0, 1])
            yaw[:3, 3] = p
            for m, c in zip(parts, cols):
                scene.add(trimesh_node(m.copy().apply_transform(yaw), c, roughness=rng.uniform(0.25, 0.6), smooth=True))
            placed.append((centre, radius))
            names.append(kind)
            break
    return names


def _segments_hit_sphere(a: np.ndarray, bs: np.ndarray, centre: np.ndarray, radius: float) -> bool:
    """Whether any segment a -> b (b in bs) passes within `radius` of `centre`."""
    d = bs - a
    t = np.clip(((centre - a) @ d.T) / np.sum(d * d, axis=1), 0, 1)
    closest = a + t[:, None] * d
    return bool(np.any(np.linalg.norm(closest - centre, axis=1) < radius))


# --------------------------------------------------------------------------------------------
# Photo rendering: pinhole render -> lens distortion -> blur, vignetting, noise
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Sensor:
    """The camera's flaws applied after the optics."""

    blur_px: float  # Gaussian sigma of the lens/AA-filter softness, pixels
    shot_noise: float  # variance per unit intensity (photon noise)
    read_noise: float  # std of signal-independent noise
    vignetting: float  # relative fall-off at the image corners

    @classmethod
    def from_params(cls, cfg: Mapping[str, Any]) -> "Sensor":
        """From `backgrounds.sensor` (every key required)."""
        return cls(**{k: float(cfg[k]) for k in cls.__dataclass_fields__})


class PhotoRenderer:
    """Renders scenes through one physical camera: `render()` returns a uint8 RGB photo."""

    def __init__(self, cam: CameraModel, supersample: int = 1):
        self.cam, self.ss = cam, int(supersample)
        w, h = cam.size
        s = self.ss
        # Hi-res distorted pixel grid: hi-res pixel i covers original coordinate (i + 0.5)/s - 0.5.
        u, v = np.meshgrid((np.arange(w * s) + 0.5) / s - 0.5, (np.arange(h * s) + 0.5) / s - 0.5)
        pts = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        xy = cv2.undistortPoints(pts, cam.K, cam.dist, R=np.eye(3), P=np.eye(3), criteria=crit).reshape(-1, 2)
        fx, fy = cam.K[0, 0] * s, cam.K[1, 1] * s
        pad = 4
        xr, yr = fx * xy[:, 0], fy * xy[:, 1]
        cxr, cyr = pad - xr.min(), pad - yr.min()
        self.render_size = (int(np.ceil(xr.max() + cxr)) + pad, int(np.ceil(yr.max() + cyr)) + pad)
        self.K_render = np.array([[fx, 0, cxr], [0, fy, cyr], [0, 0, 1.0]])
        self.map_x = (xr + cxr).reshape(h * s, w * s).astype(np.float32)
        self.map_y = (yr + cyr).reshape(h * s, w * s).astype(np.float32)
        self.renderer = pyrender.OffscreenRenderer(*self.render_size)
        self.flags = pyrender.RenderFlags.SHADOWS_SPOT

    def pinhole(self, scene: pyrender.Scene, T_cw: np.ndarray, shadows: bool = True) -> np.ndarray:
        """The ideal pinhole render (K_render, no distortion), float32 RGB in [0, 1]."""
        K = self.K_render
        # pyrender's principal point is in continuous window coordinates (pixel centres at
        # +0.5); OpenCV's is in pixel-index coordinates, hence the half-pixel shift.
        camera = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, znear=0.02, zfar=12.0)
        node = scene.add(camera, pose=T_cw @ GL_FROM_CV)
        # A fresh GL context per photo: state left by the previous scene (shadow maps) changed a
        # few pixels, and a photo must not depend on which photos were rendered before it.
        self.renderer.delete()
        self.renderer = pyrender.OffscreenRenderer(*self.render_size)
        try:
            color, _ = self.renderer.render(scene, flags=self.flags if shadows else pyrender.RenderFlags.NONE)
        finally:
            scene.remove_node(node)
        return color.astype(np.float32) / 255.0

    def distort(self, pinhole: np.ndarray) -> np.ndarray:
        """Warp a pinhole render into the distorted camera image (float32, camera size)."""
        hi = cv2.remap(pinhole, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if self.ss == 1:
            return hi
        return cv2.resize(hi, self.cam.size, interpolation=cv2.INTER_AREA)

    def render(self, scene: pyrender.Scene, T_cw: np.ndarray, rng: np.random.Generator,
               sensor: Sensor, meter_world: np.ndarray | None = None, shadows: bool = True) -> np.ndarray:
        """Photo (uint8 RGB): pinhole render, auto-exposure metered on `meter_world` points
        (the paper sheet), white balance error, distortion, blur, vignetting, noise."""
        img = self.pinhole(scene, T_cw, shadows)
        gain = 1.0
        if meter_world is not None:
            level = self._meter(img, T_cw, meter_world)
            gain = np.clip(rng.uniform(0.72, 0.88) / max(level, 1e-3), 0.5, 4.0)
        wb = rng.uniform(0.95, 1.05, 3).astype(np.float32)
        img = self.distort(img) * np.float32(gain) * wb
        if sensor.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), sensor.blur_px)
        w, h = self.cam.size
        u, v = np.meshgrid(np.linspace(-1, 1, w, dtype=np.float32), np.linspace(-1, 1, h, dtype=np.float32))
        img *= (1 - sensor.vignetting * (u * u + v * v) / 2)[..., None]
        img = np.clip(img, 0, 1)
        sigma = np.sqrt(sensor.shot_noise * img + sensor.read_noise ** 2)
        noise = rng.standard_normal(img.shape, dtype=np.float32) * 0.7 + rng.standard_normal(img.shape[:2], dtype=np.float32)[..., None] * 0.7
        img = img + sigma * noise
        return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)

    def _meter(self, img: np.ndarray, T_cw: np.ndarray, points_world: np.ndarray) -> float:
        """Brightness of the paper white: 80th percentile of luminance inside the polygon."""
        T_wc = np.linalg.inv(T_cw)
        pc = points_world @ T_wc[:3, :3].T + T_wc[:3, 3]
        px = (pc[:, :2] / pc[:, 2:]) * np.diag(self.K_render)[:2] + self.K_render[:2, 2]
        mask = np.zeros(img.shape[:2], np.uint8)
        cv2.fillConvexPoly(mask, cv2.convexHull(px.astype(np.float32)).astype(np.int32), 1)
        lum = img.mean(axis=2)[mask > 0]
        return float(np.percentile(lum, 80)) if lum.size else 0.5

    def close(self) -> None:
        self.renderer.delete()


# --------------------------------------------------------------------------------------------
# One background / one calibration view
# --------------------------------------------------------------------------------------------
def render_background(renderer: PhotoRenderer, board: Board, sensor: Sensor, seed: int, bg_id: str,
                      index: int, val: bool, distractors: bool) -> tuple[np.ndarray, dict[str, Any]]:
    """One synthetic background photo (uint8 RGB) and its ground truth (K, dist, rvec, tvec)."""
    cam = renderer.cam
    place = rng_for_scene(seed, "camera", bg_id)
    T_cw = validation_camera(place, cam, board) if val else training_camera(place, cam, board)
    rng = rng_for_scene(seed, "scene", bg_id)
    kind = TABLE_KINDS[index % len(TABLE_KINDS)]
    spec = SceneSpec(table_kind=kind, distractors=distractors, light_scale=float(rng.uniform(0.7, 1.3)))
    scene = build_scene(rng, board, spec, T_cw, cam)
    # Shadows only where something stands on the table to cast them (they double render time).
    shadows = bool(spec.notes.get("toys") or spec.notes.get("table_clutter"))
    photo = renderer.render(scene, T_cw, rng_for_scene(seed, "sensor", bg_id), sensor,
                            meter_world=board.to_torso(sheet_outline(board)), shadows=shadows)
    return photo, truth_record(cam, board, T_cw, kind=kind, split="val" if val else "train",
                               distractors=distractors, toys=spec.notes.get("toys", []),
                               table_clutter=spec.notes.get("table_clutter", 0), shadows=shadows)


def render_view(renderer: PhotoRenderer, board: Board, sensor: Sensor, seed: int, k: int) -> tuple[np.ndarray, dict[str, Any]]:
    """Calibration view k: the same camera, the board in another part of the frame."""
    cam = renderer.cam
    T_cw = view_camera(rng_for_scene(seed, "view-camera", k), cam, board, k)
    rng = rng_for_scene(seed, "view-scene", k)
    kind = TABLE_KINDS[k % len(TABLE_KINDS)]
    scene = build_scene(rng, board, SceneSpec(table_kind=kind, distractors=False), T_cw, cam)
    photo = renderer.render(scene, T_cw, rng_for_scene(seed, "view-sensor", k), sensor,
                            meter_world=board.to_torso(sheet_outline(board)), shadows=False)
    return photo, truth_record(cam, board, T_cw, kind=kind, split="view", distractors=False)


def truth_record(cam: CameraModel, board: Board, T_cw: np.ndarray, **extra: Any) -> dict[str, Any]:
    """The ground-truth JSON: the calibration keys plus camera placement for inspection."""
    rvec, tvec = board_to_camera(board, T_cw)
    cam_board = np.linalg.inv(board.board_to_torso()) @ T_cw
    return {"K": cam.K.tolist(), "dist": cam.dist.tolist(), "rvec": rvec.tolist(), "tvec": tvec.tolist(),
            "image_size": list(cam.size), "camera_in_torso": T_cw[:3, 3].tolist(),
            "camera_in_board": cam_board[:3, 3].tolist(), **extra}


def rng_for_scene(seed: int, purpose: str, key: object) -> np.random.Generator:
    return rng_for(seed, "backgrounds", purpose, key)
