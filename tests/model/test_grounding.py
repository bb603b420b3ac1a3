"""model.grounding: the camera rays of the grounded head, its attention and its losses."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.nn import functional as F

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
    logits, _, _ = h.attend([f.expand(2, -1, -1, -1) for f in feats], h.sentence_vector(enc, mask))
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


def cell_head() -> GroundedReachHead:
    h = head(reach="cell")
    h.set_cell_joints(torch.rand(8 * 8 * 8, 6, generator=torch.Generator().manual_seed(0)))
    return h


@pytest.mark.parametrize("cell", [0, 17, 300, 511])
def test_the_cell_head_outputs_the_ik_tables_joints_exactly_for_a_one_hot_cell(cell: int, monkeypatch) -> None:
    h = cell_head()
    one_hot = torch.full((1, 512), -1e4)
    one_hot[0, cell] = 1e4
    monkeypatch.setattr(h, "cell_logits", lambda x, level_logits=None: one_hot)
    joints, logits = h.outputs(torch.zeros(1, 10))
    assert logits is not None
    assert torch.equal(joints[0], h.cell_joints[cell])


@pytest.mark.parametrize("cell", [(0, 0, 0), (3, 5, 0), (7, 7, 2), (4, 1, 6)])
def test_the_cell_prior_is_highest_on_the_cell_the_ray_meets_at_each_level(cell: tuple[int, int, int]) -> None:
    """With an untrained MLP zeroed out, the logits are the rays' prior: at the block's own level
    the best cell is the block's cell (grid index x * 64 + y * 8 + z, the IK table's order)."""
    from model.training.batches import cell_index

    calib = look_at_calibration(BOARD)
    u, v = project_board_points(calib, BOARD.cell_centre(*cell), IMAGE)
    sx, sy = INPUT[0] / IMAGE[0], INPUT[1] / IMAGE[1]
    box = torch.tensor([[u * sx - 8, v * sy - 8, u * sx + 8, v * sy + 8]], dtype=torch.float32)
    cam = torch.from_numpy(camera_vector(scaled_camera(calib, IMAGE)))[None]
    h = cell_head()
    torch.nn.init.zeros_(h.mlp[-1].weight)
    torch.nn.init.zeros_(h.mlp[-1].bias)
    logits = h.cell_logits(h.geometry(box, cam))[0].view(8, 8, 8)  # x, y, z
    x, y, z = cell
    assert divmod(int(logits[:, :, z].argmax()), 8) == (x, y)
    assert int(cell_index(torch.tensor([cell]), (8, 8))) == (x * 8 + y) * 8 + z


def box_on_cell(cell: tuple[int, int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """A 16-px box (input pixels) centred on the block at `cell` and the camera vector."""
    calib = look_at_calibration(BOARD)
    u, v = project_board_points(calib, BOARD.cell_centre(*cell), IMAGE)
    sx, sy = INPUT[0] / IMAGE[0], INPUT[1] / IMAGE[1]
    box = torch.tensor([[u * sx - 8, v * sy - 8, u * sx + 8, v * sy + 8]], dtype=torch.float32)
    return box, torch.from_numpy(camera_vector(scaled_camera(calib, IMAGE)))[None]


@pytest.mark.parametrize("cell", [(3, 5, 0), (7, 7, 2), (4, 1, 6)])
def test_level_features_pick_the_level_and_the_rays_the_cell_on_it(cell: tuple[int, int, int]) -> None:
    """The per-level logits start at zero (the geometry's prior alone); where they name the level,
    the best cell is the block's: the box fixes x-y once its level is known."""
    h = head(reach="cell", level_features=True)
    torch.nn.init.zeros_(h.mlp[-1].weight)
    torch.nn.init.zeros_(h.mlp[-1].bias)
    box, cam = box_on_cell(cell)
    geo = h.geometry(box, cam)
    assert h.level is not None
    torch.testing.assert_close(h.cell_logits(geo, h.level(torch.randn(1, 16))), h.cell_logits(geo))
    level = torch.full((1, 8), -50.0)
    level[0, cell[2]] = 50.0
    x, y, z = cell
    assert int(h.cell_logits(geo, level).argmax()) == (x * 8 + y) * 8 + z


def test_level_features_learn_from_the_cells_loss_and_need_the_cell_head() -> None:
    h = head(reach="cell", level_features=True)
    h.set_cell_joints(torch.rand(512, 6, generator=torch.Generator().manual_seed(0)))
    box, cam = box_on_cell((2, 3, 1))
    features = [torch.randn(1, 16, 34, 62)]
    boxes = box[:, None].expand(1, 34 * 62 * 9, 4)
    tokens = torch.randn(1, 5, 8)
    _, _, cells, _ = h(features, tokens, torch.ones(1, 5, dtype=torch.bool), boxes, cam)
    assert cells is not None
    h.cell_loss(cells, torch.tensor([(2 * 8 + 3) * 8 + 1])).backward()
    assert h.level is not None and h.level[-1].weight.grad is not None and h.level[-1].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="reach 'cell'"):
        head(level_features=True)


