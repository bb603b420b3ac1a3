"""The distractor toys on the table beside the sheet."""

from __future__ import annotations

import numpy as np
import trimesh

from core.board import Board
from datagen.backgrounds.cameras import CameraModel
from datagen.backgrounds.clutter import _far_from_sheet
from datagen.backgrounds.gl import pyrender
from datagen.backgrounds.meshes import trimesh_node
from datagen.backgrounds.textures import _hsv

TOY_KINDS = ("ball", "ring", "can", "capsule", "duck")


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


def _add_toys(
    rng: np.random.Generator,
    scene: pyrender.Scene,
    board: Board,
    table: tuple[float, ...],
    zt: float,
    T_cw: np.ndarray,
    cam: CameraModel,
) -> list[str]:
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
