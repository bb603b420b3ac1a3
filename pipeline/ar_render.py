"""Augmented-reality block rendering: ETR layouts drawn with pyrender onto calibrated photos.

Everything here is plain functions plus one `BlockRenderer` (one EGL context, one scene, reused
for every sample a worker renders); `pipeline/render.py` only orchestrates.

Frames and conventions
- Board frame: pipeline/board.py. The calibration's rvec/tvec map board points into the OpenCV
  camera (x right, y down, z forward); pyrender wants the OpenGL camera (x right, y up, z back)
  as a pose in the world (= board) frame: `opengl_camera_pose`.
- Pixels: OpenCV convention (pixel (u, v) has its centre at integer u, v). Rendering happens
  directly at the output size (990 x 540) with K scaled per axis (`scale_intrinsics`), i.e. the
  photo's non-uniform stretch; pyrender's IntrinsicsCamera puts the principal point at window
  coordinate (cx, cy), where a pixel centre is at +0.5, hence the half-pixel shift.
- Boxes: [x1, y1, x2, y2] in pixel-edge coordinates of the output image: x1 = leftmost visible
  pixel column, x2 = rightmost + 1 (so 0 <= x1 < x2 <= width); a block with no visible pixel has
  no box (None) and `present` False.
- Block pose: local frame centred at the block's box centre (`Board.cell_centre`), axes along the
  board's. Noise (pipeline.noise.block_noise) scales and rotates about the block's centroid
  (the box centre for cubes, a quarter height above the base for pyramids), rotation
  R = Rz @ Ry @ Rx (extrinsic x, then y, then z), then displaces it along the board axes.
"""
from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from dataclasses import dataclass, field, replace
from typing import Any, Iterator, Mapping, Sequence

import cv2
import numpy as np
import pyrender

from pipeline.blocks import COLOUR_RGB, class_name
from pipeline.board import Board
from pipeline.common import InputError, rng_for
from pipeline.noise import BlockNoise, NoiseRanges, block_noise

OUTPUT_SIZE = (990, 540)  # width, height: the paper's image size
SHAPE_ALIASES = {"cube": "cube", "prism": "prism", "pyramid": "prism"}  # ETR 'prism' = pyramid
ATLAS_TILES = 4           # grain atlas is ATLAS_TILES x ATLAS_TILES windows, one per face draw
MESH_VARIANTS = 4         # differently textured meshes per class (which atlas windows the faces use)
LABEL_TOLERANCE = 0.0015  # m: a depth-buffer point this close to a block's surface belongs to it
BELOW_BOARD = 0.0005      # m: points this far below the board plane are hidden by the table


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------

def _pair(p: Mapping[str, Any], key: str) -> tuple[float, float]:
    """A [low, high] range of params (ordered: pipeline.params.render) as a tuple."""
    return float(p[key][0]), float(p[key][1])


@dataclass(frozen=True)
class LightRanges:
    """Per-sample variation of the directional light and of the photo (params `render.light`,
    `render.background`); intensities are multiplied by the photo's exposure factor."""

    elevation_deg: tuple[float, float]  # light above the board plane
    azimuth_deg: tuple[float, float]  # about the board's z axis
    intensity: tuple[float, float]
    ambient: tuple[float, float]
    tint: float  # +- per-channel light colour factor
    contrast: tuple[float, float]  # photo contrast factor about its mean
    lightness: tuple[float, float]  # photo brightness offset, 8-bit levels


@dataclass(frozen=True)
class RenderConfig:
    """Everything `render` reads from params (section `render`) plus the board."""

    board: Board
    noise: NoiseRanges
    light: LightRanges
    jpeg_quality: int
    roughness: float
    grain: float  # std of the grain texture (fraction of full brightness)
    shadow: tuple[float, float]  # darkening of the photo in a block's cast shadow
    shadow_blur_px: float  # softness of the shadow edge, output pixels
    workers: int
    output_size: tuple[int, int] = OUTPUT_SIZE

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> "RenderConfig":
        """From the whole params dict: `render` section and `backgrounds.board`."""
        r = params["render"]  # checked by pipeline.params.render: every key present
        lp, bp = r["light"], r["background"]
        light = LightRanges(
            elevation_deg=_pair(lp, "elevation_deg"),
            azimuth_deg=_pair(lp, "azimuth_deg"),
            intensity=_pair(lp, "intensity"),
            ambient=_pair(lp, "ambient"),
            tint=float(lp["tint"]),
            contrast=_pair(bp, "contrast"),
            lightness=_pair(bp, "lightness"),
        )
        mp, sp = r["material"], r["shadow"]
        cfg = cls(
            board=Board.from_params(params["backgrounds"]["board"]),
            noise=NoiseRanges.from_params(r["noise"]),
            light=light,
            jpeg_quality=int(r["jpeg_quality"]),
            roughness=float(mp["roughness"]),
            grain=float(mp["grain"]),
            shadow=_pair(sp, "strength"),
            shadow_blur_px=float(sp["blur_px"]),
            workers=int(r["workers"]),
        )
        return cfg


# --------------------------------------------------------------------------------------------
# Inputs of one sample
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BlockSpec:
    block_id: int
    shape: str     # 'cube' | 'prism' (ETR names)
    colour: str
    x: int
    y: int
    z: int

    @property
    def class_name(self) -> str:
        return class_name(self.shape, self.colour)