def test_sentence_levels_add_the_sentences_level_logits_to_the_image_ones_and_learn_from_the_cells_loss() -> None:
    """The sentence's per-level logits start at zero and are added to the level head's; the cells'
    cross-entropy trains them; a head without them draws the same initial weights as before."""
    torch.manual_seed(0)
    plain = head(reach="cell", level_features=True)
    torch.manual_seed(0)
    h = head(reach="cell", level_features=True, sentence_levels=True)
    assert h.sentence_level is not None and plain.sentence_level is None
    shared = plain.state_dict()
    assert all(torch.equal(v, shared[k]) for k, v in h.state_dict().items() if not k.startswith("sentence_level."))
    feats, s = torch.randn(2, 16), torch.randn(2, 8)
    assert plain.level is not None and h.level is not None
    torch.testing.assert_close(h.level_logits(feats, s), h.level(feats))
    torch.nn.init.normal_(h.sentence_level.weight)
    torch.testing.assert_close(h.level_logits(feats, s), h.level(feats) + h.sentence_level(s))
    torch.nn.init.zeros_(h.sentence_level.weight)
    h.set_cell_joints(torch.rand(512, 6, generator=torch.Generator().manual_seed(0)))
    box, cam = box_on_cell((2, 3, 1))
    boxes = box[:, None].expand(1, 34 * 62 * 9, 4)
    _, _, cells, _ = h(
        [torch.randn(1, 16, 34, 62)], torch.randn(1, 5, 8), torch.ones(1, 5, dtype=torch.bool), boxes, cam
    )
    assert cells is not None
    h.cell_loss(cells, torch.tensor([(2 * 8 + 3) * 8 + 1])).backward()
    assert h.sentence_level.weight.grad is not None and h.sentence_level.weight.grad.abs().sum() > 0
    only = head(reach="cell", sentence_levels=True)  # without the level head: the sentence's alone
    assert only.level is None and only.level_logits(feats, s) is not None
    with pytest.raises(ValueError, match="reach 'cell'"):
        head(sentence_levels=True)


def test_sentence_levels_alone_score_the_sentence_alone_and_add_no_weights() -> None:
    """sentence_level_logits: the sentence's layer on the projected sentence vector; the loss is the
    cross-entropy against the cell's level (z fastest in the grid order); no weights are added, so
    the head draws the same initial ones."""
    torch.manual_seed(0)
    plain = head(reach="cell", sentence_levels=True)
    torch.manual_seed(0)
    h = head(reach="cell", sentence_levels=True, sentence_levels_alone=True)
    assert h.sentence_levels_alone and not plain.sentence_levels_alone
    shared = plain.state_dict()
    assert h.state_dict().keys() == shared.keys() and all(torch.equal(v, shared[k]) for k, v in h.state_dict().items())
    assert h.sentence_level is not None
    torch.nn.init.normal_(h.sentence_level.weight)
    encoding, mask = torch.randn(2, 5, 8), torch.tensor([[1, 1, 0, 0, 0], [1, 1, 1, 1, 1]], dtype=torch.bool)
    said = h.sentence_level_logits(encoding, mask)
    torch.testing.assert_close(said, h.sentence_level(h.sentence_vector(encoding, mask)))
    cells = torch.tensor([(2 * 8 + 3) * 8 + 1, (7 * 8 + 0) * 8 + 5])
    torch.testing.assert_close(h.sentence_level_loss(said, cells), F.cross_entropy(said, torch.tensor([1, 5])))
    with pytest.raises(ValueError, match="needs sentence_levels"):
        head(reach="cell", sentence_levels_alone=True)
    with pytest.raises(ValueError, match="no sentence levels"):
        head(reach="cell").sentence_level_logits(encoding, mask)


def test_the_cell_head_learns_from_replay_and_its_loss_includes_the_cell() -> None:
    h = cell_head()
    h.replay, h.replay_batch = 64, 8
    box = torch.tensor([[100.0, 100.0, 120.0, 120.0]]).repeat(4, 1)
    cam = torch.from_numpy(camera_vector(scaled_camera(look_at_calibration(BOARD), IMAGE)))[None].repeat(4, 1)
    loss = h.replay_loss(box, cam, torch.rand(4, 6), torch.tensor([5, 6, 7, 8]))
    assert loss is not None and float(loss.detach()) > 1.0  # cross-entropy over 512 cells is part of it
    with pytest.raises(ValueError, match="regresses"):
        head().set_cell_joints(torch.zeros(512, 6))


