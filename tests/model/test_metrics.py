"""model.metrics against hand-computed cases: VOC mAP, per-cell mAP, Pearson, visuomotor, reach."""

from __future__ import annotations

import numpy as np
import pytest

from model.metrics import (
    box_iou,
    cell_grid,
    derangement,
    evaluate_detections,
    location_bias,
    mse,
    pearson,
    reach_metrics,
    reach_samples,
    visuomotor_metrics,
    voc_ap,
    wrong_object_kinds,
    wrong_object_rates,
)
from tests.fixtures.project import BOARD

GT = np.array([[0.0, 0.0, 10.0, 10.0]])


def one(boxes, scores, labels, gt_boxes=GT, gt_labels=(0,), num_classes=2, cells=None):
    det = [
        {
            "boxes": np.asarray(boxes, float).reshape(-1, 4),
            "scores": np.asarray(scores, float),
            "labels": np.asarray(labels, int),
        }
    ]
    gt = [{"boxes": np.asarray(gt_boxes, float).reshape(-1, 4), "labels": np.asarray(gt_labels, int)}]
    if cells is not None:
        gt[0]["cells"] = np.asarray(cells)
    return evaluate_detections(det, gt, num_classes)


def test_voc_ap_all_point_interpolation():
    # recall/precision after each detection: hit, miss, hit on 2 GT -> envelope 1 on [0, .5], 2/3 on (.5, 1]
    assert voc_ap(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3])) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert voc_ap(np.array([]), np.array([])) == 0.0
    # a dip in precision is filled by the envelope (all-point, not 11-point)
    assert voc_ap(np.array([0.25, 0.25, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3, 0.8])) == pytest.approx(
        0.25 + 0.75 * 0.8
    )


def test_perfect_and_empty():
    r = one(GT, [0.9], [0])
    assert r.map50 == 1.0 and r.classes[0].ap == 1.0 and r.classes[1].ap is None  # class 1 has no GT: left out
    r = one(np.zeros((0, 4)), [], [])
    assert r.map50 == 0.0 and r.detections == 0
    # no ground truth at all: mAP undefined, not 0
    r = one(GT, [0.9], [0], gt_boxes=np.zeros((0, 4)), gt_labels=())
    assert r.map50 is None and r.classes[0].ap is None


def test_duplicates_and_order():
    # the same box twice: one hit, one false positive; the hit comes first -> AP 1
    r = one([GT[0], GT[0]], [0.9, 0.8], [0, 0])
    assert r.classes[0].ap == 1.0 and r.classes[0].detections == 2
    # a bad box scored higher than the good one: precision 1/2 at full recall -> AP 0.5
    r = one([[0, 0, 10, 3], GT[0]], [0.9, 0.8], [0, 0])
    assert r.classes[0].ap == pytest.approx(0.5)
    # a duplicate cannot take a second, farther GT box of another class
    r = one([GT[0], GT[0]], [0.9, 0.8], [0, 0], gt_boxes=[GT[0], [20, 0, 30, 10]], gt_labels=[0, 1])
    assert r.classes[0].ap == 1.0 and r.classes[1].ap == 0.0 and r.map50 == pytest.approx(0.5)


def test_wrong_class_is_a_miss():
    r = one(GT, [0.9], [1])
    assert r.classes[0].ap == 0.0 and r.classes[1].ap is None and r.map50 == 0.0


@pytest.mark.parametrize("w,hit", [(4.9, False), (5.0, True), (5.1, True)])
def test_iou_threshold_boundary(w, hit):
    # a box inside the GT covering w/10 of it has IoU w/10: 0.49 misses, 0.50 and 0.51 hit (IoU >= 0.5)
    box = [[0.0, 0.0, 10.0, w]]
    assert box_iou(box, GT)[0, 0] == pytest.approx(w / 10)
    assert one(box, [0.9], [0]).map50 == (1.0 if hit else 0.0)