@dataclass(frozen=True)
class SampleSpec:
    sample_id: str
    variant: int
    target_block_id: int
    blocks: tuple[BlockSpec, ...]


@dataclass(frozen=True)
class Appearance:
    """Per-sample light and photo adjustment (board frame light direction towards the light)."""

    light_dir: np.ndarray
    intensity: float
    light_colour: np.ndarray
    ambient: float
    contrast: float
    lightness: float
    shadow: float
    textures: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # mesh variant per block


def draw_appearance(seed: int, sample_id: str, n_blocks: int, cfg: RenderConfig) -> Appearance:
    """The sample's light, photo adjustment and texture choice, from (seed, sample id) only."""
    rng = rng_for(seed, "render-appearance", sample_id)
    lr = cfg.light
    el = np.deg2rad(rng.uniform(*lr.elevation_deg))
    az = np.deg2rad(rng.uniform(*lr.azimuth_deg))
    light_dir = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return Appearance(
        light_dir=light_dir,
        intensity=float(rng.uniform(*lr.intensity)),
        light_colour=1.0 + lr.tint * rng.uniform(-1.0, 1.0, 3),
        ambient=float(rng.uniform(*lr.ambient)),
        contrast=float(rng.uniform(*lr.contrast)),
        lightness=float(rng.uniform(*lr.lightness)),
        shadow=float(rng.uniform(*cfg.shadow)),
        textures=rng.integers(0, MESH_VARIANTS, n_blocks),
    )


# --------------------------------------------------------------------------------------------
# Camera
# --------------------------------------------------------------------------------------------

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


def board_to_camera(rvec: Sequence[float], tvec: Sequence[float]) -> np.ndarray:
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


# --------------------------------------------------------------------------------------------
# Block geometry
# --------------------------------------------------------------------------------------------

def local_vertices(shape: str, size: float) -> np.ndarray:
    """Corner points of a block in its local frame (origin at the box centre)."""
    h = size / 2
    if shape == "cube":
        return np.array([[sx, sy, sz] for sx in (-h, h) for sy in (-h, h) for sz in (-h, h)])
    return np.array([[-h, -h, -h], [h, -h, -h], [h, h, -h], [-h, h, -h], [0.0, 0.0, h]])


def centroid_offset(shape: str, size: float) -> np.ndarray:
    """Centroid in the local frame: the box centre for cubes, a quarter height above the base
    for square pyramids (base at -size/2, apex at +size/2)."""
    return np.array([0.0, 0.0, 0.0 if shape == "cube" else -size / 4])


def euler_xyz(rot: np.ndarray) -> np.ndarray:
    """R = Rz @ Ry @ Rx for rotation angles (rad) about x, y, z."""
    (cx, cy, cz), (sx, sy, sz) = np.cos(rot), np.sin(rot)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def block_transforms(board: Board, blocks: Sequence[BlockSpec], noise: BlockNoise) -> np.ndarray:
    """(n, 4, 4) local -> board transforms of the blocks (scale included), in block order."""
    out = np.zeros((len(blocks), 4, 4))
    for i, b in enumerate(blocks):
        c = board.cell_centre(b.x, b.y, b.z)
        g = centroid_offset(b.shape, board.block_size)
        RS = euler_xyz(noise.rotation[i]) @ np.diag(noise.scale[i])
        out[i, :3, :3] = RS
        out[i, :3, 3] = c + noise.displacement[i] + g - RS @ g
        out[i, 3, 3] = 1.0
    return out


def signed_distance(shape: str, size: float, q: np.ndarray) -> np.ndarray:
    """Approximate signed distance (local units, < 0 inside) of local points q (..., 3) to a
    block's surface: the largest of its face-plane distances (exact near the faces)."""
    h = size / 2
    if shape == "cube":
        return np.max(np.abs(q) - h, axis=-1)
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    s5 = np.sqrt(5.0)  # side planes 2|x| + z = h (through the apex and a base edge)
    side = (2 * np.maximum(np.abs(x), np.abs(y)) + z - h) / s5
    return np.maximum(side, -z - h)


# --------------------------------------------------------------------------------------------
# Meshes and textures
# --------------------------------------------------------------------------------------------

def grain_atlas(seed: int, grain: float, tile: int = 64) -> np.ndarray:
    """RGB uint8 atlas of ATLAS_TILES^2 grainy tiles (fine speckle + soft blotches), sRGB."""
    rng = rng_for(seed, "render-grain-atlas")
    n = tile * ATLAS_TILES
    fine = rng.standard_normal((n, n)).astype(np.float32)
    blotch = cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), 4.0)
    blotch /= blotch.std() + 1e-9
    g = 0.88 + grain * (0.8 * fine + 0.6 * blotch)
    chroma = 1.0 + 0.02 * rng.standard_normal((n, n, 3)).astype(np.float32)
    return np.clip(255.0 * g[..., None] * chroma, 0, 255).astype(np.uint8)


