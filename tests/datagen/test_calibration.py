"""Stage `calibrate`: corner ordering, PnP with outliers, error reporting, and the accuracy
targets on all 15 synthetic backgrounds (rendered once per test session, ~50 s)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.board import Board
from core.errors import InputError
from datagen.backgrounds.synthetic import synthesize
from datagen.calibration import (
    Intrinsics,
    detect_corners,
    grid_symmetries,
    line_straightness,
    photos,
    pose_errors,
    resolve_orientation,
    solve_pose,
    square_parity_contrast,
    to_gray,
)
from pipeline.params import calibrate as calibrate_schema
from pipeline.params.all_sections import load_all_params

PARAMS = load_all_params(Path(__file__).resolve().parents[2] / "params.yaml")
BOARD = Board.from_params(PARAMS["backgrounds"]["board"])
K = np.array([[1200.0, 0, 960], [0, 1200, 540], [0, 0, 1]])


def flat_board_image(rvec: np.ndarray, tvec: np.ndarray, size=(1920, 1080)) -> np.ndarray:
    """An ideal pinhole image of the sheet (grey table), warped from a top-down drawing."""
    ppm = 2000  # drawing pixels per metre
    m, side = BOARD.margin, BOARD.side
    n = round((side + 2 * m) * ppm)
    top = np.full((n, n), 235, np.uint8)
    for i in range(BOARD.squares):
        for j in range(BOARD.squares):
            if (i + j) % 2 == 0:
                x0, y0 = round((m + i * BOARD.square_size) * ppm), round((m + j * BOARD.square_size) * ppm)
                top[y0 : y0 + round(BOARD.square_size * ppm), x0 : x0 + round(BOARD.square_size * ppm)] = 20
    # drawing pixel (u, v) centre -> board (u + 0.5) / ppm - m
    A = np.array([[1 / ppm, 0, 0.5 / ppm - m], [0, 1 / ppm, 0.5 / ppm - m], [0, 0, 1]])
    R, _ = cv2.Rodrigues(rvec)
    H = K @ np.c_[R[:, :2], tvec] @ A
    out = cv2.warpPerspective(top, H, size, flags=cv2.INTER_AREA, borderValue=110)
    return cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)


def pose_looking_from(camera_in_board: np.ndarray, roll: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """rvec, tvec of a camera at `camera_in_board` looking at the board centre."""
    from datagen.backgrounds import look_at

    c = np.array([BOARD.side / 2, BOARD.side / 2, 0])
    T_cb = look_at(camera_in_board, c, roll, up=(0, 1, 0))  # camera -> board
    T_bc = np.linalg.inv(T_cb)
    return cv2.Rodrigues(T_bc[:3, :3])[0].ravel(), T_bc[:3, 3]


@pytest.mark.parametrize(
    "cam_xy,roll", [((0.12, 0.45), 0.0), ((-0.1, 0.4), 0.7), ((0.35, 0.38), -0.5), ((0.2, 0.5), 3.0)]
)
def test_orientation_follows_board_frame(cam_xy, roll):
    """Whatever order the detector returns, the resolved corners are in board.inner_corners()
    order: the recovered pose equals the true one for cameras on the robot's side."""
    rvec, tvec = pose_looking_from(np.array([*cam_xy, 0.45]), roll)
    img = flat_board_image(rvec, tvec)
    corners, _ = detect_corners(to_gray(img), BOARD)
    for name, p in grid_symmetries(BOARD.squares - 1).items():
        orient = resolve_orientation(to_gray(img), corners[p], BOARD, K)
        ordered = corners[p][orient.order]
        pose = solve_pose(BOARD.inner_corners(), ordered, K, 2.0, 0.999, 200)
        rot, trans = pose_errors({"rvec": pose.rvec, "tvec": pose.tvec}, {"rvec": rvec, "tvec": tvec})
        assert rot < 0.1 and trans < 1e-3, f"detector order {name} resolved wrongly ({orient.name})"
        assert len(orient.rejected) == 7


def test_orientation_parity_rejects_wrong_colouring():
    """A board whose corner square is light (a 90-degree turn of the correct ordering) is
    never chosen: square (0, 0) must be dark."""
    rvec, tvec = pose_looking_from(np.array([0.12, 0.45, 0.45]))
    img = flat_board_image(rvec, tvec)
    corners, _ = detect_corners(to_gray(img), BOARD)
    orient = resolve_orientation(to_gray(img), corners, BOARD, K)
    good = corners[orient.order]
    assert square_parity_contrast(to_gray(img), good, BOARD) > 100
    turned = good[grid_symmetries(BOARD.squares - 1)["rot90"]]
    assert square_parity_contrast(to_gray(img), turned, BOARD) < -100


def test_pnp_ransac_rejects_outliers():
    rvec, tvec = pose_looking_from(np.array([0.05, 0.5, 0.5]), 0.2)
    obj = BOARD.inner_corners()
    px, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
    px = px.reshape(-1, 2) + np.random.default_rng(0).normal(0, 0.05, (len(obj), 2))
    bad = [3, 17, 30, 41, 48]
    px[bad] += [[12, -9], [-15, 4], [8, 8], [0, 20], [-11, -11]]
    pose = solve_pose(obj, px, K, 2.0, 0.999, 500)
    assert sorted(set(range(49)) - set(pose.inliers.tolist())) == bad
    rot, trans = pose_errors({"rvec": pose.rvec, "tvec": pose.tvec}, {"rvec": rvec, "tvec": tvec})
    assert rot < 0.05 and trans < 5e-4 and pose.rmse_px < 0.1