def test_several_classes_and_images():
    # image 1: two class-0 blocks, one class-1 block; image 2: one class-0 block
    gts = [
        {"boxes": np.array([[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10]], float), "labels": np.array([0, 0, 1])},
        {"boxes": np.array([[0, 0, 10, 10]], float), "labels": np.array([0])},
    ]
    dets = [
        {
            "boxes": np.array([[0, 0, 10, 10], [60, 0, 70, 10], [41, 0, 50, 10]], float),
            "scores": np.array([0.9, 0.8, 0.6]),
            "labels": np.array([0, 0, 1]),
        },
        {
            "boxes": np.array([[0, 0, 10, 10], [0, 0, 10, 10]], float),
            "scores": np.array([0.7, 0.5]),
            "labels": np.array([0, 1]),
        },
    ]
    r = evaluate_detections(dets, gts, 3)
    # class 0 (3 GT), by score: 0.9 hit, 0.8 miss, 0.7 hit -> recall 1/3, 1/3, 2/3; precision 1, 1/2, 2/3
    assert r.classes[0].ap == pytest.approx(1 / 3 * 1 + 1 / 3 * 2 / 3)
    # class 1 (1 GT): 0.6 hit (IoU 0.9), 0.5 in image 2 miss -> AP 1
    assert r.classes[1].ap == pytest.approx(1.0)
    assert r.classes[2].ap is None
    assert r.map50 == pytest.approx((5 / 9 + 1.0) / 2)
    assert [c.instances for c in r.classes] == [3, 1, 0]


def test_per_cell_attribution():
    gts = [
        {
            "boxes": np.array([[0, 0, 10, 10], [20, 0, 30, 10]], float),
            "labels": np.array([0, 1]),
            "cells": np.array([[1, 2], [3, 4]]),
        }
    ]
    # a hit on the first block, a wrong-class box on the second, a box far from both
    dets = [
        {
            "boxes": np.array([[0, 0, 10, 10], [20, 0, 30, 10], [80, 80, 90, 90]], float),
            "scores": np.array([0.9, 0.8, 0.7]),
            "labels": np.array([0, 0, 1]),
        }
    ]
    r = evaluate_detections(dets, gts, 2)
    assert r.per_cell[(1, 2)]["map"] == 1.0 and r.per_cell[(1, 2)]["instances"] == 1
    assert r.per_cell[(3, 4)]["map"] == 0.0 and r.per_cell[(3, 4)]["detections"] == 1  # the wrong-class box
    assert r.unattributed_detections == 1
    bias = location_bias(r.per_cell)
    assert bias.r is None and "only 2" in bias.reason


def test_pearson_and_degenerate_cases():
    x, y = [1, 2, 3, 4, 5], [0.9, 0.7, 0.8, 0.4, 0.5]
    c = pearson(x, y)
    from scipy.stats import pearsonr

    ref = pearsonr(x, y)
    assert c.r == pytest.approx(ref.statistic) and c.p == pytest.approx(ref.pvalue) and c.reason is None
    c = pearson([1, 2, 3], [0.5, 0.5, 0.5])
    assert c.r is None and c.p is None and "constant" in c.reason
    per_cell = {
        (0, 0): {"map": 1.0, "instances": 3},
        (1, 0): {"map": 1.0, "instances": 5},
        (2, 0): {"map": 1.0, "instances": 9},
        (3, 0): {"map": None, "instances": 0},
    }
    c = location_bias(per_cell)
    assert c.r is None and c.n == 3 and "constant" in c.reason


def test_visuomotor_metrics():
    lower, upper = np.zeros(6), np.full(6, np.pi)  # normalised error e -> e * 180 degrees
    true = np.full((4, 6), 0.5)
    pred = true.copy()
    pred[:, 0] += 0.1
    pred[2:, 1] -= 0.2
    names = [f"j{k}" for k in range(6)]
    m = visuomotor_metrics(pred, true, lower, upper, names, n_blocks=[2, 2, 3, 3])
    assert m["mse"] == pytest.approx((4 * 0.01 + 2 * 0.04) / 24)
    assert m["mse_per_joint"]["j0"] == pytest.approx(0.01) and m["mse_per_joint"]["j1"] == pytest.approx(0.02)
    assert m["mae_deg"]["j0"] == pytest.approx(18.0) and m["mae_deg"]["j1"] == pytest.approx(18.0)
    assert m["rmse_deg"]["j1"] == pytest.approx(np.sqrt(0.5 * 36.0**2))
    assert m["mse_by_blocks"][2] == {"mse": pytest.approx(0.01 / 6), "samples": 2}
    assert m["mse_by_blocks"][3]["mse"] == pytest.approx((0.01 + 0.04) / 6)
    assert mse(true[0], true) == 0.0