def _face_quads(shape: str, size: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """(vertices (k, 3), uv (k, 2)) per flat face; quads as 4 points, triangles as 3."""
    v = local_vertices(shape, size)
    if shape == "cube":
        h = size / 2
        faces = []
        for axis in range(3):
            for sign in (-1.0, 1.0):
                idx = [i for i in range(8) if np.isclose(v[i, axis], sign * h)]
                pts = v[idx]
                n = np.zeros(3)
                n[axis] = sign
                # order the 4 corners counter-clockwise seen from outside
                c = pts.mean(0)
                a = pts[0] - c
                b = np.cross(n, a)
                ang = np.arctan2((pts - c) @ b, (pts - c) @ a)
                pts = pts[np.argsort(ang)]
                faces.append((pts, np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)))
        return faces
    base = v[[0, 3, 2, 1]]  # seen from below: counter-clockwise
    faces = [(base, np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float))]
    for i in range(4):
        faces.append((np.array([v[i], v[(i + 1) % 4], v[4]]), np.array([[0, 0], [1, 0], [0.5, 1]])))
    return faces


def block_mesh(shape: str, colour: str, variant: int, texture: pyrender.Texture,
               size: float, roughness: float) -> pyrender.Mesh:
    """A flat-shaded, textured pyrender mesh of one block; each face samples its own atlas tile
    (which tiles depends on `variant`) so neighbouring faces and blocks do not repeat."""
    pos, nrm, uvs, idx = [], [], [], []
    for f, (pts, uv) in enumerate(_face_quads(shape, size)):
        n = np.cross(pts[1] - pts[0], pts[2] - pts[0])
        n /= np.linalg.norm(n)
        t = (7 * variant + 5 * f + (0 if shape == "cube" else 3)) % (ATLAS_TILES ** 2)
        tu, tv = t % ATLAS_TILES, t // ATLAS_TILES
        k0 = len(pos)
        pos.extend(pts)
        nrm.extend([n] * len(pts))
        uvs.extend((uv * 0.9 + 0.05 + [tu, tv]) / ATLAS_TILES)  # inset: no bleeding across tiles
        idx.extend([[k0, k0 + 1, k0 + 2]] + ([[k0, k0 + 2, k0 + 3]] if len(pts) == 4 else []))
    material = pyrender.MetallicRoughnessMaterial(
        baseColorFactor=[*COLOUR_RGB[colour], 1.0], baseColorTexture=texture,
        metallicFactor=0.0, roughnessFactor=roughness, alphaMode="OPAQUE")
    prim = pyrender.Primitive(
        positions=np.asarray(pos, np.float32), normals=np.asarray(nrm, np.float32),
        texcoord_0=np.asarray(uvs, np.float32), indices=np.asarray(idx, np.uint32),
        material=material)
    return pyrender.Mesh([prim], name=f"{shape}_{colour}_{variant}")


# --------------------------------------------------------------------------------------------
# Photo: exposure, contrast/lightness, shadows, compositing
# --------------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------------
# Labels: which block every rendered pixel shows
# --------------------------------------------------------------------------------------------

