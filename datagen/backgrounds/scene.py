"""A whole background scene: the table with the sheet, the room, its clutter and the lights."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.board import Board
from core.camera import CV_TO_GL
from datagen.backgrounds.cameras import CameraModel, _unit, board_centre_world, look_at
from datagen.backgrounds.clutter import _add_furniture, _add_table_clutter
from datagen.backgrounds.gl import pyrender
from datagen.backgrounds.meshes import BoxBatch, _material, board_mesh, quad_mesh
from datagen.backgrounds.ordered_scene import OrderedScene
from datagen.backgrounds.textures import _hsv, _lerp, floor_texture, table_texture, wall_texture
from datagen.backgrounds.toys import _add_toys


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
    return look_at(eye, target) @ CV_TO_GL


def build_scene(
    rng: np.random.Generator, board: Board, spec: SceneSpec, T_cw: np.ndarray, cam: CameraModel
) -> pyrender.Scene:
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
    scene.add(
        quad_mesh(
            [[tx1, ty0, zt], [tx1, ty1, zt], [tx0, ty1, zt], [tx0, ty0, zt]],
            _material(roughness=rough[spec.table_kind], texture=top),
        )
    )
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
    scene.add(
        quad_mesh(
            [[rx0, ry0, floor_z], [rx1, ry0, floor_z], [rx1, ry1, floor_z], [rx0, ry1, floor_z]],
            _material(roughness=0.8, texture=floor_texture(rng, (1024, 1024))),
        )
    )
    scene.add(
        quad_mesh(
            [[rx0, ry0, ceil_z], [rx0, ry1, ceil_z], [rx1, ry1, ceil_z], [rx1, ry0, ceil_z]],
            _material(_hsv(0, 0, rng.uniform(0.8, 0.95)), roughness=0.9),
        )
    )
    wall_h = ceil_z - floor_z
    walls = [  # (bottom-left, bottom-right) seen from inside the room
        ((rx1, ry1), (rx1, ry0)),
        ((rx1, ry0), (rx0, ry0)),
        ((rx0, ry0), (rx0, ry1)),
        ((rx0, ry1), (rx1, ry1)),
    ]
    for k, ((ax, ay), (bx, by)) in enumerate(walls):
        width = float(np.hypot(bx - ax, by - ay))
        tex = wall_texture(rng, (512, int(512 * width / wall_h)), width)
        scene.add(
            quad_mesh(
                [[ax, ay, floor_z], [bx, by, floor_z], [bx, by, ceil_z], [ax, ay, ceil_z]],
                _material(roughness=0.9, texture=tex),
            )
        )
        if k in (0, 3) and rng.random() < 0.7:  # a bright window in the front or left wall
            f = rng.uniform(0.2, 0.6)
            a, b = np.array([ax, ay, 0.0]), np.array([bx, by, 0.0])
            inward = _unit(np.cross(b - a, [0.0, 0.0, 1.0])) * 0.01
            p0, p1 = a + (b - a) * f + inward, a + (b - a) * (f + 0.3) + inward
            zlo, zhi = floor_z + 0.9, min(ceil_z - 0.2, floor_z + 2.1)
            sky = np.ascontiguousarray(
                _lerp(
                    [0.95, 0.97, 1.0], [0.55, 0.7, 0.95], np.linspace(1, 0, 64, dtype=np.float32)[:, None].repeat(64, 1)
                )
            )
            sky[:, 30:34] = 0.85  # window bars
            sky[30:34, :] = 0.85
            scene.add(
                quad_mesh(
                    [p0 + [0, 0, zlo], p1 + [0, 0, zlo], p1 + [0, 0, zhi], p0 + [0, 0, zhi]],
                    _material(roughness=1.0, texture=sky, emissive=[0.9, 0.9, 0.9]),
                )
            )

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
    scene.add(
        pyrender.SpotLight(
            color=_colour_temperature(rng),
            intensity=rng.uniform(2.0, 4.0) * d2 * spec.light_scale,
            innerConeAngle=0.45,
            outerConeAngle=0.85,
        ),
        pose=_gl_pose_looking(eye, aim),
    )
    if rng.random() < 0.5:
        lamp = np.array([centre[0] + rng.uniform(-0.8, 0.8), centre[1] + rng.uniform(-1.0, 1.0), ceil_z - 0.3])
        d2 = float(np.sum((lamp - centre) ** 2))
        scene.add(
            pyrender.PointLight(
                color=_colour_temperature(rng), intensity=rng.uniform(0.5, 1.5) * d2 * spec.light_scale
            ),
            pose=_translation(lamp),
        )
    if rng.random() < 0.6:
        sun_dir = _unit([rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(0.8, 2.0)])
        scene.add(
            pyrender.DirectionalLight(color=[1.0, 0.97, 0.92], intensity=rng.uniform(0.5, 2.0) * spec.light_scale),
            pose=_gl_pose_looking(centre - sun_dir, centre),
        )
    fill = np.array([centre[0] - rng.uniform(0.3, 0.8), centre[1] + rng.uniform(-0.8, 0.8), z0 + rng.uniform(0.6, 1.0)])
    scene.add(
        pyrender.PointLight(color=_colour_temperature(rng), intensity=rng.uniform(0.2, 0.6) * spec.light_scale),
        pose=_translation(fill),
    )
    return scene


def _translation(p: Sequence[float] | np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T
