"""The metrics of one split (detection, visuomotor, reach, controls, bias) and their tables."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from core.board import Board
from evaluation.inference import Inference
from model.metrics import (
    DetectionResult,
    cell_grid,
    evaluate_detections,
    finite_or_none,
    location_bias,
    mse,
    reach_metrics,
    reach_samples,
    visuomotor_metrics,
    wrong_object_kinds,
    wrong_object_rates,
)


@dataclass
class Results:
    """Everything the report needs."""

    metrics: dict[str, Any]
    tables: dict[str, pd.DataFrame]
    detection: DetectionResult
    class_names: tuple[str, ...]
    joint_names: tuple[str, ...]
    errors_deg: np.ndarray  # [N, 6] absolute joint errors
    distances_m: np.ndarray  # [N] grasp site to target
    radius_m: float
    distribution: np.ndarray  # [8, 8] visible instances train + val, [y, x]
    examples: list[dict[str, Any]] = field(default_factory=list)


def compute_results(
    inf: Inference,
    meta: pd.DataFrame,
    cells: list[np.ndarray],
    class_names: Sequence[str],
    joint_names: Sequence[str],
    lower: np.ndarray,
    upper: np.ndarray,
    train_joints_mean: np.ndarray,
    board: Board,
    fk_board: Any,
    targets_board: np.ndarray,
    shuffled_sentences: Sequence[str],
    radius_blocks: float,
    distribution_counts: Mapping[tuple[int, int], int],
    iou_threshold: float = 0.5,
    context: Mapping[str, Any] | None = None,
) -> Results:
    """Metrics and tables from one inference pass and the validation metadata (same row order).
    `fk_board(q_rad [N, 6]) -> [N, 3]` is the robot's forward kinematics in the board frame."""
    n = len(meta)
    gts = ground_truth_cells(inf, meta, cells)
    det = evaluate_detections(inf.detections, gts, len(class_names), iou_threshold)
    bias = location_bias(det.per_cell)

    true = np.stack(meta["joints_norm"].map(np.asarray)).astype(float)
    n_blocks = meta["block_ids"].map(len).to_numpy()
    vm = visuomotor_metrics(inf.joints, true, lower, upper, joint_names, n_blocks, meta["variant"].to_numpy())
    constant = mse(np.asarray(train_joints_mean, float)[None], true)
    shuffled = mse(inf.joints_shuffled, true)
    sentences = meta["sentence"].tolist()
    identical = float(np.mean([a == b for a, b in zip(sentences, shuffled_sentences)]))

    radius = radius_blocks * board.block_size
    q_pred = lower + inf.joints * (upper - lower)
    grasp = np.asarray(fk_board(q_pred)).reshape(-1, 3)
    centres = [board.cell_centre(c[:, 0], c[:, 1], c[:, 2]) for c in cells]
    tindex = [list(b).index(t) for b, t in zip(meta["block_ids"], meta["target_block_id"])]
    same_class = np.array([sum(c == t for c in cl) for cl, t in zip(meta["classes"], meta["target_class"])])
    rs = reach_samples(grasp, targets_board, centres, tindex, radius)
    reach = reach_metrics(rs, same_class, radius)
    wrong_kinds = wrong_object_kinds(rs, cells, list(meta["classes"]), tindex)
    reach["wrong_object_kinds"] = wrong_object_rates(wrong_kinds)
    q_true = np.stack(meta["joints"].map(np.asarray)).astype(float)
    oracle = reach_samples(np.asarray(fk_board(q_true)).reshape(-1, 3), targets_board, centres, tindex, radius)
    reach["oracle_mean_distance_m"] = float(oracle.distance_m.mean())
    reach["oracle_success_rate"] = float(oracle.success.mean())

    detection: dict[str, Any] = {
        "map50": det.map50,
        "iou_threshold": det.iou_threshold,
        "detections": det.detections,
        "unattributed_detections": det.unattributed_detections,
        "instances": int(sum(c.instances for c in det.classes)),
        "per_class": {
            name: {"ap": c.ap, "instances": c.instances, "detections": c.detections}
            for name, c in zip(class_names, det.classes)
        },
    }
    if det.map50 is None:
        detection["note"] = "no ground-truth boxes in the validation set: mAP undefined"
    defined = {k: v for k, v in det.per_cell.items() if v["map"] is not None}
    lowest = min(defined, key=lambda k: defined[k]["map"]) if defined else None
    bias_m = {
        "pearson_r": bias.r,
        "pearson_p": bias.p,
        "cells": bias.n,
        "lowest_map_cell": None if lowest is None else list(lowest),
        "lowest_map": None if lowest is None else defined[lowest]["map"],
    }
    if bias.reason:
        bias_m["note"] = f"Pearson r undefined: {bias.reason}"
    metrics = {
        "samples": n,
        "detection": detection,
        "bias": bias_m,
        "visuomotor": vm,
        "controls": {
            "constant_mse": constant,
            "shuffled_sentence_mse": shuffled,
            "shuffled_identical_fraction": identical,
            "model_mse": vm["mse"],
        },
        "reach": reach,
    }
    if context:
        metrics["context"] = dict(context)

    # Tables (CSV) for DVC plots and the report.
    from evaluation.paper import PAPER_CLASS_AP

    per_class = pd.DataFrame(
        [
            {
                "class": name,
                "instances": c.instances,
                "detections": c.detections,
                "ap": c.ap,
                "paper_instances": PAPER_CLASS_AP.get(name, (None, None))[0],
                "paper_ap": PAPER_CLASS_AP.get(name, (None, None))[1],
            }
            for name, c in zip(class_names, det.classes)
        ]
    )
    total = max(1, sum(distribution_counts.values()))
    peak = max([1, *distribution_counts.values()])
    per_cell = pd.DataFrame(
        [
            {
                "x": x,
                "y": y,
                "paper_cell": f"({x + 1},{y + 1})",
                "instances": det.per_cell.get((x, y), {}).get("instances", 0),
                "detections": det.per_cell.get((x, y), {}).get("detections", 0),
                "map": det.per_cell.get((x, y), {}).get("map"),
                "all_instances": int(distribution_counts.get((x, y), 0)),
                "all_instances_norm_max": distribution_counts.get((x, y), 0) / peak,
                "all_instances_fraction": distribution_counts.get((x, y), 0) / total,
            }
            for y in range(board.squares)
            for x in range(board.squares)
        ]
    )
    per_joint = pd.DataFrame(
        [
            {
                "joint": j,
                "mse_norm": vm["mse_per_joint"][j],
                "mae_deg": vm["mae_deg"][j],
                "rmse_deg": vm["rmse_deg"][j],
                "p95_deg": vm["p95_deg"][j],
            }
            for j in joint_names
        ]
    )
    sq = ((inf.joints - true) ** 2).mean(1)
    sq_s = ((inf.joints_shuffled - true) ** 2).mean(1)
    sq_c = ((np.asarray(train_joints_mean)[None] - true) ** 2).mean(1)
    by_blocks = pd.DataFrame(
        [
            {
                "n_blocks": int(k),
                "samples": int((n_blocks == k).sum()),
                "mse": float(sq[n_blocks == k].mean()),
                "shuffled_mse": float(sq_s[n_blocks == k].mean()),
                "constant_mse": float(sq_c[n_blocks == k].mean()),
            }
            for k in np.unique(n_blocks)
        ]
    )
    by_same = pd.DataFrame([{"same_class_blocks": k, **v} for k, v in reach["by_same_class_blocks"].items()])
    preds = pd.DataFrame(
        {
            "sample_id": meta["sample_id"],
            "background_id": meta["background_id"],
            "variant": meta["variant"],
            "n_blocks": n_blocks,
            "same_class_blocks": same_class,
            "sentence": sentences,
            "shuffled_sentence": list(shuffled_sentences),
            "sq_error": sq,
            "sq_error_shuffled": sq_s,
            "distance_m": rs.distance_m,
            "success": rs.success,
            "wrong_object": rs.wrong_object,
            "wrong_object_kind": wrong_kinds,
            "detections": [len(d["boxes"]) for d in inf.detections],
            **{f"pred_{j}": inf.joints[:, k] for k, j in enumerate(joint_names)},
            **{f"true_{j}": true[:, k] for k, j in enumerate(joint_names)},
        }
    )
    tables = {
        "per_class": per_class,
        "per_cell": per_cell,
        "per_joint": per_joint,
        "mse_by_blocks": by_blocks,
        "reach_by_same_class": by_same,
        "predictions": preds,
    }
    err_deg = np.degrees(np.abs(inf.joints - true) * (upper - lower))
    dist = cell_grid({k: float(v) for k, v in distribution_counts.items()}, board.squares)
    res = Results(
        metrics,
        tables,
        det,
        tuple(class_names),
        tuple(joint_names),
        err_deg,
        rs.distance_m,
        radius,
        np.nan_to_num(dist, nan=0.0),
    )
    res.examples = [{"index": i, "grasp_board": grasp[i], "target_board": targets_board[i]} for i in sorted(inf.images)]
    return res