def pixel_rays(K: np.ndarray, T_board_to_cv: np.ndarray, size: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (3,) and per-pixel ray (h, w, 3) in the board frame, scaled so that
    centre + depth * ray is the board point at camera-z `depth` (OpenCV pixel centres)."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    xy1 = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    R, t = T_board_to_cv[:3, :3], T_board_to_cv[:3, 3]
    return -R.T @ t, (xy1 @ R).astype(np.float32)  # rows: R^T @ xy1


def label_pixels(depth: np.ndarray, origin: tuple[int, int], centre: np.ndarray, rays: np.ndarray,
                 transforms: np.ndarray, shapes: Sequence[str], size: float,
                 windows: Sequence[tuple[int, int, int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """Block index per pixel of a region of the depth buffer (`depth`, its top-left pixel at
    `origin` of the image; rays: the whole image's, see pixel_rays).

    Each rendered pixel is unprojected to a board-frame point and given to the block whose
    surface it lies on (within LABEL_TOLERANCE; the nearest surface wins at seams), looking only
    inside each block's own window (x0, y0, x1, y1 in image pixels, inside the region: its
    projected hull's bounding box). Points below the board plane are hidden by the table.
    Returns (label (h, w) int16 with -1 = no block, below (h, w) bool)."""
    ox, oy = origin
    hh, ww = depth.shape
    below = (depth > 0) & (centre[2] + depth * rays[oy:oy + hh, ox:ox + ww, 2] < -BELOW_BOARD)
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


# --------------------------------------------------------------------------------------------
# The renderer
# --------------------------------------------------------------------------------------------

@dataclass
class RenderedSample:
    """One output row, plus the per-pixel labels tests look at."""

    sample_id: str
    image: bytes
    boxes: list[list[float] | None]
    classes: list[str]
    block_ids: list[int]
    visible: list[float]
    present: list[bool]
    target_block_id: int
    centres_uv: np.ndarray = field(repr=False, default=None)   # (n, 2) projected block centres
    labels: np.ndarray = field(repr=False, default=None)       # (h, w) int16, -1 background
    pixels: np.ndarray = field(repr=False, default=None)       # (h, w, 3) BGR before JPEG

    def row(self) -> dict[str, Any]:
        """The parquet row (contract of data/renders/<id>.parquet)."""
        return {"sample_id": self.sample_id, "image": self.image, "boxes": self.boxes,
                "classes": self.classes, "block_ids": self.block_ids, "visible": self.visible,
                "present": self.present, "target_block_id": self.target_block_id}


class BlockRenderer:
    """One off-screen renderer and scene for a worker; `set_background` once per photo, then
    `render` per sample. Meshes are built once per (class, texture variant) and reused."""

    def __init__(self, cfg: RenderConfig, seed: int):
        self.cfg, self.seed = cfg, int(seed)
        w, h = cfg.output_size
        self.renderer = pyrender.OffscreenRenderer(w, h)
        self.scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.3, 0.3, 0.3])
        self.texture = pyrender.Texture(source=grain_atlas(seed, cfg.grain), source_channels="RGB")
        self.meshes: dict[tuple[str, str, int], pyrender.Mesh] = {}
        self.light = pyrender.DirectionalLight(color=np.ones(3), intensity=1.0)
        self.light_node = self.scene.add(self.light)
        self.cam_node = None
        self.block_nodes: list[pyrender.Node] = []
        self._uploaded: set[pyrender.Mesh] = set()
        self._region: tuple[int, int, int, int] | None = None
        self.renderer._renderer._read_main_framebuffer = self._read_region
        self.full_frame = False  # True: draw and read back the whole frame (same pixels, slower)
        self.photo = None

    def close(self) -> None:
        self.renderer.delete()

    def set_background(self, photo_bgr: np.ndarray, K: np.ndarray, rvec: Sequence[float],
                       tvec: Sequence[float]) -> None:
        """Use this undistorted photo (any size; resized to the output size, area resampling) and
        its calibration (K of the photo, board -> OpenCV camera)."""
        w, h = self.cfg.output_size
        src = (photo_bgr.shape[1], photo_bgr.shape[0])
        self.photo = cv2.resize(photo_bgr, (w, h), interpolation=cv2.INTER_AREA)
        self.photo_mean = float(self.photo.mean())
        self.K = scale_intrinsics(np.asarray(K, float), src, (w, h))
        self.T = board_to_camera(rvec, tvec)
        centre, self.rays = pixel_rays(self.K, self.T, (w, h))
        self.ray_centre = centre.astype(np.float32)
        self.exposure = exposure_factor(self.photo, board_polygon(self.cfg.board, self.K, self.T))
        if self.cam_node is not None:
            self.scene.remove_node(self.cam_node)
        cam = pyrender.IntrinsicsCamera(fx=self.K[0, 0], fy=self.K[1, 1], cx=self.K[0, 2] + 0.5,
                                        cy=self.K[1, 2] + 0.5, znear=0.02, zfar=20.0)
        self.cam_node = self.scene.add(cam, pose=opengl_camera_pose(self.T))

    def _read_region(self, scene: pyrender.Scene, flags: int) -> tuple[np.ndarray, np.ndarray]:
        """Stands in for pyrender's Renderer._read_main_framebuffer (0.1.45) while a region is
        set: resolves and reads back only that region (colour RGBA and linear depth, the same
        conversions as pyrender's), instead of the whole frame; otherwise pyrender's own."""
        inner = self.renderer._renderer
        if self._region is None or not flags & pyrender.RenderFlags.RGBA:
            return type(inner)._read_main_framebuffer(inner, scene, flags)
        from OpenGL import GL

        x0, y0, x1, y1 = self._region
        h = inner._main_fb_dims[1]
        gy0, gy1, rw, rh = h - y1, h - y0, x1 - x0, y1 - y0  # GL rows count from the bottom
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, inner._main_fb_ms)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, inner._main_fb)
        GL.glBlitFramebuffer(x0, gy0, x1, gy1, x0, gy0, x1, gy1, GL.GL_COLOR_BUFFER_BIT, GL.GL_LINEAR)
        GL.glBlitFramebuffer(x0, gy0, x1, gy1, x0, gy0, x1, gy1, GL.GL_DEPTH_BUFFER_BIT, GL.GL_NEAREST)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, inner._main_fb)
        d = np.frombuffer(GL.glReadPixels(x0, gy0, rw, rh, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT),
                          np.float32).reshape(rh, rw)[::-1]
        cam = scene.main_camera_node.camera
        zn, zf = cam.znear, cam.zfar
        ndc = 2.0 * d - 1.0
        depth = np.where(d < 1.0, (2.0 * zn * zf) / (zf + zn - ndc * (zf - zn)), 0.0).astype(np.float32)
        rgba = np.frombuffer(GL.glReadPixels(x0, gy0, rw, rh, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE),
                             np.uint8).reshape(rh, rw, 4)[::-1]
        return rgba, depth

    def _scissor(self, region: tuple[int, int, int, int] | None) -> None:
        """Clear, draw and resolve only inside `region` (GL state of this renderer's context;
        pyrender never touches the scissor test); None turns it off again."""
        from OpenGL import GL

        self.renderer._platform.make_current()
        if region is None:
            GL.glDisable(GL.GL_SCISSOR_TEST)
        else:
            x0, y0, x1, y1 = region
            GL.glEnable(GL.GL_SCISSOR_TEST)
            GL.glScissor(x0, self.cfg.output_size[1] - y1, x1 - x0, y1 - y0)
        self.renderer._platform.make_uncurrent()

    def _keep_uploaded(self) -> None:
        """pyrender frees the GPU buffers of every mesh that left the scene since the last
        render and uploads them again when they come back; the block meshes are few and reused
        all the time, so tell it (private state of pyrender 0.1.45) that only meshes never seen
        are new, and nothing is to be freed."""
        inner = getattr(self.renderer, "_renderer", None)
        if inner is None or not hasattr(inner, "_meshes"):
            return
        meshes = self.scene.meshes
        inner._meshes = meshes & self._uploaded
        self._uploaded |= meshes

    def _mesh(self, shape: str, colour: str, variant: int) -> pyrender.Mesh:
        key = (shape, colour, int(variant))
        if key not in self.meshes:
            self.meshes[key] = block_mesh(shape, colour, variant, self.texture,
                                          self.cfg.board.block_size, self.cfg.roughness)
        return self.meshes[key]

    def build_scene(self, spec: SampleSpec, app: Appearance, transforms: np.ndarray) -> None:
        """Put the sample's blocks and light into the persistent scene."""
        for node in self.block_nodes:
            self.scene.remove_node(node)
        self.block_nodes = [
            self.scene.add(self._mesh(b.shape, b.colour, app.textures[i]), pose=transforms[i])
            for i, b in enumerate(spec.blocks)]
        self.scene.ambient_light = np.full(3, app.ambient * self.exposure)
        self.light.intensity = app.intensity * self.exposure
        self.light.color = app.light_colour
        z = app.light_dir  # DirectionalLight shines along its node's -z
        x = np.cross([0.0, 0.0, 1.0], z)
        x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0])
        pose = np.eye(4)
        pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        self.scene.set_pose(self.light_node, pose)

    def render(self, spec: SampleSpec, app: Appearance | None = None,
               noise: BlockNoise | None = None, keep_labels: bool = False) -> RenderedSample:
        """Render one sample; appearance and noise default to the sample's own draws."""
        cfg, n = self.cfg, len(spec.blocks)
        if app is None:
            app = draw_appearance(self.seed, spec.sample_id, n, cfg)
        if noise is None:
            noise = block_noise(self.seed, spec.sample_id, spec.variant, n, cfg.noise)
        transforms = block_transforms(cfg.board, spec.blocks, noise)
        w, h = cfg.output_size
        size = cfg.board.block_size
        shapes = [b.shape for b in spec.blocks]
        verts = [local_vertices(s, size) @ transforms[i, :3, :3].T + transforms[i, :3, 3]
                 for i, s in enumerate(shapes)]
        hulls = [hull_of(project(self.K, self.T, v)) for v in verts]
        shadows = [hull_of(project(self.K, self.T, shadow_polygons(v, app.light_dir))) for v in verts]
        # the part of the image the blocks and their shadows can touch: only it is read back
        allpts = np.concatenate(hulls + shadows) if n else np.zeros((1, 2))
        pad = int(np.ceil(3 * cfg.shadow_blur_px)) + 2
        x0, y0 = np.clip(np.floor(allpts.min(0)).astype(int) - pad, 0, [w, h])
        x1, y1 = np.clip(np.ceil(allpts.max(0)).astype(int) + pad + 1, 0, [w, h])
        if n == 0:
            x1, y1 = x0, y0
        if x1 > x0 and y1 > y0:
            self.build_scene(spec, app, transforms)
            self._keep_uploaded()
            if self.full_frame:  # pyrender's own whole-frame path (for comparison)
                rgba, depth = self.renderer.render(self.scene, flags=pyrender.RenderFlags.RGBA)
                rgba, depth = rgba[y0:y1, x0:x1], depth[y0:y1, x0:x1]
            else:
                self._region = (int(x0), int(y0), int(x1), int(y1))
                self._scissor(self._region)
                try:
                    rgba, depth = self.renderer.render(self.scene, flags=pyrender.RenderFlags.RGBA)
                finally:
                    self._region = None
                    self._scissor(None)

        img = adjust_photo(self.photo, app.contrast, app.lightness, self.photo_mean)
        labels_img = np.full((h, w), -1, np.int16) if keep_labels else None
        boxes: list[list[float] | None] = [None] * n
        visible = [0.0] * n
        present = [False] * n
        if x1 > x0 and y1 > y0:
            windows = []
            for hull in hulls:
                lo = np.clip(np.floor(hull.min(0)).astype(int) - 1, [x0, y0], [x1, y1])
                hi = np.clip(np.ceil(hull.max(0)).astype(int) + 2, [x0, y0], [x1, y1])
                windows.append((lo[0], lo[1], hi[0], hi[1]))
            label, below = label_pixels(depth, (x0, y0), self.ray_centre, self.rays, transforms,
                                        shapes, size, windows)
            # composite the render (alpha = coverage); the table hides what is below the board,
            # including the anti-aliased rim of such parts (hence the dilation)
            a = rgba[..., 3].astype(np.float32) * (1.0 / 255.0)
            if below.any():
                hide = cv2.dilate(below.view(np.uint8), np.ones((3, 3), np.uint8)) > 0
                a[hide & (label < 0)] = 0.0
            # The depth buffer holds one MSAA sample per pixel, off the pixel centre: make the
            # silhouettes follow coverage instead (>= half covered), so boxes are not biased.
            label[a < 0.5] = -1
            gap = (a >= 0.5) & (label < 0) & ~below
            if gap.any():
                grown = cv2.dilate((label + 1).astype(np.uint8), np.ones((3, 3), np.uint8))
                label[gap] = grown[gap].astype(np.int16) - 1
            # cast shadows on the photo (under the blocks, which are composited on top)
            sh = np.zeros((y1 - y0, x1 - x0), np.float32)
            for poly in shadows:
                cv2.fillConvexPoly(sh, np.round((poly - [x0, y0]) * 16).astype(np.int32), 1.0,
                                   lineType=cv2.LINE_AA, shift=4)
            sh = cv2.GaussianBlur(sh, (0, 0), cfg.shadow_blur_px)
            region = img[y0:y1, x0:x1].astype(np.float32)
            region *= (1.0 - app.shadow * sh)[..., None]
            fg = rgba[..., 2::-1].astype(np.float32)  # RGB -> BGR
            region += (fg - region) * a[..., None]
            img[y0:y1, x0:x1] = np.clip(region + 0.5, 0, 255).astype(np.uint8)
            for i in range(n):  # the window grown by the 1 px the gap filling may have added
                wx0, wy0 = max(windows[i][0] - 1, x0), max(windows[i][1] - 1, y0)
                wx1, wy1 = min(windows[i][2] + 1, x1), min(windows[i][3] + 1, y1)
                r, c = np.nonzero(label[wy0 - y0:wy1 - y0, wx0 - x0:wx1 - x0] == i)
                if len(r) == 0:
                    continue
                boxes[i] = [float(c.min() + wx0), float(r.min() + wy0),
                            float(c.max() + 1 + wx0), float(r.max() + 1 + wy0)]
                area = float(cv2.contourArea(hulls[i]))
                visible[i] = float(min(1.0, len(r) / area)) if area > 0 else 1.0
                present[i] = True
            if keep_labels:
                labels_img[y0:y1, x0:x1] = label
        ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        if not ok:
            raise RuntimeError(f"JPEG encoding failed for sample {spec.sample_id}")
        cents = np.array([transforms[i, :3, :3] @ centroid_offset(s, size) + transforms[i, :3, 3]
                          for i, s in enumerate(shapes)]).reshape(-1, 3)
        centres = project(self.K, self.T, cents)
        return RenderedSample(
            sample_id=spec.sample_id, image=jpeg.tobytes(), boxes=boxes,
            classes=[b.class_name for b in spec.blocks], block_ids=[b.block_id for b in spec.blocks],
            visible=visible, present=present, target_block_id=int(spec.target_block_id),
            centres_uv=centres, labels=labels_img, pixels=img if keep_labels else None)


