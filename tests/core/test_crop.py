"""The board crop (core.crop): the region inside it, boxes there and back, the crop's intrinsics."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.board import Board
from core.camera import board_to_camera as board_to_cv
from core.camera import project, scale_intrinsics
from core.crop import FILL, BoardRegion, Crop, CropJitter, board_crop, jittered_crop

BOARD = {"squares": 8, "square_size": 0.03, "levels": 8, "block_size": 0.026}
SIZE = (990, 540)
OUT = (384, 224)


def cameras() -> list[dict]:
    """Cameras drawn as the synthetic photos' are (datagen.backgrounds: 4 training, 3 validation
    poses near the robot's eyes), K at the stored 990 x 540."""
    from datagen.backgrounds.cameras import CameraModel, board_to_camera, training_camera, validation_camera
    from pipeline.params.all_sections import load_all_params

    p = load_all_params()["backgrounds"]
    board = Board.from_params(p["board"])
    model = CameraModel.from_params(p["camera"])
    out = []
    for k, draw in enumerate([training_camera] * 4 + [validation_camera] * 3):
        T_cw = draw(np.random.default_rng(k), model, board)
        rvec, tvec = board_to_camera(board, T_cw)
        T = board_to_cv(rvec, tvec)
        out.append({"K": scale_intrinsics(model.K, model.size, SIZE), "R": T[:3, :3], "t": T[:3, 3]})
    return out


def stack_points() -> np.ndarray:
    """Corners of an 8-high stack's blocks on every cell (board frame)."""
    s, b = BOARD["square_size"], BOARD["block_size"]
    pts = []
    for x in range(8):
        for y in range(8):
            cx, cy = (x + 0.5) * s, (y + 0.5) * s
            for dx in (-b / 2, b / 2):
                for dy in (-b / 2, b / 2):
                    for z in (0.0, 8 * b):
                        pts.append([cx + dx, cy + dy, z])
    return np.array(pts)