def test_mode_decoding_gives_one_cells_joints_and_mean_decoding_their_expectation(monkeypatch) -> None:
    h = cell_head().eval()
    logits = torch.full((1, 512), -30.0)
    logits[0, 10], logits[0, 11] = 1.0, 0.9  # two neighbouring cells, nearly tied
    monkeypatch.setattr(h, "cell_logits", lambda x, level_logits=None: logits)
    mean, _ = h.outputs(torch.zeros(1, 10))
    h.decode = "mode"
    mode, _ = h.outputs(torch.zeros(1, 10))
    assert torch.equal(mode[0], h.cell_joints[10])  # the robot gets joints that reach a cell
    expected = logits.softmax(1) @ h.cell_joints
    torch.testing.assert_close(mean, expected)
    assert not torch.allclose(mean[0], h.cell_joints[10])
    h.train()  # training always learns through the expectation
    torch.testing.assert_close(h.outputs(torch.zeros(1, 10))[0], expected)


def class_prior_head(decode: str = "mean") -> GroundedReachHead:
    h = head(camera=False, num_classes=3, decode=decode)
    h.strides = (8,)
    assert h.named_class is not None
    with torch.no_grad():
        h.named_class.weight.zero_()
        h.named_class.bias.copy_(torch.tensor([0.0, 20.0, 0.0]))  # every sentence names class 1
    return h


def test_the_class_prior_puts_the_attention_on_anchors_the_detector_scores_as_the_named_class() -> None:
    torch.manual_seed(0)
    h = class_prior_head()
    feats = [torch.rand(1, 16, 2, 3)]
    n = 2 * 3 * 9
    class_logits = torch.full((1, n, 3), -8.0)
    class_logits[0, 5, 1] = 6.0  # a confident detection of the named class
    class_logits[0, 7, 2] = 6.0  # and one of another class
    enc, mask = torch.rand(1, 4, 8), torch.ones(1, 4, dtype=torch.bool)
    logits, _, _ = h.attend(feats, h.sentence_vector(enc, mask), class_logits)
    assert int(logits.argmax()) == 5
    assert logits.softmax(1)[0, 5] > 0.5 > logits.softmax(1)[0, 7]
    with pytest.raises(ValueError, match="class_logits"):
        h.attend(feats, h.sentence_vector(enc, mask))
    # the detector is not trained through the prior
    class_logits.requires_grad_(True)
    h.attend(feats, h.sentence_vector(enc, mask), class_logits)[0].sum().backward()
    assert class_logits.grad is None
    named = h.named_class_logits(enc, mask)
    assert float(GroundedReachHead.named_class_loss(named, torch.tensor([1])).detach()) < 1e-3


def test_mode_decoding_reads_the_box_of_the_top_anchor() -> None:
    torch.manual_seed(0)
    h = class_prior_head("mode").eval()
    feats = [torch.rand(1, 16, 2, 3)]
    n = 2 * 3 * 9
    class_logits = torch.full((1, n, 3), -8.0)
    class_logits[0, 5, 1] = 6.0
    boxes = torch.rand(1, n, 4) * 50
    boxes[..., 2:] += 60
    enc, mask = torch.rand(1, 4, 8), torch.ones(1, 4, dtype=torch.bool)
    seen = {}
    h.geometry = lambda box, camera: seen.setdefault("box", box) * 0 + torch.zeros(1, 4)  # type: ignore[method-assign]
    h(feats, enc, mask, boxes, None, None, class_logits)
    torch.testing.assert_close(seen["box"][0], boxes[0, 5])


def test_block_levels_read_every_matched_anchor_at_its_location() -> None:
    """block_level_loss: the level head on the tower's hidden vector at each matched anchor's
    location, cross-entropy against that block's level; unmatched anchors do not count."""
    h = head(reach="cell", level_features=True, block_levels=True)
    assert h.level is not None
    torch.nn.init.normal_(h.level[-1].weight)
    hidden = [torch.randn(2, 16, 3, 4), torch.randn(2, 16, 2, 2)]
    n = (12 + 4) * 9
    matched = [torch.full((n,), -1), torch.full((n,), -1)]
    matched[0][5 * 9 + 3] = 0  # location 5 of P3 (row 1, column 1), anchor 3 -> box 0
    matched[1][12 * 9 + 2 * 9 + 8] = 1  # location 2 of P4, its last anchor -> box 1
    levels = [torch.tensor([4]), torch.tensor([0, 6])]
    loss = h.block_level_loss(hidden, matched, levels)
    want = torch.stack(
        [
            torch.nn.functional.cross_entropy(h.level(hidden[0][0, :, 1, 1])[None], torch.tensor([4])),
            torch.nn.functional.cross_entropy(h.level(hidden[1][1, :, 1, 0])[None], torch.tensor([6])),
        ]
    ).mean()
    torch.testing.assert_close(loss, want)
    loss.backward()
    assert h.level[-1].weight.grad is not None and h.level[-1].weight.grad.abs().sum() > 0
    none = h.block_level_loss(hidden, [torch.full((n,), -1)] * 2, levels)
    assert float(none) == 0.0
    with pytest.raises(ValueError, match="level_features"):
        head(reach="cell", block_levels=True)


