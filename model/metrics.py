"""Evaluation metrics: PASCAL VOC detection mAP (overall, per class, per grid cell), the location
bias correlation, visuomotor errors and simulated reach success.

Detection follows the PASCAL VOC protocol (Everingham et al. 2010) as keras-retinanet's evaluation,
which the paper's implementation used: per class, detections in decreasing score order are matched
to the not yet matched ground-truth box of the same class with the largest IoU; IoU >= threshold
is a true positive, anything else (a miss, a duplicate, a wrong class) a false positive. AP is the
area under the precision envelope over all recall points (all-point interpolation); mAP is the
mean over the classes with at least one ground-truth box.

Everything here works on numpy arrays; no model, no files.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torchvision.ops import box_iou as _tv_box_iou

NO_CELL = (-1, -1)


# ----------------------------------------------------------------------------- detection


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix [len(a), len(b)] of x1y1x2y2 boxes (continuous pixel coordinates)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    return _tv_box_iou(torch.from_numpy(a), torch.from_numpy(b)).numpy()


def voc_ap(recall: np.ndarray, precision: np.ndarray) -> float:
    """Average precision with all-point interpolation (VOC 2010+): the area under the
    monotone (non-increasing) envelope of the precision-recall curve."""
    mrec = np.concatenate([[0.0], np.asarray(recall, float), [1.0]])
    mpre = np.concatenate([[0.0], np.asarray(precision, float), [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    i = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[i + 1] - mrec[i]) * mpre[i + 1]))


@dataclass
class ImageMatch:
    """Per detection of one image: true positive?, its class, score, and the grid cell it is
    attributed to (the matched box's cell; for a false positive the cell of the ground-truth box
    of any class it overlaps most; NO_CELL when it overlaps none)."""

    tp: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    cells: np.ndarray  # [N, 2] int


def match_image(
    det_boxes: np.ndarray,
    det_scores: np.ndarray,
    det_labels: np.ndarray,
    gt_boxes: np.ndarray,
    gt_labels: np.ndarray,
    gt_cells: np.ndarray | None = None,
    iou_threshold: float = 0.5,
) -> ImageMatch:
    """VOC matching of one image's detections to its ground truth (see the module docstring)."""
    det_boxes = np.asarray(det_boxes, float).reshape(-1, 4)
    det_scores = np.asarray(det_scores, float).reshape(-1)
    det_labels = np.asarray(det_labels, np.int64).reshape(-1)
    gt_boxes = np.asarray(gt_boxes, float).reshape(-1, 4)
    gt_labels = np.asarray(gt_labels, np.int64).reshape(-1)
    if not len(det_boxes) == len(det_scores) == len(det_labels):
        raise ValueError(f"detections: {len(det_boxes)} boxes, {len(det_scores)} scores, {len(det_labels)} labels")
    if len(gt_boxes) != len(gt_labels):
        raise ValueError(f"ground truth: {len(gt_boxes)} boxes, {len(gt_labels)} labels")
    gt_cells = (
        np.full((len(gt_boxes), 2), -1, np.int64) if gt_cells is None else np.asarray(gt_cells, np.int64).reshape(-1, 2)
    )
    if len(gt_cells) != len(gt_boxes):
        raise ValueError(f"ground truth: {len(gt_boxes)} boxes, {len(gt_cells)} cells")
    n = len(det_boxes)
    tp = np.zeros(n, bool)
    cells = np.full((n, 2), -1, np.int64)
    iou = box_iou(det_boxes, gt_boxes)
    taken = np.zeros(len(gt_boxes), bool)
    order = np.argsort(-det_scores, kind="stable")
    for d in order:
        same = np.flatnonzero(gt_labels == det_labels[d])
        if len(same):
            j = same[int(np.argmax(iou[d, same]))]
            if iou[d, j] >= iou_threshold and not taken[j]:
                taken[j] = True
                tp[d] = True
                cells[d] = gt_cells[j]
                continue
        if len(gt_boxes) and iou[d].max() > 0:
            cells[d] = gt_cells[int(np.argmax(iou[d]))]
    return ImageMatch(tp, det_labels, det_scores, cells)


@dataclass
class ClassResult:
    ap: float | None  # None: no ground-truth box of this class
    instances: int  # ground-truth boxes
    detections: int
    precision: np.ndarray = field(repr=False)
    recall: np.ndarray = field(repr=False)


def class_ap(scores: np.ndarray, tp: np.ndarray, n_gt: int) -> tuple[float | None, np.ndarray, np.ndarray]:
    """AP of one class from all its detections (scores, tp flags) and its ground-truth count."""
    order = np.argsort(-np.asarray(scores, float), kind="stable")
    tp = np.asarray(tp, bool)[order]
    ctp, cfp = np.cumsum(tp), np.cumsum(~tp)
    precision = ctp / np.maximum(ctp + cfp, 1)
    if n_gt == 0:
        return None, precision, np.zeros_like(precision, dtype=float)
    recall = ctp / n_gt
    return voc_ap(recall, precision), precision, recall