# --------------------------------------------------------------------------------------------
# Inputs: samples, layouts, calibration
# --------------------------------------------------------------------------------------------

SAMPLE_COLUMNS = ("sample_id", "layout_id", "background_id", "variant", "target_block_id")
LAYOUT_COLUMNS = ("layout_id", "block_id", "shape", "color", "x", "y", "z")


def _require_columns(df: Any, columns: Sequence[str], file: str) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise InputError(file, "columns", f"missing {missing} (has {list(df.columns)})")


def layout_blocks(layouts: Any, board: Board, file: str = "layouts.parquet"
                  ) -> dict[int, tuple[BlockSpec, ...]]:
    """Blocks of every layout (sorted by block id), validated against the grid."""
    _require_columns(layouts, LAYOUT_COLUMNS, file)
    out: dict[int, tuple[BlockSpec, ...]] = {}
    for lid, g in layouts.groupby("layout_id", sort=True):
        g = g.sort_values("block_id")
        if g["block_id"].duplicated().any():
            raise InputError(file, f"layout {lid}", "duplicate block_id")
        blocks = []
        for r in g.itertuples(index=False):
            where = f"layout {lid} block {r.block_id}"
            shape = SHAPE_ALIASES.get(str(r.shape))
            if shape is None:
                raise InputError(file, where, f"unknown shape {r.shape!r} (cube, prism or pyramid)")
            if r.color not in COLOUR_RGB:
                raise InputError(file, where, f"unknown colour {r.color!r} (one of {sorted(COLOUR_RGB)})")
            if not (0 <= r.x < board.squares and 0 <= r.y < board.squares and 0 <= r.z < board.levels):
                raise InputError(file, where, f"cell ({r.x}, {r.y}, {r.z}) outside the "
                                 f"{board.squares} x {board.squares} x {board.levels} grid")
            blocks.append(BlockSpec(int(r.block_id), shape, str(r.color), int(r.x), int(r.y), int(r.z)))
        out[int(lid)] = tuple(blocks)
    return out