def _camera(calib) -> torch.Tensor:
    return torch.from_numpy(camera_vector(scaled_camera(calib, IMAGE)).astype(np.float64))[None]


def _boxes_at(calib, points: np.ndarray, half: float = 4.0) -> torch.Tensor:
    """Boxes [1, N, 4] (input pixels) of 2 * half px around the projections of board points [N, 3]."""
    uv = project_board_points(calib, points, IMAGE) * np.array([INPUT[0] / IMAGE[0], INPUT[1] / IMAGE[1]])
    return torch.from_numpy(np.concatenate([uv - half, uv + half], 1))[None]


def test_over_board_admits_every_block_centre_displaced_to_its_squares_edge() -> None:
    board, calib = BOARD, look_at_calibration(BOARD)
    x, y, z = np.meshgrid(np.arange(board.squares), np.arange(board.squares), np.arange(board.levels), indexing="ij")
    centres = board.cell_centre(x.ravel(), y.ravel(), z.ravel())
    # render.noise.displacement: +- 1 cm along each board axis, a third of a square
    shifted = np.concatenate([centres + [dx, dy, 0.0] for dx in (-0.01, 0.01) for dy in (-0.01, 0.01)])
    ok = head(camera=True).double().over_board(_boxes_at(calib, shifted), _camera(calib))
    assert ok.shape == (1, len(shifted)) and bool(ok.all())


def test_over_board_is_true_where_the_ray_meets_a_block_levels_plane_over_the_squares() -> None:
    """Points on the table around the board: admitted exactly where the line from the camera to
    the point crosses some block centre's height (level + 0.5 blocks) above the squared area."""
    board, calib = BOARD, look_at_calibration(BOARD)
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-0.35, board.side + 0.35, (400, 2)), np.zeros(400)]
    R = scaled_camera(calib, IMAGE)["R"]
    eye = -R.T @ np.asarray(calib["tvec"])
    heights = (np.arange(board.levels) + 0.5) * board.block_size
    t = (heights[None] - eye[2]) / (points[:, 2:3] - eye[2])  # [N, levels] along eye -> point
    cut = eye[None, None, :2] + t[..., None] * (points[:, None, :2] - eye[None, None, :2])
    inside = ((cut >= 0) & (cut <= board.side)).all(-1)
    margin = np.minimum(np.abs(cut), np.abs(cut - board.side)).min(-1).min(-1)
    clear = margin > 1e-3  # leave out the cuts within a millimetre of an edge
    expected = inside.any(1)
    got = head(camera=True).double().over_board(_boxes_at(calib, points), _camera(calib))[0].numpy()
    assert clear.sum() > 350 and 0.2 < expected[clear].mean() < 0.8
    np.testing.assert_array_equal(got[clear], expected[clear])


def test_on_board_leaves_the_anchors_off_the_board_out_of_the_attention_at_inference_only() -> None:
    torch.manual_seed(0)
    board, calib = BOARD, look_at_calibration(BOARD)
    h = head(camera=True, on_board=True, decode="mode").double()
    feats = [torch.rand(1, 16, 2, 3, dtype=torch.float64)]
    n = 2 * 3 * 9
    beside = np.array([[-0.3, board.side / 2, 0.0]] * (n // 2))  # on the table, 30 cm left of the board
    on = board.cell_centre(np.arange(n - n // 2) % board.squares, 3, 0)
    boxes = _boxes_at(calib, np.concatenate([beside, on]))
    enc, mask = torch.rand(1, 4, 8, dtype=torch.float64), torch.ones(1, 4, dtype=torch.bool)
    lowest = torch.finfo(torch.float64).min
    h.train()
    logits = h(feats, enc, mask, boxes, _camera(calib))[1]
    assert bool((logits > lowest).all())  # training: every anchor in the softmax
    h.eval()
    with torch.no_grad():
        logits = h(feats, enc, mask, boxes, _camera(calib))[1]
    assert bool((logits[0, : n // 2] == lowest).all()) and bool((logits[0, n // 2 :] > lowest).all())
    assert int(logits.argmax(1)) >= n // 2
    with pytest.raises(ValueError, match="camera"):
        head(camera=False, on_board=True)
    with pytest.raises(ValueError, match="camera"):
        h(feats, enc, mask, boxes, None)
