"""model.grounding: the camera rays of the grounded head, its attention and its losses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.data import camera_vector
from model.grounding import GroundedReachHead
from model.predict import project_board_points, scaled_camera
from tests.fixtures.cameras import look_at_calibration
from tests.fixtures.project import BOARD

IMAGE, INPUT = (990, 540), (496, 272)


def head(**kw) -> GroundedReachHead:
    return GroundedReachHead(16, 9, 8, INPUT, IMAGE, hidden=(8,), **kw)


@pytest.mark.parametrize("cell", [(0, 0, 0), (3, 5, 0), (7, 7, 2), (4, 1, 6)])
def test_the_ray_through_a_blocks_centre_meets_its_cell_at_its_level(cell: tuple[int, int, int]) -> None:
    board = BOARD
    calib = look_at_calibration(board)
    centre = board.cell_centre(*cell)
    u, v = project_board_points(calib, centre, IMAGE)
    sx, sy = INPUT[0] / IMAGE[0], INPUT[1] / IMAGE[1]
    half = 10.0
    box = torch.tensor([[u * sx - half, v * sy - half, u * sx + half, v * sy + half]], dtype=torch.float64)
    cam = torch.from_numpy(camera_vector(scaled_camera(calib, IMAGE)).astype(np.float64))[None]
    g = head().double().geometry(box, cam)
    per_level = g[0, : board.levels * 4].view(board.levels, 4)
    x, y, z = cell
    np.testing.assert_allclose(per_level[z, 0].item() * board.levels, x + 0.5, atol=2e-3)
    np.testing.assert_allclose(per_level[z, 1].item() * board.levels, y + 0.5, atol=2e-3)
    # the camera centre in the board frame (scaled by 1 / 0.5 m)
    R = scaled_camera(calib, IMAGE)["R"]
    eye = -R.T @ np.asarray(calib["tvec"])
    np.testing.assert_allclose(g[0, board.levels * 4 : board.levels * 4 + 3].numpy() * 0.5, eye, atol=1e-6)


def test_without_the_camera_the_geometry_is_the_box_in_image_units() -> None:
    box = torch.tensor([[100.0, 50.0, 120.0, 80.0]])
    g = head(camera=False).geometry(box, None)
    np.testing.assert_allclose(g[0].numpy(), [110 / 496, 65 / 272, 20 / 496, 30 / 272], rtol=1e-6)
    with pytest.raises(ValueError, match="camera"):
        head(camera=True).geometry(box, None)


def test_grounding_loss_is_low_when_the_attention_is_on_the_target() -> None:
    anchors = [torch.tensor([[0.0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50]])]
    target = torch.tensor([[20.0, 20, 30, 30]])
    on = GroundedReachHead.grounding_loss(torch.tensor([[0.0, 9.0, 0.0]]), anchors, target)
    off = GroundedReachHead.grounding_loss(torch.tensor([[9.0, 0.0, 0.0]]), anchors, target)
    assert on.item() < 0.01 < 8 < off.item()


def test_attention_sums_to_one_and_the_sentence_changes_it() -> None:
    torch.manual_seed(0)
    h = head(camera=False)
    for p in h.parameters():  # away from the zero-initialised FiLM, so the sentence acts
        torch.nn.init.normal_(p, std=0.3)
    feats = [torch.rand(1, 16, 4, 6), torch.rand(1, 16, 2, 3)]
    h.strides = (8, 16)
    enc = torch.rand(2, 5, 8)
    mask = torch.ones(2, 5, dtype=torch.bool)
    logits, _ = h.attend([f.expand(2, -1, -1, -1) for f in feats], enc, mask)
    assert logits.shape == (2, (4 * 6 + 2 * 3) * 9)
    a = logits.softmax(1)
    assert torch.allclose(a.sum(1), torch.ones(2))
    assert (a[0] - a[1]).abs().max() > 1e-3  # same image, two sentences: two attentions


def test_replay_fits_the_mlp_on_remembered_boxes() -> None:
    torch.manual_seed(0)
    h = head(camera=False, replay=8, replay_batch=4)
    assert h.replay_loss(torch.rand(2, 4) * 100, None, torch.rand(2, 6)).shape == ()
    for _ in range(6):
        h.replay_loss(torch.rand(2, 4) * 100, None, torch.rand(2, 6))
    assert len(h._memory[0]) == 8  # the last 8 rows only
    assert head(camera=False).replay_loss(torch.rand(2, 4), None, torch.rand(2, 6)) is None