def test_line_straightness():
    g = np.stack(np.meshgrid(np.arange(7.0), np.arange(7.0)), -1).reshape(-1, 2) * 50
    assert line_straightness(g, 7) < 1e-9
    bent = g.copy()
    bent[24] += [0, 3]  # middle corner off its row by 3 px
    assert 1.5 < line_straightness(bent, 7) < 3.0


def test_missing_board_stops_with_named_photo(tmp_path):
    img = np.random.default_rng(0).integers(0, 255, (1080, 1920, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "bgX.png"), cv2.GaussianBlur(img, (0, 0), 3))
    intr = Intrinsics(K, np.zeros(5), 0.0, [], {}, [])
    with pytest.raises(InputError) as e:
        photos.calibrate_background("bgX", intr, BOARD, PARAMS["calibrate"], tmp_path, tmp_path / "cal")
    msg = str(e.value)
    assert "bgX.png" in msg and "not found" in msg and "findChessboardCornersSB" in msg and "half size" in msg
    assert not (tmp_path / "cal" / "bgX.json").exists()


def test_known_intrinsics_and_bad_mode():
    cfg = {"intrinsics": "known", "known": {"K": K.tolist(), "dist": [0, 0, 0, 0, 0]}}
    intr = photos.shared_intrinsics(cfg, BOARD, (1920, 1080), Path("views"))
    assert np.allclose(intr.K, K) and intr.views_used == []
    with pytest.raises(InputError, match="calibrate.known: null: expected"):
        photos.shared_intrinsics({"intrinsics": "known", "known": None}, BOARD, (1920, 1080), Path("views"))
    with pytest.raises(InputError, match="calibrate.intrinsics: 'guess' \\(a text\\): expected one of views, known"):
        calibrate_schema.SECTION["calibrate"].check({**PARAMS["calibrate"], "intrinsics": "guess"}, "calibrate")


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """All 15 synthetic photos + views rendered and calibrated in a temporary folder."""
    root = tmp_path_factory.mktemp("bg")
    synthesize(PARAMS, root / "backgrounds")
    bg, out = root / "backgrounds", root / "calibration"
    intr = photos.shared_intrinsics(PARAMS["calibrate"], BOARD, (1920, 1080), bg / "views")
    records = {
        i: photos.calibrate_background(i, intr, BOARD, PARAMS["calibrate"], bg, out)
        for i in PARAMS["backgrounds"]["ids"]
    }
    yield root, records


def test_accuracy_on_all_backgrounds(calibrated):
    """Targets: rotation <= 0.3 deg, translation <= 3 mm, RMSE <= 0.5 px, and the undistorted
    photo's board lines straight within 1 px (corners re-detected in the undistorted PNG)."""
    root, records = calibrated
    assert len(records) == 15
    for bg_id, rec in records.items():
        truth = json.loads((root / "backgrounds" / "truth" / f"{bg_id}.json").read_text())
        rot, trans = pose_errors(rec, truth)
        assert rot <= 0.3, (bg_id, rot)
        assert trans <= 0.003, (bg_id, trans)
        assert rec["reproj_rmse_px"] <= 0.5 and rec["inliers"] == 49, bg_id
        saved = json.loads((root / "calibration" / f"{bg_id}.json").read_text())
        for key in ("K", "dist", "rvec", "tvec", "reproj_rmse_px", "inliers", "image_size"):
            assert key in saved
        und = cv2.imread(str(root / "calibration" / f"{bg_id}.png"))
        assert und.shape == (1080, 1920, 3)
        again, _ = detect_corners(to_gray(und), BOARD)
        assert line_straightness(again, BOARD.squares - 1) <= 1.0, bg_id
        # the stored pose reprojects onto the undistorted photo with K alone (render's contract)
        px, _ = cv2.projectPoints(
            BOARD.inner_corners(), np.array(saved["rvec"]), np.array(saved["tvec"]), np.array(saved["K"]), None
        )
        d = np.linalg.norm(again[:, None] - px.reshape(1, -1, 2), axis=2).min(axis=1)
        assert d.max() < 0.6, bg_id


def test_intrinsics_close_to_truth(calibrated):
    root, records = calibrated
    truth = json.loads((root / "backgrounds" / "truth" / "bg00.json").read_text())
    K_est, K_true = np.array(records["bg00"]["K"]), np.array(truth["K"])
    assert np.abs(K_est[[0, 1], [0, 1]] / K_true[[0, 1], [0, 1]] - 1).max() < 0.003
    assert np.abs(K_est[:2, 2] - K_true[:2, 2]).max() < 3.0
    # every instance computes the same intrinsics (they are shared through the views)
    assert all(r["K"] == records["bg00"]["K"] and r["dist"] == records["bg00"]["dist"] for r in records.values())
