"""pyrender meshes and materials of the scene's surfaces, boxes and the checkerboard sheet."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import trimesh

from core.board import Board
from datagen.backgrounds.gl import pyrender


def srgb_to_linear(rgb: Any) -> np.ndarray:
    """Linear-light values of sRGB colours: pyrender treats factors and vertex colours as linear
    (only textures are decoded from sRGB) and gamma-encodes its output."""
    c = np.clip(np.asarray(rgb, np.float64), 0, 1)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _material(
    rgb: Sequence[float] | np.ndarray = (1, 1, 1),
    roughness: float = 0.8,
    metallic: float = 0.0,
    texture: np.ndarray | None = None,
    emissive: Sequence[float] | None = None,
) -> pyrender.MetallicRoughnessMaterial:
    tex = None
    if texture is not None:
        # RGBA: 4-byte texels keep every row 4-byte aligned (GL's default unpack alignment);
        # RGB rows of a width not divisible by 4 come out sheared and colour-shifted.
        rgb8 = (np.clip(texture, 0, 1) * 255 + 0.5).astype(np.uint8)
        tex = pyrender.Texture(source=cv2.cvtColor(rgb8, cv2.COLOR_RGB2RGBA), source_channels="RGBA")
    return pyrender.MetallicRoughnessMaterial(
        baseColorFactor=[*map(float, srgb_to_linear(rgb)), 1.0],
        baseColorTexture=tex,
        metallicFactor=metallic,
        roughnessFactor=roughness,
        emissiveFactor=None if emissive is None else list(emissive),
        emissiveTexture=tex if emissive is not None else None,
    )


def quad_mesh(corners: npt.ArrayLike, material: pyrender.Material) -> pyrender.Mesh:
    """A textured quad; corners (4, 3) in order (u0v0, u1v0, u1v1, u0v1), counter-clockwise
    seen from the side it faces. Texture row 0 is v = 1 (top of the image at the far edge)."""
    corners = np.asarray(corners, np.float32)
    n = np.cross(corners[1] - corners[0], corners[3] - corners[0])
    n = (n / np.linalg.norm(n)).astype(np.float32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    prim = pyrender.Primitive(
        positions=corners,
        normals=np.tile(n, (4, 1)),
        texcoord_0=uv,
        indices=np.array([[0, 1, 2], [0, 2, 3]], np.uint32),
        material=material,
    )
    return pyrender.Mesh([prim])


def trimesh_node(
    mesh: trimesh.Trimesh,
    rgb: Sequence[float] | np.ndarray,
    roughness: float = 0.7,
    smooth: bool = False,
    metallic: float = 0.0,
) -> pyrender.Mesh:
    return pyrender.Mesh.from_trimesh(mesh, material=_material(rgb, roughness, metallic), smooth=smooth)


class BoxBatch:
    """Flat-coloured boxes collected into one vertex-coloured mesh per roughness: shelves full
    of books would otherwise cost a draw call and a material each."""

    def __init__(self) -> None:
        self.parts: dict[float, list[trimesh.Trimesh]] = {}

    def add(
        self,
        extents: Sequence[float],
        centre: Sequence[float] | np.ndarray,
        rgb: Sequence[float] | np.ndarray,
        yaw: float = 0.0,
        roughness: float = 0.75,
    ) -> None:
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
    for a, b in [
        ((lo, lo), (hi, 0.0)),
        ((lo, board.side), (hi, hi)),
        ((lo, 0.0), (0.0, board.side)),
        ((board.side, 0.0), (hi, board.side)),
    ]:
        quads.append([(a[0], a[1]), (b[0], a[1]), (b[0], b[1]), (a[0], b[1])])
        cols.append(white)
    q = np.asarray(quads, np.float32)  # (Q, 4, 2)
    pos = np.concatenate([q, np.zeros((*q.shape[:2], 1), np.float32)], axis=2).reshape(-1, 3)
    T = board.board_to_torso()
    pos = (pos @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    normal = T[:3, 2].astype(np.float32)
    col = np.repeat(srgb_to_linear(np.asarray(cols)).astype(np.float32), 4)
    rgba = np.stack([col, col, col * 0.97, np.ones_like(col)], axis=1)
    base = np.arange(len(q), dtype=np.uint32)[:, None] * 4
    idx = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]]).astype(np.uint32)
    prim = pyrender.Primitive(
        positions=pos,
        normals=np.tile(normal, (len(pos), 1)),
        color_0=rgba,
        indices=idx,
        material=_material((1, 1, 1), roughness=0.9),
    )
    return pyrender.Mesh([prim])