def ground_truth_cells(inf: Inference, meta: pd.DataFrame, cells: list[np.ndarray]) -> list[dict[str, np.ndarray]]:
    """The ground truth of each sample with the grid cell (x, y) of each visible box."""
    gts = []
    for i, g in enumerate(inf.ground_truth):
        c = cells[i][np.asarray(meta["present"].iloc[i], bool)][:, :2]
        if len(c) != len(g["boxes"]):
            raise RuntimeError(
                f"sample {meta['sample_id'].iloc[i]!r}: {len(g['boxes'])} boxes but "
                f"{len(c)} visible blocks in the shard row"
            )
        gts.append({**g, "cells": c})
    return gts


def per_background(
    split: str,
    inf: Inference,
    res: Results,
    meta: pd.DataFrame,
    cells: list[np.ndarray],
    train_mean: np.ndarray,
    n_classes: int,
    iou_threshold: float,
) -> pd.DataFrame:
    """Per background of one split: samples, MSE of the model, the constant and the shuffled
    sentences, mAP@0.5, reach success and wrong-object rates."""
    preds = res.tables["predictions"]
    true = np.stack(meta["joints_norm"].map(np.asarray)).astype(float)
    sq_c = ((np.asarray(train_mean)[None] - true) ** 2).mean(1)
    gts = ground_truth_cells(inf, meta, cells)
    rows = []
    for bg in sorted(meta["background_id"].unique()):
        idx = np.flatnonzero(meta["background_id"].to_numpy() == bg)
        det = evaluate_detections([inf.detections[i] for i in idx], [gts[i] for i in idx], n_classes, iou_threshold)
        p = preds.iloc[idx]
        rows.append(
            {
                "split": split,
                "background_id": bg,
                "samples": len(idx),
                "mse": float(p["sq_error"].mean()),
                "constant_mse": float(sq_c[idx].mean()),
                "shuffled_mse": float(p["sq_error_shuffled"].mean()),
                "map50": det.map50,
                "reach_success": float(p["success"].mean()),
                "wrong_object": float(p["wrong_object"].mean()),
            }
        )
    return pd.DataFrame(rows)