def sample_specs(samples: Any, blocks_by_layout: Mapping[int, tuple[BlockSpec, ...]],
                 file: str = "samples.parquet") -> list[SampleSpec]:
    """One SampleSpec per row of `samples` (in row order), checked against the layouts."""
    _require_columns(samples, SAMPLE_COLUMNS, file)
    if samples["sample_id"].duplicated().any():
        dup = samples.loc[samples["sample_id"].duplicated(), "sample_id"].iloc[0]
        raise InputError(file, f"sample {dup}", "duplicate sample_id")
    specs = []
    for r in samples.itertuples(index=False):
        where = f"sample {r.sample_id}"
        blocks = blocks_by_layout.get(int(r.layout_id))
        if blocks is None:
            raise InputError(file, where, f"layout {r.layout_id} is not in the layouts file")
        if int(r.variant) not in (0, 1, 2, 3):
            raise InputError(file, where, f"variant {r.variant} not in 0..3")
        if int(r.target_block_id) not in {b.block_id for b in blocks}:
            raise InputError(file, where, f"target block {r.target_block_id} is not a block of "
                             f"layout {r.layout_id}")
        specs.append(SampleSpec(str(r.sample_id), int(r.variant), int(r.target_block_id), blocks))
    return specs


@dataclass(frozen=True)
class Calibration:
    K: np.ndarray
    rvec: np.ndarray
    tvec: np.ndarray
    image_size: tuple[int, int]