def mean_defined(values: Sequence[float | None]) -> float | None:
    """Mean of the values that are not None (None when there are none)."""
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v else None


@dataclass
class DetectionResult:
    map50: float | None  # None: no ground truth at all
    classes: list[ClassResult]
    per_cell: dict[tuple[int, int], dict[str, Any]]  # (x, y) -> map, instances, detections
    detections: int
    unattributed_detections: int  # false positives overlapping no ground-truth box
    iou_threshold: float


def evaluate_detections(
    detections: Sequence[Mapping[str, Any]],
    ground_truth: Sequence[Mapping[str, Any]],
    num_classes: int,
    iou_threshold: float = 0.5,
) -> DetectionResult:
    """VOC mAP over a dataset. detections[i]: boxes [N, 4], scores [N], labels [N];
    ground_truth[i]: boxes [M, 4], labels [M] and optionally cells [M, 2] (grid x, y) for the
    per-cell mAP (the mean over the classes with ground truth in that cell, each class's AP from
    the detections attributed to the cell; see ImageMatch)."""
    if len(detections) != len(ground_truth):
        raise ValueError(f"{len(detections)} detection sets for {len(ground_truth)} images")
    matches = []
    gt_labels, gt_cells = [], []
    for i, (d, g) in enumerate(zip(detections, ground_truth)):
        try:
            m = match_image(
                d["boxes"], d["scores"], d["labels"], g["boxes"], g["labels"], g.get("cells"), iou_threshold
            )
        except ValueError as e:
            raise ValueError(f"image {i}: {e}") from e
        labels = np.asarray(g["labels"], np.int64).reshape(-1)
        if len(labels) and (labels.min() < 0 or labels.max() >= num_classes):
            raise ValueError(f"image {i}: ground-truth label outside 0..{num_classes - 1}")
        matches.append(m)
        gt_labels.append(labels)
        cells = g.get("cells")
        gt_cells.append(
            np.full((len(labels), 2), -1, np.int64) if cells is None else np.asarray(cells, np.int64).reshape(-1, 2)
        )
    tp = np.concatenate([m.tp for m in matches]) if matches else np.zeros(0, bool)
    lab = np.concatenate([m.labels for m in matches]) if matches else np.zeros(0, np.int64)
    sc = np.concatenate([m.scores for m in matches]) if matches else np.zeros(0)
    dcell = np.concatenate([m.cells for m in matches]) if matches else np.zeros((0, 2), np.int64)
    glab = np.concatenate(gt_labels) if gt_labels else np.zeros(0, np.int64)
    gcell = np.concatenate(gt_cells) if gt_cells else np.zeros((0, 2), np.int64)

    classes = []
    for k in range(num_classes):
        sel = lab == k
        n_gt = int((glab == k).sum())
        ap, prec, rec = class_ap(sc[sel], tp[sel], n_gt)
        classes.append(ClassResult(ap, n_gt, int(sel.sum()), prec, rec))

    per_cell: dict[tuple[int, int], dict[str, Any]] = {}
    known = gcell[:, 0] >= 0
    for x, y in sorted({(int(a), int(b)) for a, b in gcell[known]}):
        in_cell_gt = known & (gcell[:, 0] == x) & (gcell[:, 1] == y)
        in_cell_det = (dcell[:, 0] == x) & (dcell[:, 1] == y)
        aps = {}
        for k in np.unique(glab[in_cell_gt]):
            sel = in_cell_det & (lab == k)
            aps[int(k)] = class_ap(sc[sel], tp[sel], int((in_cell_gt & (glab == k)).sum()))[0]
        per_cell[(x, y)] = {
            "map": mean_defined(list(aps.values())),
            "instances": int(in_cell_gt.sum()),
            "detections": int(in_cell_det.sum()),
            "ap": aps,
        }
    return DetectionResult(
        map50=mean_defined([c.ap for c in classes]),
        classes=classes,
        per_cell=per_cell,
        detections=int(len(tp)),
        unattributed_detections=int(((dcell[:, 0] < 0) & ~tp).sum()),
        iou_threshold=float(iou_threshold),
    )


# ----------------------------------------------------------------------------- location bias


@dataclass
class Correlation:
    r: float | None
    p: float | None
    n: int
    reason: str | None  # why r is undefined, when it is


