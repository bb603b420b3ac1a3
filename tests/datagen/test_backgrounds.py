"""Stage `backgrounds`: camera model and placement, the render's pixel convention, one full
photo, and importing user photos."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.board import Board
from core.errors import InputError
from datagen import backgrounds as scenery
from datagen.backgrounds import photos
from datagen.calibration import detect_corners
from pipeline.params.all_sections import load_all_params

PARAMS = load_all_params(Path(__file__).resolve().parents[2] / "params.yaml")
BG = PARAMS["backgrounds"]
BOARD = Board.from_params(BG["board"])
CAM = scenery.CameraModel.from_params(BG["camera"])


@pytest.fixture(scope="module")
def renderer():
    r = scenery.PhotoRenderer(CAM, 1)
    yield r
    r.close()


def test_distortion_map_inverts_opencv_model(renderer):
    """Each photo pixel samples the pinhole render where OpenCV's model says it should."""
    rng = np.random.default_rng(0)
    xy = np.c_[rng.uniform(-0.75, 0.75, 500), rng.uniform(-0.42, 0.42, 500), np.ones(500)]
    px, _ = cv2.projectPoints(xy, np.zeros(3), np.zeros(3), CAM.K, CAM.dist)
    px = px.reshape(-1, 2)
    keep = (px[:, 0] > 1) & (px[:, 0] < 1918) & (px[:, 1] > 1) & (px[:, 1] < 1078)
    px, xy = px[keep], xy[keep]
    mx = cv2.remap(
        renderer.map_x, px[:, 0].astype(np.float32)[None], px[:, 1].astype(np.float32)[None], cv2.INTER_LINEAR
    )
    my = cv2.remap(
        renderer.map_y, px[:, 0].astype(np.float32)[None], px[:, 1].astype(np.float32)[None], cv2.INTER_LINEAR
    )
    want = xy[:, :2] * np.diag(renderer.K_render)[:2] + renderer.K_render[:2, 2]
    err = np.hypot(mx.ravel() - want[:, 0], my.ravel() - want[:, 1])
    assert err.max() < 0.01


def test_pinhole_render_matches_opencv_projection(renderer):
    """pyrender's principal-point convention is handled: detected corners of a plain render sit
    on cv2.projectPoints of the board corners with K_render (no half-pixel shift)."""
    rng = scenery.rng_for_scene(1, "test", "pinhole")
    T = scenery.training_camera(rng, CAM, BOARD)
    scene = scenery.build_scene(rng, BOARD, scenery.SceneSpec("laminate", False), T, CAM)
    img = renderer.pinhole(scene, T, shadows=False)
    corners, _ = detect_corners((img.mean(axis=2) * 255).astype(np.uint8), BOARD)
    rvec, tvec = scenery.board_to_camera(BOARD, T)
    px, _ = cv2.projectPoints(BOARD.inner_corners(), rvec, tvec, renderer.K_render, None)
    d = np.linalg.norm(corners[:, None] - px.reshape(1, -1, 2), axis=2).min(axis=1)
    assert np.abs(d).max() < 0.25 and np.sqrt(np.mean(d**2)) < 0.1


def test_camera_placement():
    """Validation cameras sit near NICO's eyes, training ones vary more; all on the robot's side
    and all see the whole sheet."""
    eye = scenery.head_eye_position()
    val = [
        scenery.validation_camera(scenery.rng_for_scene(2020, "camera", i), CAM, BOARD)
        for i in ("bg12", "bg13", "bg14")
    ]
    train = [
        scenery.training_camera(scenery.rng_for_scene(2020, "camera", f"bg{i:02d}"), CAM, BOARD) for i in range(12)
    ]
    T_bw_inv = np.linalg.inv(BOARD.board_to_torso())
    for T in val + train:
        assert scenery.board_in_view(CAM, BOARD, T, extra=0.01, margin_px=20)
        c_board = T_bw_inv[:3, :3] @ T[:3, 3] + T_bw_inv[:3, 3]
        assert c_board[2] > 0.2 and c_board[1] > BOARD.side / 2 + 0.05, "camera on the robot's side, above"
    assert max(np.linalg.norm(T[:3, 3] - eye) for T in val) < 0.3
    spread = lambda Ts: np.ptp(np.array([T[:3, 3] for T in Ts]), axis=0).max()  # noqa: E731
    assert spread(train) > 2 * spread(val)
    again = scenery.training_camera(scenery.rng_for_scene(2020, "camera", "bg00"), CAM, BOARD)
    np.testing.assert_array_equal(again, train[0])


