"""The backgrounds stage's library: procedural, photo-like lab scenes for the synthetic photos (a
checkerboard sheet on a table, a cluttered room, varied lights, optional distractor toys, camera
placement, and a real camera's flaws: lens distortion, blur, vignetting, sensor noise;
`synthetic.synthesize`), and the import of real photos (`photos.import_photos`).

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

from datagen.backgrounds import gl  # noqa: F401  (first: sets PYOPENGL_PLATFORM before pyrender loads)
from datagen.backgrounds.cameras import (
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
from datagen.backgrounds.ordered_scene import OrderedScene
from datagen.backgrounds.renderer import PhotoRenderer, Sensor
from datagen.backgrounds.scene import SceneSpec, build_scene
from datagen.backgrounds.shots import render_background, render_view, rng_for_scene, truth_record
from datagen.backgrounds.textures import TABLE_KINDS, table_texture
from datagen.backgrounds.toys import TOY_KINDS, toy_mesh

__all__ = [
    # cameras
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
    # scenes and their rendering
    "OrderedScene",
    "SceneSpec",
    "build_scene",
    "PhotoRenderer",
    "Sensor",
    "TABLE_KINDS",
    "table_texture",
    "TOY_KINDS",
    "toy_mesh",
    # one photo or calibration view with its ground truth
    "render_background",
    "render_view",
    "rng_for_scene",
    "truth_record",
]