def background_summaries(table: pd.DataFrame) -> dict[str, dict[str, Any]]:
    """per_background's rows of one split as metrics.json's {bg: {samples, mse, constant_mse,
    shuffled_sentence_mse, map50, reach_success_rate, wrong_object_rate}}."""
    return {
        str(r.background_id): {
            "samples": int(r.samples),
            "mse": float(r.mse),
            "constant_mse": float(r.constant_mse),
            "shuffled_sentence_mse": float(r.shuffled_mse),
            "map50": None if r.map50 is None or pd.isna(r.map50) else float(r.map50),
            "reach_success_rate": float(r.reach_success),
            "wrong_object_rate": float(r.wrong_object),
        }
        for r in table.itertuples(index=False)
    }


def split_summary(res: Results) -> dict[str, Any]:
    """The headline figures of one evaluated split."""
    m = res.metrics
    return {
        "samples": m["samples"],
        "map50": m["detection"]["map50"],
        "mse": m["visuomotor"]["mse"],
        "constant_mse": m["controls"]["constant_mse"],
        "shuffled_sentence_mse": m["controls"]["shuffled_sentence_mse"],
        "reach_success_rate": m["reach"]["success_rate"],
        "wrong_object_rate": m["reach"]["wrong_object_rate"],
        "wrong_object_kinds": m["reach"]["wrong_object_kinds"],
    }


def distribution_counts(
    metas: Sequence[pd.DataFrame], cells_per_split: Sequence[list[np.ndarray]]
) -> dict[tuple[int, int], int]:
    """Visible block instances per grid cell (x, y) over the given splits (the paper's block
    distribution: training and validation together)."""
    out: dict[tuple[int, int], int] = {}
    for meta, cells in zip(metas, cells_per_split):
        for p, c in zip(meta["present"], cells):
            for x, y, _ in c[np.asarray(p, bool)]:
                out[(int(x), int(y))] = out.get((int(x), int(y)), 0) + 1
    return out


def json_safe(obj: Any) -> Any:
    """Nested dicts/lists with NaN -> None, numpy -> Python, dict keys -> str."""
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [json_safe(v) for v in obj.tolist()]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    return finite_or_none(obj)


def run_context(model: Any, target_mode: str, device: Any, train_samples: int) -> dict[str, Any]:
    """metrics.json's `context`: the checkpoint, its network and losses, the labels' IK target, the
    device, the training samples behind the constant control."""
    config = model.config
    return {
        "checkpoint_step": int(model.step),
        "backbone": config.backbone,
        "input_size": list(config.input_size),
        "fusion": config.visuomotor.fusion,
        "loss_weights": {"reg": config.loss.reg, "cls": config.loss.cls, "vis": config.loss.vis},
        "ik_target": target_mode,
        "device": str(device),
        "train_samples": int(train_samples),
    }


def headline(metrics: Mapping[str, Any]) -> str:
    """The stage's closing figures in one line (metrics.json's content)."""
    detection, controls, reach = metrics["detection"], metrics["controls"], metrics["reach"]
    return (
        f"mAP@0.5 {_four_digits(detection['map50'])}; MSE {metrics['visuomotor']['mse']:.5f} "
        f"(constant {controls['constant_mse']:.5f}, shuffled sentence {controls['shuffled_sentence_mse']:.5f}); "
        f"reach success {reach['success_rate']:.3f}, wrong object {reach['wrong_object_rate']:.3f}, "
        f"mean distance {reach['mean_distance_m']:.4f} m; Pearson r {_four_digits(metrics['bias']['pearson_r'])}"
    )


def _four_digits(value: float | None) -> str:
    return "undefined" if value is None else f"{value:.4f}"