def test_textures_differ_and_stay_in_range():
    rng = np.random.default_rng(3)
    tex = {k: scenery.table_texture(rng, k, (128, 160)) for k in scenery.TABLE_KINDS}
    for t in tex.values():
        assert t.shape == (128, 160, 3) and t.min() >= 0 and t.max() <= 1 and t.std() > 0.003
    means = np.array([t.mean(axis=(0, 1)) for t in tex.values()])
    assert np.min([np.abs(a - b).max() for i, a in enumerate(means) for b in means[i + 1 :]]) > 0.01
    with pytest.raises(ValueError, match="unknown table kind"):
        scenery.table_texture(rng, "marble", (8, 8))


def test_toys_are_neither_cubes_nor_pyramids():
    rng = np.random.default_rng(0)
    for kind in scenery.TOY_KINDS:
        parts, _, radius, height = scenery.toy_mesh(rng, kind)
        for m in parts:
            # a cube has 8 vertices, a pyramid 5: every toy is curved (many vertices)
            assert len(m.vertices) > 20
        assert 0 < height < 0.08 and radius < 0.06


def test_one_background_photo(renderer):
    """A distractor training photo: right size, toys present, ground truth consistent, and the
    render repeatable (same seed -> same photo, up to llvmpipe's rare few-pixel jitter)."""
    sensor = scenery.Sensor.from_params(BG["sensor"])
    photo, truth = scenery.render_background(renderer, BOARD, sensor, 2020, "bg03", 3, val=False, distractors=True)
    assert photo.shape == (1080, 1920, 3) and photo.dtype == np.uint8
    assert truth["toys"], "distractor photo without toys"
    assert truth["image_size"] == [1920, 1080] and np.allclose(truth["K"], CAM.K)
    corners, _ = detect_corners(cv2.cvtColor(photo, cv2.COLOR_RGB2GRAY), BOARD)
    px, _ = cv2.projectPoints(BOARD.inner_corners(), np.array(truth["rvec"]), np.array(truth["tvec"]), CAM.K, CAM.dist)
    d = np.linalg.norm(corners[:, None] - px.reshape(1, -1, 2), axis=2).min(axis=1)
    assert np.sqrt(np.mean(d**2)) < 0.15, "ground truth does not reproduce the photo's corners"
    noise = photo.astype(float) - cv2.GaussianBlur(photo, (0, 0), 2).astype(float)
    assert 0.5 < noise[500:600, 100:300].std() < 8, "sensor noise missing or excessive"
    photo2, _ = scenery.render_background(renderer, BOARD, sensor, 2020, "bg03", 3, val=False, distractors=True)
    # Same seed, same photo. Software GL (llvmpipe) is not always bit-exact: now and then a
    # dozen pixels differ by a few levels, so allow that much and no more.
    diff = np.abs(photo.astype(int) - photo2.astype(int))
    assert diff.max() <= 6 and (diff.max(axis=2) > 0).mean() < 1e-4


def _write(path: Path, size: tuple[int, int], value: int = 128) -> None:
    img = np.full((size[1], size[0], 3), value, np.uint8)
    cv2.putText(img, path.stem, (10, size[1] // 2), cv2.FONT_HERSHEY_SIMPLEX, 3, (0, 0, 0), 5)
    cv2.imwrite(str(path), img)


def test_import_user_photos(tmp_path):
    src, out = tmp_path / "photos", tmp_path / "out"
    src.mkdir()
    _write(src / "a.png", (1920, 1080))
    _write(src / "b.jpg", (3840, 2160))
    manifest = photos.import_photos(src, ["a", "b"], out)
    assert cv2.imread(str(out / "b.png")).shape == (1080, 1920, 3)
    assert manifest["resized"] == {"b": "resized from 3840 x 2160"}
    views = json.loads((out / "views" / "views.json").read_text())
    assert [v["file"] for v in views["views"]] == ["a.png", "b.png"] and "photos themselves" in views["origin"]
    (src / "views").mkdir()
    _write(src / "views" / "v1.png", (1920, 1080))
    photos.import_photos(src, ["a", "b"], tmp_path / "out2")
    views = json.loads((tmp_path / "out2" / "views" / "views.json").read_text())
    assert [v["file"] for v in views["views"]] == ["v1.png"]


def test_import_errors_name_file_and_reason(tmp_path):
    src = tmp_path / "photos"
    src.mkdir()
    _write(src / "a.png", (1920, 1080))
    with pytest.raises(InputError, match="photo c: no c.png"):
        photos.import_photos(src, ["a", "c"], tmp_path / "out")
    _write(src / "d.png", (1600, 1200))
    with pytest.raises(InputError, match=r"d.png: image size: 1600 x 1200 is not 1920:1080"):
        photos.import_photos(src, ["d"], tmp_path / "out")
    (src / "e.png").write_bytes(b"not an image")
    with pytest.raises(InputError, match="e.png: image: cannot be read"):
        photos.import_photos(src, ["e"], tmp_path / "out")
    with pytest.raises(InputError, match="folder does not exist"):
        photos.import_photos(tmp_path / "nope", ["a"], tmp_path / "out")