def T_of(cam: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cam["R"], cam["t"]
    return T


@pytest.mark.parametrize("k", range(7))
def test_the_board_and_a_full_stack_on_any_cell_lie_inside_the_crop(k: int) -> None:
    cam = cameras()[k]
    crop = board_crop(cam, SIZE, BoardRegion.from_board(BOARD, 0.015), OUT)
    uv = project(cam["K"], T_of(cam), stack_points())
    inside = crop.points_to_crop(uv)
    assert (inside >= -0.5).all() and (inside[:, 0] <= OUT[0] - 0.5).all() and (inside[:, 1] <= OUT[1] - 0.5).all()
    assert abs(crop.sx / crop.sy - 1) < 0.01  # the crop keeps the aspect ratio (nearly isotropic)


def test_boxes_map_into_the_crop_and_back_within_half_a_pixel() -> None:
    crop = Crop(117.0, -23.0, 384 / 701, 224 / 409, OUT)
    rng = np.random.default_rng(0)
    boxes = np.sort(rng.uniform(0, 990, (50, 2)), 1)[:, [0, 0, 1, 1]]
    boxes[:, [1, 3]] = np.sort(rng.uniform(0, 540, (50, 2)), 1)
    back = crop.boxes_from_crop(crop.boxes_to_crop(boxes))
    assert np.abs(back - boxes).max() < 0.5
    assert np.abs(back - boxes).max() < 1e-9  # exact up to float rounding


@pytest.mark.parametrize("k", range(7))
def test_the_crop_intrinsics_project_a_block_centre_where_the_crop_puts_its_projection(k: int) -> None:
    cam = cameras()[k]
    crop = board_crop(cam, SIZE, BoardRegion.from_board(BOARD, 0.015), OUT)
    centres = np.array(
        [[(x + 0.5) * 0.03, (y + 0.5) * 0.03, (z + 0.5) * 0.026] for x, y, z in [(0, 0, 0), (7, 7, 7), (3, 5, 2)]]
    )
    in_image = project(cam["K"], T_of(cam), centres)
    in_crop = project(crop.intrinsics(cam["K"]), T_of(cam), centres)
    assert np.abs(crop.points_to_crop(in_image) - in_crop).max() < 1e-6


def test_the_crop_of_an_image_puts_a_pixel_where_the_map_says() -> None:
    """A bright pixel of the image lands where points_to_crop maps it (within a crop pixel)."""
    img = np.zeros((540, 990, 3), np.uint8)
    img[300:304, 500:504] = 255  # a 4 x 4 spot centred at (501.5, 301.5)
    crop = Crop(200.0, 100.0, 384 / 660, 224 / 385, OUT)
    out = crop.apply(img).astype(float).sum(2)
    ys, xs = np.nonzero(out)
    centre = np.array([np.average(xs, weights=out[ys, xs]), np.average(ys, weights=out[ys, xs])])
    assert np.abs(centre - crop.points_to_crop([501.5, 301.5])).max() < 0.6


def test_a_crop_box_past_the_image_is_filled_not_shifted() -> None:
    crop = Crop(-50.0, -40.0, 0.5, 0.5, (100, 60))
    out = crop.apply(np.full((100, 100, 3), 255, np.uint8))
    assert out.shape == (60, 100, 3)
    assert out[0, 0, 0] < 255 and out[-1, -1, 0] < 255 and out[40, 50, 0] == 255


@pytest.mark.parametrize("x0, y0", [(-50, -40), (-7, 3), (20, 10), (70, 45), (130, 90), (-130, -90)])
def test_a_crop_past_the_edges_is_the_crop_of_the_image_in_a_grey_frame(x0: int, y0: int) -> None:
    """Cropping only the window and its border gives the bits of cropping the image framed in FILL
    on every side, also for a window partly or wholly outside the image."""
    image = np.random.default_rng(0).integers(0, 256, (100, 120, 3), np.uint8)
    crop = Crop(float(x0), float(y0), 0.5, 0.4, (48, 24))  # a 96 x 60 window
    m = 200
    framed = cv2.copyMakeBorder(image, m, m, m, m, cv2.BORDER_CONSTANT, value=(FILL,) * 3)
    window = framed[m + y0 : m + y0 + 60, m + x0 : m + x0 + 96]
    assert np.array_equal(crop.apply(image), cv2.resize(window, (48, 24), interpolation=cv2.INTER_AREA))


@pytest.mark.parametrize("k", range(7))
def test_the_outline_keeps_the_board_and_any_stack_and_greys_the_rest(k: int) -> None:
    """With the region's outline every pixel a block on any cell can cover (the board up to a full
    stack) keeps its value; the crop's pixels outside the outline are grey; without it, none."""
    cam = cameras()[k]
    region = BoardRegion.from_board(BOARD, 0.015, outline=True)
    crop = board_crop(cam, SIZE, region, OUT)
    plain = board_crop(cam, SIZE, BoardRegion.from_board(BOARD, 0.015), OUT)
    assert crop.as_vector().tolist() == plain.as_vector().tolist() and plain.outline is None
    assert crop.outline is not None and len(crop.outline) >= 4
    inside = crop.inside()
    uv = np.round(crop.points_to_crop(project(cam["K"], T_of(cam), stack_points()))).astype(int)
    uv = uv[(uv[:, 0] >= 0) & (uv[:, 0] < OUT[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < OUT[1])]
    assert len(uv) and inside[uv[:, 1], uv[:, 0]].all()
    assert 0.2 < inside.mean() < 1.0  # the crop's corners lie outside the outline
    image = np.random.default_rng(k).integers(0, 256, (SIZE[1], SIZE[0], 3), dtype=np.uint8)
    out, whole = crop.apply(image), plain.apply(image)  # whole: grey only past the image's edge
    assert (out[inside] == whole[inside]).all() and (out[~inside] == FILL).all()
    assert (whole[~inside] != FILL).any() and plain.inside().all()


def test_the_train_section_gives_the_region_it_frames() -> None:
    train = {"frame": "board", "crop_margin": 0.015, "crop_outline": True}
    assert BoardRegion.of_train(train, BOARD) == BoardRegion(0.24, 8 * 0.026, 0.015, outline=True)
    assert BoardRegion.of_train({**train, "frame": "image"}, BOARD) is None


@pytest.mark.parametrize("k", range(7))
def test_a_jittered_crop_keeps_every_block_and_its_intrinsics_project_as_the_crop_maps(k: int) -> None:
    """The training crops' jitter (train.crop_jitter): scale within 1 +- amount (or what the kept
    boxes need), every kept box inside, the same output size, the crop's intrinsics still exact;
    the same draw for the same generator state, another for another."""
    cam = cameras()[k]
    region = BoardRegion.from_board(BOARD, 0.015)
    base = board_crop(cam, SIZE, region, OUT)
    corners = project(cam["K"], T_of(cam), stack_points()).reshape(-1, 8, 2)[::9]  # one full stack in every ninth cell
    keep = np.concatenate([corners.min(1), corners.max(1)], 1)
    centres = np.array([[(x + 0.5) * 0.03, (y + 0.5) * 0.03, 0.013] for x, y in [(0, 0), (7, 7), (3, 5)]])
    scales, origins = [], []
    for seed in range(40):
        crop = jittered_crop(base, cam, region, keep, CropJitter(0.15, 0.075), np.random.default_rng(seed))
        inside = crop.boxes_to_crop(keep)
        assert crop.size == base.size and (inside[:, :2] >= 0).all()
        assert (inside[:, 2] <= OUT[0]).all() and (inside[:, 3] <= OUT[1]).all()
        needed = OUT[0] / (np.ptp(keep[:, [0, 2]]) + 3)  # the scale at which the kept boxes just fit
        assert 1 / 1.15 - 0.01 <= base.sx / crop.sx and crop.sx >= min(base.sx / 1.15, needed) - 0.01
        in_image = project(cam["K"], T_of(cam), centres)
        in_crop = project(crop.intrinsics(cam["K"]), T_of(cam), centres)
        assert np.abs(crop.points_to_crop(in_image) - in_crop).max() < 1e-6
        scales.append(base.sx / crop.sx)
        origins.append((crop.x0, crop.y0))
    assert np.ptp(scales) > 0.05 and len(set(origins)) > 20  # the draws differ
    again = jittered_crop(base, cam, region, keep, CropJitter(0.15, 0.075), np.random.default_rng(3))
    assert again == jittered_crop(base, cam, region, keep, CropJitter(0.15, 0.075), np.random.default_rng(3))
    tight = jittered_crop(base, cam, region, keep, CropJitter(0.0, 0.0), np.random.default_rng(3))
    assert abs(tight.sx - base.sx) < 0.01 * base.sx  # no jitter: the board crop's box, up to rounding
