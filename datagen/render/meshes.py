"""The blocks' pyrender meshes and their shared grain texture atlas."""

from __future__ import annotations

import os
from typing import cast

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # before pyrender (and PyOpenGL) is first imported

import cv2
import numpy as np
import pyrender

from core.blocks import COLOUR_RGB
from core.rng import rng_for
from datagen.render.geometry import local_vertices

ATLAS_TILES = 4  # grain atlas is ATLAS_TILES x ATLAS_TILES windows, one per face draw


def grain_atlas(seed: int, grain: float, tile: int = 64) -> np.ndarray:
    """RGB uint8 atlas of ATLAS_TILES^2 grainy tiles (fine speckle + soft blotches), sRGB."""
    rng = rng_for(seed, "render-grain-atlas")
    n = tile * ATLAS_TILES
    fine = rng.standard_normal((n, n)).astype(np.float32)
    # cv2 stubs: GaussianBlur gives Mat | int/float array, which rejects the in-place division
    blotch = cast(np.ndarray, cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), 4.0))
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


def block_mesh(
    shape: str, colour: str, variant: int, texture: pyrender.Texture, size: float, roughness: float
) -> pyrender.Mesh:
    """A flat-shaded, textured pyrender mesh of one block; each face samples its own atlas tile
    (which tiles depends on `variant`) so neighbouring faces and blocks do not repeat."""
    pos: list[np.ndarray] = []
    nrm: list[np.ndarray] = []
    uvs: list[np.ndarray] = []
    idx: list[list[int]] = []
    for f, (pts, uv) in enumerate(_face_quads(shape, size)):
        n = np.cross(pts[1] - pts[0], pts[2] - pts[0])
        n /= np.linalg.norm(n)
        t = (7 * variant + 5 * f + (0 if shape == "cube" else 3)) % (ATLAS_TILES**2)
        tu, tv = t % ATLAS_TILES, t // ATLAS_TILES
        k0 = len(pos)
        pos.extend(pts)
        nrm.extend([n] * len(pts))
        uvs.extend((uv * 0.9 + 0.05 + [tu, tv]) / ATLAS_TILES)  # inset: no bleeding across tiles
        idx.extend([[k0, k0 + 1, k0 + 2]] + ([[k0, k0 + 2, k0 + 3]] if len(pts) == 4 else []))
    material = pyrender.MetallicRoughnessMaterial(
        baseColorFactor=[*COLOUR_RGB[colour], 1.0],
        baseColorTexture=texture,
        metallicFactor=0.0,
        roughnessFactor=roughness,
        alphaMode="OPAQUE",
    )
    prim = pyrender.Primitive(
        positions=np.asarray(pos, np.float32),
        normals=np.asarray(nrm, np.float32),
        texcoord_0=np.asarray(uvs, np.float32),
        indices=np.asarray(idx, np.uint32),
        material=material,
    )
    return pyrender.Mesh([prim], name=f"{shape}_{colour}_{variant}")
