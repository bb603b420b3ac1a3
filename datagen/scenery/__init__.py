"""Procedural, photo-like lab scenes for the synthetic backgrounds (stage `backgrounds`): a
checkerboard sheet on a table, a cluttered room, varied lights, optional distractor toys, camera
placement, and a real camera's flaws (lens distortion, blur, vignetting, sensor noise).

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

from datagen.scenery import gl  # noqa: F401  (first: sets PYOPENGL_PLATFORM before pyrender loads)
from datagen.scenery.backgrounds import render_background, render_view, rng_for_scene, truth_record
from datagen.scenery.cameras import (
    CameraModel,
    board_centre_world,
    board_in_view,
    board_to_camera,
    head_eye_position,
    look_at,
    sheet_outline,
    training_camera,
    validation_camera,
    view_camera,
)
from datagen.scenery.meshes import BoxBatch, board_mesh, quad_mesh, srgb_to_linear, trimesh_node
from datagen.scenery.ordered_scene import OrderedScene
from datagen.scenery.renderer import PhotoRenderer, Sensor
from datagen.scenery.scene import SceneSpec, build_scene
from datagen.scenery.textures import (
    TABLE_KINDS,
    cloth_texture,
    fbm,
    floor_texture,
    laminate_texture,
    linoleum_texture,
    melamine_texture,
    table_texture,
    wall_texture,
    wood_texture,
)
from datagen.scenery.toys import TOY_KINDS, toy_mesh

__all__ = [
    "OrderedScene",
    "CameraModel",
    "board_centre_world",
    "board_in_view",
    "board_to_camera",
    "head_eye_position",
    "look_at",
    "sheet_outline",
    "training_camera",
    "validation_camera",
    "view_camera",
    "TABLE_KINDS",
    "cloth_texture",
    "fbm",
    "floor_texture",
    "laminate_texture",
    "linoleum_texture",
    "melamine_texture",
    "table_texture",
    "wall_texture",
    "wood_texture",
    "BoxBatch",
    "board_mesh",
    "quad_mesh",
    "srgb_to_linear",
    "trimesh_node",
    "TOY_KINDS",
    "toy_mesh",
    "SceneSpec",
    "build_scene",
    "PhotoRenderer",
    "Sensor",
    "render_background",
    "render_view",
    "rng_for_scene",
    "truth_record",
]