def pearson(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> Correlation:
    """scipy.stats.pearsonr with the degenerate cases named instead of NaN: fewer than three
    pairs, or a constant variable (r undefined)."""
    from scipy.stats import pearsonr

    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) != len(y):
        raise ValueError(f"{len(x)} x values, {len(y)} y values")
    n = len(x)
    if n < 3:
        return Correlation(None, None, n, f"only {n} cell(s) with a defined mAP (need >= 3)")
    if np.ptp(x) == 0:
        return Correlation(None, None, n, f"the first variable is constant ({x[0]:g}) over all {n} cells")
    if np.ptp(y) == 0:
        return Correlation(None, None, n, f"the second variable is constant ({y[0]:g}) over all {n} cells")
    res = pearsonr(x, y)
    return Correlation(float(res.statistic), float(res.pvalue), n, None)


def location_bias(per_cell: Mapping[tuple[int, int], Mapping[str, Any]]) -> Correlation:
    """Pearson r between per-cell mAP and per-cell instance count (cells with a defined mAP)."""
    cells = [c for c, v in sorted(per_cell.items()) if v["map"] is not None]
    return pearson([per_cell[c]["map"] for c in cells], [per_cell[c]["instances"] for c in cells])


def cell_grid(values: Mapping[tuple[int, int], float | None], size: int = 8) -> np.ndarray:
    """[size, size] array indexed [y, x] (rows = grid y), NaN where a cell has no value."""
    g = np.full((size, size), np.nan)
    for (x, y), v in values.items():
        if v is not None and 0 <= x < size and 0 <= y < size:
            g[y, x] = v
    return g


# ----------------------------------------------------------------------------- visuomotor


def _groups(pred: np.ndarray, true: np.ndarray, keys: np.ndarray) -> dict[int, dict[str, float]]:
    out = {}
    for k in np.unique(keys):
        sel = keys == k
        out[int(k)] = {"mse": float(np.mean((pred[sel] - true[sel]) ** 2)), "samples": int(sel.sum())}
    return out


def visuomotor_metrics(
    pred_norm: np.ndarray,
    true_norm: np.ndarray,
    lower: Sequence[float] | np.ndarray,
    upper: Sequence[float] | np.ndarray,
    joint_names: Sequence[str],
    n_blocks: Sequence[int] | np.ndarray | None = None,
    variants: Sequence[int] | np.ndarray | None = None,
) -> dict[str, Any]:
    """MSE on the normalised joints (the paper's figure), per-joint MSE, per-joint absolute error
    in degrees (mean, RMS, 95th percentile; radians via the limits), MSE by number of blocks."""
    pred = np.asarray(pred_norm, float).reshape(-1, len(joint_names))
    true = np.asarray(true_norm, float).reshape(-1, len(joint_names))
    if pred.shape != true.shape or len(pred) == 0:
        raise ValueError(f"predictions {pred.shape} and labels {true.shape}: need equal, non-empty [N, 6]")
    span = np.asarray(upper, float) - np.asarray(lower, float)
    err_deg = np.degrees(np.abs(pred - true) * span)
    out: dict[str, Any] = {
        "mse": float(np.mean((pred - true) ** 2)),
        "samples": int(len(pred)),
        "mse_per_joint": {n: float(v) for n, v in zip(joint_names, np.mean((pred - true) ** 2, axis=0))},
        "mae_deg": {n: float(v) for n, v in zip(joint_names, err_deg.mean(axis=0))},
        "rmse_deg": {n: float(v) for n, v in zip(joint_names, np.sqrt(np.mean(err_deg**2, axis=0)))},
        "p95_deg": {n: float(v) for n, v in zip(joint_names, np.percentile(err_deg, 95, axis=0))},
        "mae_deg_mean": float(err_deg.mean()),
    }
    if n_blocks is not None:
        out["mse_by_blocks"] = _groups(pred, true, np.asarray(n_blocks))
    if variants is not None:
        out["mse_by_variant"] = _groups(pred, true, np.asarray(variants))
    return out


def mse(pred_norm: np.ndarray, true_norm: np.ndarray) -> float:
    """Mean squared error over samples and joints."""
    pred, true = np.asarray(pred_norm, float), np.asarray(true_norm, float)
    if pred.shape != true.shape:
        pred = np.broadcast_to(pred, true.shape)
    return float(np.mean((pred - true) ** 2))


def derangement(n: int, rng: np.random.Generator) -> np.ndarray:
    """A permutation without fixed points (Sattolo's algorithm: a uniformly random n-cycle)."""
    if n < 2:
        raise ValueError(f"no derangement of {n} item(s)")
    p = np.arange(n)
    for i in range(n - 1, 0, -1):
        j = int(rng.integers(0, i))
        p[i], p[j] = p[j], p[i]
    return p


# ----------------------------------------------------------------------------- reach


@dataclass
class ReachSample:
    distance_m: np.ndarray  # grasp site to the target block centre
    success: np.ndarray  # distance within the radius
    wrong_object: np.ndarray  # the block nearest the grasp site is not the target
    nearest_distance_m: np.ndarray
    nearest_index: np.ndarray  # row of the block nearest the grasp site in its sample's blocks