def read_calibration(json_path: str | os.PathLike, photo_shape: Sequence[int]) -> Calibration:
    """The calibration of an undistorted photo (its `dist` is not used: the photo is ideal
    pinhole), checked for shape, sanity and agreement with the photo's size."""
    import json

    try:
        with open(json_path) as f:
            c = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(json_path, "file", f"cannot read calibration: {e}") from e
    for key in ("K", "rvec", "tvec", "image_size"):
        if key not in c:
            raise InputError(json_path, key, "missing")
    K = np.asarray(c["K"], float)
    rvec = np.asarray(c["rvec"], float).ravel()
    tvec = np.asarray(c["tvec"], float).ravel()
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(json_path, "K", f"not a 3 x 3 camera matrix with positive focal lengths: {c['K']}")
    if rvec.shape != (3,) or tvec.shape != (3,) or not np.all(np.isfinite(np.r_[rvec, tvec])):
        raise InputError(json_path, "rvec/tvec", "expected two finite 3-vectors")
    if tvec[2] <= 0:
        raise InputError(json_path, "tvec", f"board origin behind the camera (z = {tvec[2]})")
    size = tuple(int(v) for v in c["image_size"])
    if size != (photo_shape[1], photo_shape[0]):
        raise InputError(json_path, "image_size", f"{list(size)} but the undistorted photo is "
                         f"{photo_shape[1]} x {photo_shape[0]}")
    return Calibration(K, rvec, tvec, size)


# --------------------------------------------------------------------------------------------
# Worker pool
# --------------------------------------------------------------------------------------------

_SHARED: BlockRenderer | None = None


def shared_renderer(cfg: RenderConfig, seed: int) -> BlockRenderer:
    """The process's one BlockRenderer (pyrender's EGL platform terminates the display when any
    renderer is deleted, so renderers must not coexist in a process); rebuilt when cfg or seed
    change. Call `set_background` before rendering."""
    global _SHARED
    key = (replace(cfg, workers=0), int(seed))
    if _SHARED is not None and (replace(_SHARED.cfg, workers=0), _SHARED.seed) != key:
        _SHARED.close()
        _SHARED = None
    if _SHARED is None:
        _SHARED = BlockRenderer(cfg, seed)
    return _SHARED


def _init_worker(cfg: RenderConfig, seed: int, photo: np.ndarray, calib: Calibration,
                 lp_threads: str | None) -> None:
    if lp_threads is not None:  # llvmpipe's own raster threads would fight the pool for cores
        os.environ.setdefault("LP_NUM_THREADS", lp_threads)
    shared_renderer(cfg, seed).set_background(photo, calib.K, calib.rvec, calib.tvec)


def _render_row(spec: SampleSpec) -> dict[str, Any]:
    assert _SHARED is not None
    return _SHARED.render(spec).row()


def resolve_workers(workers: int, n_tasks: int) -> int:
    """`render.workers` (0 = all cores), never more than there are samples, at least 1."""
    w = (os.cpu_count() or 1) if workers <= 0 else workers
    return max(1, min(w, n_tasks))


def render_samples(cfg: RenderConfig, seed: int, photo: np.ndarray, calib: Calibration,
                   specs: Sequence[SampleSpec], workers: int | None = None,
                   progress: str | None = None) -> Iterator[dict[str, Any]]:
    """Rows of all `specs` on one background, in order; a pool of `workers` processes (each
    with its own EGL context) when more than one. Rows depend on (seed, sample id) and inputs
    only, so the number of workers and the set of samples do not change any row."""
    from tqdm import tqdm

    n = resolve_workers(cfg.workers if workers is None else workers, len(specs))
    bar = tqdm(total=len(specs), desc=progress, unit="img", disable=progress is None or not specs,
               mininterval=2.0)
    try:
        if n == 1:
            r = shared_renderer(cfg, seed)
            r.set_background(photo, calib.K, calib.rvec, calib.tvec)
            for spec in specs:
                yield r.render(spec).row()
                bar.update()
            return
        import multiprocessing as mp

        # spawn: a forked child must not inherit a parent's EGL state
        ctx = mp.get_context("spawn")
        with ctx.Pool(n, initializer=_init_worker,
                      initargs=(cfg, seed, photo, calib, "1")) as pool:
            for row in pool.imap(_render_row, specs, chunksize=4):
                yield row
                bar.update()
    finally:
        bar.close()


# --------------------------------------------------------------------------------------------
# Contact sheet for people
# --------------------------------------------------------------------------------------------

