"""One synthetic background photo or calibration view, with its ground truth."""

from __future__ import annotations

from typing import Any

import numpy as np

from core.board import Board
from core.rng import rng_for
from datagen.backgrounds.cameras import (
    CameraModel,
    board_to_camera,
    sheet_outline,
    training_camera,
    validation_camera,
    view_camera,
)
from datagen.backgrounds.renderer import PhotoRenderer, Sensor
from datagen.backgrounds.scene import SceneSpec, build_scene
from datagen.backgrounds.textures import TABLE_KINDS


def render_background(
    renderer: PhotoRenderer,
    board: Board,
    sensor: Sensor,
    seed: int,
    bg_id: str,
    index: int,
    val: bool,
    distractors: bool,
) -> tuple[np.ndarray, dict[str, Any]]:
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
    photo = renderer.render(
        scene,
        T_cw,
        rng_for_scene(seed, "sensor", bg_id),
        sensor,
        meter_world=board.to_torso(sheet_outline(board)),
        shadows=shadows,
    )
    return photo, truth_record(
        cam,
        board,
        T_cw,
        kind=kind,
        split="val" if val else "train",
        distractors=distractors,
        toys=spec.notes.get("toys", []),
        table_clutter=spec.notes.get("table_clutter", 0),
        shadows=shadows,
    )


def render_view(
    renderer: PhotoRenderer, board: Board, sensor: Sensor, seed: int, k: int
) -> tuple[np.ndarray, dict[str, Any]]:
    """Calibration view k: the same camera, the board in another part of the frame."""
    cam = renderer.cam
    T_cw = view_camera(rng_for_scene(seed, "view-camera", k), cam, board, k)
    rng = rng_for_scene(seed, "view-scene", k)
    kind = TABLE_KINDS[k % len(TABLE_KINDS)]
    scene = build_scene(rng, board, SceneSpec(table_kind=kind, distractors=False), T_cw, cam)
    photo = renderer.render(
        scene,
        T_cw,
        rng_for_scene(seed, "view-sensor", k),
        sensor,
        meter_world=board.to_torso(sheet_outline(board)),
        shadows=False,
    )
    return photo, truth_record(cam, board, T_cw, kind=kind, split="view", distractors=False)


def truth_record(cam: CameraModel, board: Board, T_cw: np.ndarray, **extra: Any) -> dict[str, Any]:
    """The ground-truth JSON: the calibration keys plus camera placement for inspection."""
    rvec, tvec = board_to_camera(board, T_cw)
    cam_board = np.linalg.inv(board.board_to_torso()) @ T_cw
    return {
        "K": cam.K.tolist(),
        "dist": cam.dist.tolist(),
        "rvec": rvec.tolist(),
        "tvec": tvec.tolist(),
        "image_size": list(cam.size),
        "camera_in_torso": T_cw[:3, 3].tolist(),
        "camera_in_board": cam_board[:3, 3].tolist(),
        **extra,
    }


def rng_for_scene(seed: int, purpose: str, key: object) -> np.random.Generator:
    return rng_for(seed, "backgrounds", purpose, key)