def test_derangement():
    rng = np.random.default_rng(0)
    for n in (2, 3, 10, 101):
        p = derangement(n, rng)
        assert sorted(p) == list(range(n)) and not np.any(p == np.arange(n))
    with pytest.raises(ValueError):
        derangement(1, rng)


def test_reach_from_known_angles():
    """Grasp points from MuJoCo FK of known angles; targets and blocks placed around them."""
    from datagen.ik import Robot

    board = BOARD
    robot = Robot(board)
    q = np.array(
        [[0.0, -1.2, 0.2, -1.3, 0.0, -0.45], [0.3, -1.0, 0.1, -1.1, 0.2, -0.3], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]
    )
    g = robot.fk_board(q)
    np.testing.assert_allclose(board.to_torso(g), robot.fk(q), atol=1e-12)
    radius = board.block_size / 2
    ex = np.array([1.0, 0.0, 0.0])
    targets = np.array([g[0] + 0.010 * ex, g[1] + 0.020 * ex, g[2] + 0.005 * ex])
    blocks = [
        np.array([g[0] + 0.05 * ex, [0.0, 0.0, 0.0]]),  # target row 1 (replaced by the target centre)
        np.array([g[1] + 0.019 * ex * -1, g[1] + 0.020 * ex]),  # another block nearer than the target
        np.array([g[2] + 0.005 * ex]),
    ]
    r = reach_samples(g, targets, blocks, [1, 1, 0], radius)
    np.testing.assert_allclose(r.distance_m, [0.010, 0.020, 0.005], atol=1e-12)
    assert r.success.tolist() == [True, False, True]
    assert r.wrong_object.tolist() == [False, True, False]
    m = reach_metrics(r, same_class_counts=[1, 2, 1], radius_m=radius)
    assert m["success_rate"] == pytest.approx(2 / 3) and m["wrong_object_rate"] == pytest.approx(1 / 3)
    assert m["mean_distance_m"] == pytest.approx(0.035 / 3)
    assert m["by_same_class_blocks"][1] == {
        "samples": 2,
        "success_rate": 1.0,
        "wrong_object_rate": 0.0,
        "mean_distance_m": pytest.approx(0.0075),
    }
    assert m["by_same_class_blocks"][2]["wrong_object_rate"] == 1.0
    with pytest.raises(ValueError):
        reach_samples(g[:1], targets[:1], [np.zeros((1, 3))], [3], radius)


def test_wrong_object_kinds_name_the_block_the_arm_went_to():
    sq = BOARD.square_size
    # per sample: block centres (board frame) and cells; the grasp lands on one block
    cells = [
        np.array([[2, 3, 0], [2, 3, 1], [5, 5, 0]]),  # target on top (row 1); the arm goes to the one below it
        np.array([[1, 1, 0], [6, 6, 0], [4, 4, 0]]),  # target row 0; the arm goes to row 1, of its class
        np.array([[1, 1, 0], [6, 6, 0]]),  # target row 0; the arm goes to row 1, another class
        np.array([[1, 1, 0], [6, 6, 0]]),  # the arm goes to the target
    ]
    classes = [["cube_red", "cube_red", "cube_blue"]] * 2 + [["cube_red", "cube_blue"]] * 2
    target = [1, 0, 0, 0]
    centres = [BOARD.cell_centre(c[:, 0], c[:, 1], c[:, 2]) for c in cells]
    went_to = [0, 1, 1, 0]
    grasp = np.stack([centres[i][k] + [0.001, 0.0, 0.0] for i, k in enumerate(went_to)])
    targets = np.stack([centres[i][t] for i, t in enumerate(target)])
    r = reach_samples(grasp, targets, centres, target, sq / 2)
    assert r.nearest_index.tolist() == went_to
    kinds = wrong_object_kinds(r, cells, classes, target)
    assert kinds.tolist() == ["same_stack", "same_class", "other_class", ""]
    rates = wrong_object_rates(kinds)
    assert rates == {"same_stack": 0.25, "same_class": 0.25, "other_class": 0.25}
    assert sum(rates.values()) == pytest.approx(float(r.wrong_object.mean()))
    with pytest.raises(ValueError, match="one entry per sample"):
        wrong_object_kinds(r, cells[:3], classes, target)


def test_cell_grid_orientation():
    g = cell_grid({(7, 0): 1.0, (0, 7): 2.0, (3, 3): None})
    assert g[0, 7] == 1.0 and g[7, 0] == 2.0 and np.isnan(g[3, 3])