def draw_annotations(img: np.ndarray, row: Mapping[str, Any]) -> np.ndarray:
    """Boxes (class colour), class names and visible fractions drawn on a decoded render; the
    target's box thick with a 'TARGET' tag; hidden blocks listed in the corner."""
    out = img.copy()
    hidden = []
    for box, cls, bid, vis, pres in zip(row["boxes"], row["classes"], row["block_ids"],
                                        row["visible"], row["present"]):
        if not pres or box is None:
            hidden.append(f"{bid}:{cls}")
            continue
        colour = COLOUR_RGB[cls.split("_", 1)[1]]
        bgr = tuple(int(255 * c) for c in colour[::-1])
        x1, y1, x2, y2 = (int(round(v)) for v in box)
        target = bid == row["target_block_id"]
        cv2.rectangle(out, (x1, y1), (x2 - 1, y2 - 1), (0, 0, 0), 4 if target else 3)
        cv2.rectangle(out, (x1, y1), (x2 - 1, y2 - 1), bgr, 2 if target else 1)
        text = f"{'TARGET ' if target else ''}{cls} {vis:.2f}"
        cv2.putText(out, text, (x1, max(10, y1 - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, text, (x1, max(10, y1 - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.38, bgr, 1, cv2.LINE_AA)
    lines = [str(row["sample_id"])] + ([f"hidden: {', '.join(hidden)}"] if hidden else [])
    for k, t in enumerate(lines):
        cv2.putText(out, t, (8, 22 + 20 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(out, t, (8, 22 + 20 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def pick_sheet_samples(samples: Any, backgrounds: Sequence[str], n_blocks: Mapping[int, int],
                       n_backgrounds: int = 4) -> list[tuple[str, list[str]]]:
    """For up to n backgrounds spread over `backgrounds`: a clean sample and a noisy variant of
    one layout (the busiest one not shown yet), else any clean and any noisy sample there."""
    bgs = list(backgrounds)
    if not bgs:
        return []
    picks, used = [], set()
    for bg in dict.fromkeys(bgs[round(i)] for i in np.linspace(0, len(bgs) - 1, min(n_backgrounds, len(bgs)))):
        sel = samples[samples["background_id"] == bg]
        if sel.empty:
            continue
        pairs = []
        for lid, g in sel.groupby("layout_id", sort=True):
            clean, noisy = g[g["variant"] == 0], g[g["variant"] > 0]
            if len(clean) and len(noisy):
                pairs.append((int(lid) in used, -int(n_blocks.get(int(lid), 0)), int(lid),
                              [clean["sample_id"].iloc[0], noisy["sample_id"].iloc[0]]))
        if pairs:
            _, _, lid, ids = min(pairs, key=lambda p: p[:3])
            used.add(lid)
        else:
            clean, noisy = sel[sel["variant"] == 0], sel[sel["variant"] > 0]
            ids = ([clean["sample_id"].iloc[0]] if len(clean) else []) + \
                  ([noisy["sample_id"].iloc[0]] if len(noisy) else [])
        picks.append((bg, ids))
    return picks


def _zoom(img: np.ndarray, rows: Sequence[Mapping[str, Any]], size: tuple[int, int]) -> np.ndarray:
    """The part of `img` around all visible blocks of `rows`, scaled to fit `size` (w, h)."""
    boxes = [b for r in rows for b, p in zip(r["boxes"], r["present"]) if p]
    if not boxes:
        return cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    b = np.array(boxes)
    cx, cy = (b[:, 0].min() + b[:, 2].max()) / 2, (b[:, 1].min() + b[:, 3].max()) / 2
    half_w = max((b[:, 2].max() - b[:, 0].min()) / 2 + 25, 60)
    half_h = max(half_w * size[1] / size[0], (b[:, 3].max() - b[:, 1].min()) / 2 + 25)
    half_w = half_h * size[0] / size[1]
    x0, x1 = int(max(0, cx - half_w)), int(min(img.shape[1], cx + half_w))
    y0, y1 = int(max(0, cy - half_h)), int(min(img.shape[0], cy + half_h))
    crop = img[y0:y1, x0:x1]
    scale = min(size[0] / crop.shape[1], size[1] / crop.shape[0])
    crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
    out = np.zeros((size[1], size[0], 3), np.uint8)
    out[: crop.shape[0], : crop.shape[1]] = crop
    return out


def write_contact_sheet(tiles: Sequence[Sequence[Mapping[str, Any]]], out_path: os.PathLike | str) -> None:
    """reports/renders.png: per background one row: the clean sample and a noisy variant,
    annotated (boxes, classes, visible fractions, target), then both unannotated and zoomed
    onto the blocks (to judge how they sit on the photo)."""
    from pipeline.common import write_bytes

    rows = []
    w, h = OUTPUT_SIZE
    for group in tiles:
        group = list(group)[:2]
        raw = [cv2.imdecode(np.frombuffer(r["image"], np.uint8), cv2.IMREAD_COLOR) for r in group]
        imgs = [draw_annotations(img, r) for img, r in zip(raw, group)]
        while len(imgs) < 2:
            imgs.append(np.zeros((h, w, 3), np.uint8))
        zooms = [_zoom(img, group, (w // 2, h)) for img in raw]
        while len(zooms) < 2:
            zooms.append(np.zeros((h, w // 2, 3), np.uint8))
        rows.append(np.hstack(imgs + zooms))
    if not rows:
        raise ValueError("contact sheet: nothing to draw (no samples)")
    ok, png = cv2.imencode(".png", np.vstack(rows))
    write_bytes(out_path, png.tobytes())