def reach_samples(
    grasp: np.ndarray, target: np.ndarray, blocks: Sequence[np.ndarray], target_index: Sequence[int], radius_m: float
) -> ReachSample:
    """Per sample: grasp-site position [N, 3] and target centre [N, 3] (board frame, metres);
    blocks[i]: centres [n_i, 3] of every block of sample i's scene, target_index[i] the target's
    row in it."""
    grasp, target = np.asarray(grasp, float).reshape(-1, 3), np.asarray(target, float).reshape(-1, 3)
    if len(grasp) != len(target) or len(blocks) != len(grasp) or len(target_index) != len(grasp):
        raise ValueError("grasp, target, blocks and target_index need one entry per sample")
    dist = np.linalg.norm(grasp - target, axis=1)
    wrong = np.zeros(len(grasp), bool)
    nearest = np.zeros(len(grasp))
    nearest_index = np.zeros(len(grasp), int)
    for i, (g, b, t) in enumerate(zip(grasp, blocks, target_index)):
        b = np.asarray(b, float).reshape(-1, 3)
        if not 0 <= t < len(b):
            raise ValueError(f"sample {i}: target index {t} outside its {len(b)} blocks")
        # The target's own centre may differ from its cell centre (noisy targets): use `target`.
        b = b.copy()
        b[t] = target[i]
        d = np.linalg.norm(b - g, axis=1)
        k = int(np.argmin(d))
        wrong[i] = k != t
        nearest[i] = d[k]
        nearest_index[i] = k
    return ReachSample(dist, dist <= radius_m, wrong, nearest, nearest_index)


WRONG_OBJECT_KINDS = ("same_stack", "same_class", "other_class")


def wrong_object_kinds(
    r: ReachSample, cells: Sequence[np.ndarray], classes: Sequence[Sequence[str]], target_index: Sequence[int]
) -> np.ndarray:
    """Per sample, which block the arm went to instead of the target ('' where it is the target):
    same_stack: a block on the target's square (above or below it: the level is wrong);
    same_class: one elsewhere of the target's class (the sentence's relation is misread);
    other_class: one elsewhere of another class. cells[i]: sample i's block cells [n_i, 3]
    (x, y, level); classes[i] their class names, in the rows of reach_samples' blocks."""
    if not len(cells) == len(classes) == len(target_index) == len(r.wrong_object):
        raise ValueError("cells, classes and target_index need one entry per sample")
    kinds = np.full(len(r.wrong_object), "", dtype=object)
    for i in map(int, np.flatnonzero(r.wrong_object)):
        c, t, k = np.asarray(cells[i]).reshape(-1, 3), int(target_index[i]), int(r.nearest_index[i])
        if len(c) != len(classes[i]) or not 0 <= k < len(c):
            raise ValueError(f"sample {i}: {len(c)} cells, {len(classes[i])} classes, nearest block {k}")
        if tuple(c[k, :2]) == tuple(c[t, :2]):
            kinds[i] = "same_stack"
        elif classes[i][k] == classes[i][t]:
            kinds[i] = "same_class"
        else:
            kinds[i] = "other_class"
    return kinds


def wrong_object_rates(kinds: np.ndarray) -> dict[str, float]:
    """The share of all samples of each kind of wrong_object_kinds (they sum to the wrong-object rate)."""
    if len(kinds) == 0:
        raise ValueError("no samples")
    return {k: float(np.mean(kinds == k)) for k in WRONG_OBJECT_KINDS}


def reach_metrics(
    r: ReachSample, same_class_counts: Sequence[int] | np.ndarray | None = None, radius_m: float | None = None
) -> dict[str, Any]:
    """Success rate, wrong-object rate, distances; optionally grouped by the number of blocks of
    the target's class in the scene (1 = the class alone identifies the target)."""

    def summary(sel: np.ndarray) -> dict[str, Any]:
        return {
            "samples": int(sel.sum()),
            "success_rate": float(r.success[sel].mean()),
            "wrong_object_rate": float(r.wrong_object[sel].mean()),
            "mean_distance_m": float(r.distance_m[sel].mean()),
        }

    if len(r.distance_m) == 0:
        raise ValueError("no samples")
    out = summary(np.ones(len(r.distance_m), bool))
    out["median_distance_m"] = float(np.median(r.distance_m))
    if radius_m is not None:
        out["radius_m"] = float(radius_m)
    if same_class_counts is not None:
        counts = np.asarray(same_class_counts)
        out["by_same_class_blocks"] = {int(k): summary(counts == k) for k in np.unique(counts)}
    return out


def finite_or_none(v: Any) -> Any:
    """JSON-safe: NaN/inf -> None, numpy scalars -> Python."""
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(float(v)) else None
    if isinstance(v, np.integer):
        return int(v)
    return v
