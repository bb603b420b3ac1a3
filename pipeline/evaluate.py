"""Stage `evaluate`: the trained model on the validation shards -> reports/.

    python -m pipeline.evaluate

Reads models/model.pt, data/shards (val; the train split's joints for the constant control),
data/etr/layouts.parquet (grid cell of every block), data/calibration/<id>.json (to draw the
predicted grasp point on the example images) and, with `ik.target: actual`, data/ik/actual.parquet
(the noisy target centres). Writes reports/metrics.json, reports/evaluate/*.csv,
reports/evaluate/figures/*.png and reports/index.html (pipeline/report.py).

One pass over the validation set gives detections, joints, and the joints for the shuffled
sentences (the backbone's features are reused for the second sentence; see run_inference).
Then: VOC mAP (overall, per class, per grid cell) and the location-bias correlation; MSE on the
normalised joints, per-joint errors, MSE by number of blocks; the constant-predictor and
shuffled-sentence controls; FK of the predicted angles (MuJoCo) for the simulated reach.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from tqdm import tqdm

from model import metrics as M
from pipeline.board import Board
from pipeline.common import stage_main, InputError, quote, Stopwatch, get_logger, rng_for, write_json
from pipeline.params.reader import ParamsError
from pipeline.params import backgrounds as backgrounds_params, evaluate as evaluate_params, ik as ik_params, load_params

STAGE = "evaluate"
META_COLUMNS = ("sample_id", "layout_id", "background_id", "variant", "sentence", "classes", "block_ids",
                "present", "target_block_id", "target_class", "target_cell", "joints", "joints_norm")


@dataclass(frozen=True)
class EvalParams:
    """params.yaml `evaluate`."""

    batch_size: int
    workers: int
    device: str
    iou_threshold: float
    score_threshold: float
    max_detections: int
    reach_radius: float  # success radius, in block edges
    examples: int
    example_score: float
    max_samples: int  # validation samples evaluated: the first N of the val split (a seeded order); 0 = all
    train_samples: int  # training samples evaluated beside them (fitting vs generalising); 0 = none

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> "EvalParams":
        """From `evaluate` (checked by pipeline.params.evaluate; every key required)."""
        p = cls(**{k: params["evaluate"][k] for k in cls.__dataclass_fields__})
        if p.device not in ("auto", "cpu") and not p.device.startswith("cuda"):
            raise ParamsError("evaluate.device", f"{quote(p.device)}: expected auto, cpu or cuda[:N]")
        return p


# ----------------------------------------------------------------------------- inputs


def read_split_meta(shard_dir: Path, split: str, columns: Sequence[str] = META_COLUMNS) -> pd.DataFrame:
    """Every column but the images of a split, in the loader's unshuffled order (file name, row)."""
    from model.data import shard_files

    frames = []
    for f in shard_files(shard_dir, split):
        try:
            frames.append(pq.read_table(f, columns=list(columns)).to_pandas())
        except (pa.ArrowException, OSError, KeyError) as e:
            raise InputError(f, "columns", f"cannot read {list(columns)}: {e}") from e
    if not frames:
        raise InputError(shard_dir / split, "files", "no part-*.parquet files")
    return pd.concat(frames, ignore_index=True)


def read_layout_cells(path: Path) -> dict[tuple[int, int], tuple[int, int, int]]:
    """layouts.parquet as {(layout_id, block_id): (x, y, z)}."""
    if not path.exists():
        raise InputError(path, "file", "missing (has the etr stage run?)")
    try:
        df = pd.read_parquet(path, columns=["layout_id", "block_id", "x", "y", "z"])
    except (pa.ArrowException, OSError, KeyError, ValueError) as e:
        raise InputError(path, "columns", f"cannot read layout_id, block_id, x, y, z: {e}") from e
    return {(int(r.layout_id), int(r.block_id)): (int(r.x), int(r.y), int(r.z)) for r in df.itertuples(index=False)}


def block_cells(meta: pd.DataFrame, cells: Mapping[tuple[int, int], tuple[int, int, int]],
                source: str | Path) -> list[np.ndarray]:
    """Per sample: (x, y, z) of every block of its layout, in the shard's block order."""
    out = []
    for sid, lid, bids in meta[["sample_id", "layout_id", "block_ids"]].itertuples(index=False):
        try:
            out.append(np.array([cells[(int(lid), int(b))] for b in bids], np.int64).reshape(-1, 3))
        except KeyError as e:
            raise InputError(source, f"layout {lid} block {e.args[0][1]}",
                             f"not in layouts.parquet (sample {sid!r}); shards and etr from different runs?") from e
    return out


def actual_targets(path: Path, sample_ids: Sequence[str]) -> dict[str, np.ndarray]:
    """data/ik/actual.parquet: step D's board-frame target (the noisy block centre) per sample."""
    if not path.exists():
        raise InputError(path, "file", "missing: ik.target is actual but the ik stage wrote no per-sample labels")
    df = pd.read_parquet(path, columns=["sample_id", "step", "target_board"])
    df = df[df["step"] == "D"]
    out = {str(s): np.asarray(t, float) for s, t in zip(df["sample_id"], df["target_board"])}
    missing = [s for s in sample_ids if s not in out]
    if missing:
        raise InputError(path, f"sample {missing[0]!r}", f"no step-D target ({len(missing)} validation samples missing)")
    return out


def check_sentences(sentences: Sequence[str], sample_ids: Sequence[str], max_tokens: int, source: Path) -> None:
    """A validation sentence longer than the model's max_tokens cannot be encoded: say which."""
    from model.vocab import Tokenizer

    for sid, s in zip(sample_ids, sentences):
        n = len(Tokenizer.split(s))
        if n == 0 or n > max_tokens:
            raise InputError(source, f"sample {sid!r} sentence", f"{n} words; the model takes 1..{max_tokens}")


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


# ----------------------------------------------------------------------------- inference


@dataclass
class Inference:
    sample_ids: list[str]
    detections: list[dict[str, np.ndarray]]
    ground_truth: list[dict[str, np.ndarray]]
    joints: np.ndarray           # [N, 6] normalised predictions
    joints_shuffled: np.ndarray  # [N, 6] with every sentence replaced (see shuffled_sentences)
    images: dict[int, np.ndarray] = field(default_factory=dict)  # index -> RGB uint8 at the input size


def run_inference(model: Any, dataset: Any, collate: Any, shuffled_sentences: Sequence[str],
                  meta_ids: Sequence[str], ep: EvalParams, device: torch.device,
                  keep_images: set[int] = frozenset(), progress: bool = True) -> Inference:
    """One pass over the dataset: the model's detections and joints, plus the joints for the
    shuffled sentences from the same image features (the model's alt_tokens, so the image is
    processed once). Rows must arrive in meta_ids order (checked)."""
    from torch.utils.data import DataLoader

    from model.checkpoint import encode

    loader = DataLoader(dataset, batch_size=ep.batch_size, num_workers=ep.workers, collate_fn=collate)
    ids, dets, gts, joints, shuffled = [], [], [], [], []
    images: dict[int, np.ndarray] = {}
    i0 = 0
    with torch.inference_mode():
        for batch in tqdm(loader, desc=f"evaluate: {dataset.split}", unit="batch", disable=not progress):
            b = len(batch["sample_id"])
            if list(batch["sample_id"]) != list(meta_ids[i0:i0 + b]):
                raise RuntimeError(f"loader order differs from the shards' at row {i0}: "
                                   f"{batch['sample_id'][:2]} vs {list(meta_ids[i0:i0 + 2])}")
            x = batch["image"].to(device)
            tok, mask = encode(model.tokenizer, list(shuffled_sentences[i0:i0 + b]))
            camera = batch["camera"].to(device) if "camera" in batch else None
            out, jp, js = model(list(x), batch["tokens"].to(device), batch["token_mask"].to(device), camera=camera,
                                alt_tokens=tok.to(device), alt_mask=mask.to(device))
            for k, d in enumerate(out):
                s = d["scores"].float().cpu().numpy()
                order = np.argsort(-s, kind="stable")
                order = order[s[order] >= ep.score_threshold][: ep.max_detections]
                dets.append({"boxes": d["boxes"].float().cpu().numpy()[order], "scores": s[order],
                             "labels": d["labels"].cpu().numpy()[order]})
                gts.append({"boxes": batch["boxes"][k].numpy(), "labels": batch["labels"][k].numpy()})
                if i0 + k in keep_images:
                    images[i0 + k] = (batch["image"][k].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            joints.append(jp.float().cpu().numpy())
            shuffled.append(js.float().cpu().numpy())
            ids += list(batch["sample_id"])
            i0 += b
    if i0 != len(meta_ids):
        raise RuntimeError(f"the loader gave {i0} samples, the shards hold {len(meta_ids)}")
    return Inference(ids, dets, gts, np.concatenate(joints), np.concatenate(shuffled), images)


# ----------------------------------------------------------------------------- metrics


@dataclass
class Results:
    """Everything the report needs."""

    metrics: dict[str, Any]
    tables: dict[str, pd.DataFrame]
    detection: M.DetectionResult
    class_names: tuple[str, ...]
    joint_names: tuple[str, ...]
    errors_deg: np.ndarray                 # [N, 6] absolute joint errors
    distances_m: np.ndarray                # [N] grasp site to target
    radius_m: float
    distribution: np.ndarray               # [8, 8] visible instances train + val, [y, x]
    examples: list[dict[str, Any]] = field(default_factory=list)


def compute_results(inf: Inference, meta: pd.DataFrame, cells: list[np.ndarray], class_names: Sequence[str],
                    joint_names: Sequence[str], lower: np.ndarray, upper: np.ndarray,
                    train_joints_mean: np.ndarray, board: Board, fk_board: Any,
                    targets_board: np.ndarray, shuffled_sentences: Sequence[str], radius_blocks: float,
                    distribution_counts: Mapping[tuple[int, int], int],
                    iou_threshold: float = 0.5, context: Mapping[str, Any] | None = None) -> Results:
    """Metrics and tables from one inference pass and the validation metadata (same row order).
    `fk_board(q_rad [N, 6]) -> [N, 3]` is the robot's forward kinematics in the board frame."""
    n = len(meta)
    gts = ground_truth_cells(inf, meta, cells)
    det = M.evaluate_detections(inf.detections, gts, len(class_names), iou_threshold)
    bias = M.location_bias(det.per_cell)

    true = np.stack(meta["joints_norm"].map(np.asarray)).astype(float)
    n_blocks = meta["block_ids"].map(len).to_numpy()
    vm = M.visuomotor_metrics(inf.joints, true, lower, upper, joint_names, n_blocks, meta["variant"].to_numpy())
    constant = M.mse(np.asarray(train_joints_mean, float)[None], true)
    shuffled = M.mse(inf.joints_shuffled, true)
    sentences = meta["sentence"].tolist()
    identical = float(np.mean([a == b for a, b in zip(sentences, shuffled_sentences)]))

    radius = radius_blocks * board.block_size
    q_pred = lower + inf.joints * (upper - lower)
    grasp = np.asarray(fk_board(q_pred)).reshape(-1, 3)
    centres = [board.cell_centre(c[:, 0], c[:, 1], c[:, 2]) for c in cells]
    tindex = [list(b).index(t) for b, t in zip(meta["block_ids"], meta["target_block_id"])]
    same_class = np.array([sum(c == t for c in cl) for cl, t in zip(meta["classes"], meta["target_class"])])
    rs = M.reach_samples(grasp, targets_board, centres, tindex, radius)
    reach = M.reach_metrics(rs, same_class, radius)
    q_true = np.stack(meta["joints"].map(np.asarray)).astype(float)
    oracle = M.reach_samples(np.asarray(fk_board(q_true)).reshape(-1, 3), targets_board, centres, tindex, radius)
    reach["oracle_mean_distance_m"] = float(oracle.distance_m.mean())
    reach["oracle_success_rate"] = float(oracle.success.mean())

    detection = {
        "map50": det.map50,
        "iou_threshold": det.iou_threshold,
        "detections": det.detections,
        "unattributed_detections": det.unattributed_detections,
        "instances": int(sum(c.instances for c in det.classes)),
        "per_class": {name: {"ap": c.ap, "instances": c.instances, "detections": c.detections}
                      for name, c in zip(class_names, det.classes)},
    }
    if det.map50 is None:
        detection["note"] = "no ground-truth boxes in the validation set: mAP undefined"
    defined = {k: v for k, v in det.per_cell.items() if v["map"] is not None}
    lowest = min(defined, key=lambda k: defined[k]["map"]) if defined else None
    bias_m = {"pearson_r": bias.r, "pearson_p": bias.p, "cells": bias.n,
              "lowest_map_cell": None if lowest is None else list(lowest),
              "lowest_map": None if lowest is None else defined[lowest]["map"]}
    if bias.reason:
        bias_m["note"] = f"Pearson r undefined: {bias.reason}"
    metrics = {
        "samples": n,
        "detection": detection,
        "bias": bias_m,
        "visuomotor": vm,
        "controls": {"constant_mse": constant, "shuffled_sentence_mse": shuffled,
                     "shuffled_identical_fraction": identical, "model_mse": vm["mse"]},
        "reach": reach,
    }
    if context:
        metrics["context"] = dict(context)

    # Tables (CSV) for DVC plots and the report.
    from pipeline.report import PAPER_CLASS_AP

    per_class = pd.DataFrame([{"class": name, "instances": c.instances, "detections": c.detections, "ap": c.ap,
                               "paper_instances": PAPER_CLASS_AP.get(name, (None, None))[0],
                               "paper_ap": PAPER_CLASS_AP.get(name, (None, None))[1]}
                              for name, c in zip(class_names, det.classes)])
    total = max(1, sum(distribution_counts.values()))
    peak = max([1, *distribution_counts.values()])
    per_cell = pd.DataFrame([{
        "x": x, "y": y, "paper_cell": f"({x + 1},{y + 1})",
        "instances": det.per_cell.get((x, y), {}).get("instances", 0),
        "detections": det.per_cell.get((x, y), {}).get("detections", 0),
        "map": det.per_cell.get((x, y), {}).get("map"),
        "all_instances": int(distribution_counts.get((x, y), 0)),
        "all_instances_norm_max": distribution_counts.get((x, y), 0) / peak,
        "all_instances_fraction": distribution_counts.get((x, y), 0) / total,
    } for y in range(board.squares) for x in range(board.squares)])
    per_joint = pd.DataFrame([{"joint": j, "mse_norm": vm["mse_per_joint"][j], "mae_deg": vm["mae_deg"][j],
                               "rmse_deg": vm["rmse_deg"][j], "p95_deg": vm["p95_deg"][j]} for j in joint_names])
    sq = ((inf.joints - true) ** 2).mean(1)
    sq_s = ((inf.joints_shuffled - true) ** 2).mean(1)
    sq_c = ((np.asarray(train_joints_mean)[None] - true) ** 2).mean(1)
    by_blocks = pd.DataFrame([{"n_blocks": int(k), "samples": int((n_blocks == k).sum()),
                               "mse": float(sq[n_blocks == k].mean()), "shuffled_mse": float(sq_s[n_blocks == k].mean()),
                               "constant_mse": float(sq_c[n_blocks == k].mean())} for k in np.unique(n_blocks)])
    by_same = pd.DataFrame([{"same_class_blocks": k, **v} for k, v in reach["by_same_class_blocks"].items()])
    preds = pd.DataFrame({
        "sample_id": meta["sample_id"], "background_id": meta["background_id"], "variant": meta["variant"],
        "n_blocks": n_blocks, "same_class_blocks": same_class, "sentence": sentences,
        "shuffled_sentence": list(shuffled_sentences), "sq_error": sq, "sq_error_shuffled": sq_s,
        "distance_m": rs.distance_m, "success": rs.success, "wrong_object": rs.wrong_object,
        "detections": [len(d["boxes"]) for d in inf.detections],
        **{f"pred_{j}": inf.joints[:, k] for k, j in enumerate(joint_names)},
        **{f"true_{j}": true[:, k] for k, j in enumerate(joint_names)},
    })
    tables = {"per_class": per_class, "per_cell": per_cell, "per_joint": per_joint, "mse_by_blocks": by_blocks,
              "reach_by_same_class": by_same, "predictions": preds}
    err_deg = np.degrees(np.abs(inf.joints - true) * (upper - lower))
    dist = M.cell_grid({k: float(v) for k, v in distribution_counts.items()}, board.squares)
    res = Results(metrics, tables, det, tuple(class_names), tuple(joint_names), err_deg, rs.distance_m, radius,
                  np.nan_to_num(dist, nan=0.0))
    res.examples = [{"index": i, "grasp_board": grasp[i], "target_board": targets_board[i]} for i in sorted(inf.images)]
    return res


def ground_truth_cells(inf: Inference, meta: pd.DataFrame, cells: list[np.ndarray]) -> list[dict[str, np.ndarray]]:
    """The ground truth of each sample with the grid cell (x, y) of each visible box."""
    gts = []
    for i, g in enumerate(inf.ground_truth):
        c = cells[i][np.asarray(meta["present"].iloc[i], bool)][:, :2]
        if len(c) != len(g["boxes"]):
            raise RuntimeError(f"sample {meta['sample_id'].iloc[i]!r}: {len(g['boxes'])} boxes but "
                               f"{len(c)} visible blocks in the shard row")
        gts.append({**g, "cells": c})
    return gts


def per_background(split: str, inf: Inference, res: Results, meta: pd.DataFrame, cells: list[np.ndarray],
                   train_mean: np.ndarray, n_classes: int, iou_threshold: float) -> pd.DataFrame:
    """Per background of one split: samples, MSE of the model, the constant and the shuffled
    sentences, mAP@0.5, reach success and wrong-object rates."""
    preds = res.tables["predictions"]
    true = np.stack(meta["joints_norm"].map(np.asarray)).astype(float)
    sq_c = ((np.asarray(train_mean)[None] - true) ** 2).mean(1)
    gts = ground_truth_cells(inf, meta, cells)
    rows = []
    for bg in sorted(meta["background_id"].unique()):
        idx = np.flatnonzero(meta["background_id"].to_numpy() == bg)
        det = M.evaluate_detections([inf.detections[i] for i in idx], [gts[i] for i in idx], n_classes, iou_threshold)
        p = preds.iloc[idx]
        rows.append({"split": split, "background_id": bg, "samples": len(idx), "mse": float(p["sq_error"].mean()),
                     "constant_mse": float(sq_c[idx].mean()), "shuffled_mse": float(p["sq_error_shuffled"].mean()),
                     "map50": det.map50, "reach_success": float(p["success"].mean()),
                     "wrong_object": float(p["wrong_object"].mean())})
    return pd.DataFrame(rows)


def split_summary(res: Results) -> dict[str, Any]:
    """The headline figures of one evaluated split."""
    m = res.metrics
    return {"samples": m["samples"], "map50": m["detection"]["map50"], "mse": m["visuomotor"]["mse"],
            "constant_mse": m["controls"]["constant_mse"], "shuffled_sentence_mse": m["controls"]["shuffled_sentence_mse"],
            "reach_success_rate": m["reach"]["success_rate"], "wrong_object_rate": m["reach"]["wrong_object_rate"]}


def distribution_counts(metas: Sequence[pd.DataFrame], cells_per_split: Sequence[list[np.ndarray]]) -> dict[tuple[int, int], int]:
    """Visible block instances per grid cell (x, y) over the given splits (the paper's block
    distribution: training and validation together)."""
    out: dict[tuple[int, int], int] = {}
    for meta, cells in zip(metas, cells_per_split):
        for p, c in zip(meta["present"], cells):
            for x, y, _ in c[np.asarray(p, bool)]:
                out[(int(x), int(y))] = out.get((int(x), int(y)), 0) + 1
    return out


def example_pictures(res: Results, inf: Inference, meta: pd.DataFrame, calib_dir: Path, input_size: Sequence[int],
                     example_score: float) -> list[dict[str, Any]]:
    """The example images with ground truth, detections, the predicted grasp point and the true
    target centre drawn (points projected with the sample's background calibration)."""
    import cv2

    from model.predict import draw, project_board_points, read_calibration

    out = []
    calibs: dict[str, dict[str, Any] | None] = {}
    for ex in res.examples:
        i = ex["index"]
        row = meta.iloc[i]
        bg = str(row["background_id"])
        if bg not in calibs:
            path = calib_dir / f"{bg}.json"
            calibs[bg] = read_calibration(path) if path.exists() else None
        c = calibs[bg]
        grasp_px = target_px = None
        if c is not None:
            grasp_px = project_board_points(c, ex["grasp_board"], input_size)
            target_px = project_board_points(c, ex["target_board"], input_size)
        d = inf.detections[i]
        gt = inf.ground_truth[i]["boxes"]
        # detections are score-sorted: the best ones above the threshold, at most 2 per block + 2
        keep = np.flatnonzero(d["scores"] >= example_score)[: 2 * len(gt) + 2]
        p = res.tables["predictions"].iloc[i]
        # small input sizes are drawn enlarged (to the paper's 990 px width) so that labels stay legible
        img = inf.images[i]
        f = max(1.0, 990.0 / img.shape[1])
        if f > 1:
            img = cv2.resize(img, (round(img.shape[1] * f), round(img.shape[0] * f)), interpolation=cv2.INTER_LINEAR)
        px = (lambda v: None if v is None else (np.asarray(v) + 0.5) * f - 0.5)  # cv2.resize's pixel mapping
        img = draw(img, d["boxes"][keep] * f, d["labels"][keep], d["scores"][keep], res.class_names,
                   gt_boxes=gt * f, grasp_px=px(grasp_px), target_px=px(target_px))
        out.append({"image": img, "sample_id": str(row["sample_id"]), "sentence": str(row["sentence"]),
                    "distance_m": float(p["distance_m"]), "success": bool(p["success"]),
                    "wrong_object": bool(p["wrong_object"]), "calibrated": c is not None,
                    "detections_shown": int(len(keep))})
    return out


# ----------------------------------------------------------------------------- stage


def run(params: Mapping[str, Any], shard_dir: Path = Path("data/shards"), models_dir: Path = Path("models"),
        etr_dir: Path = Path("data/etr"), ik_dir: Path = Path("data/ik"), calib_dir: Path = Path("data/calibration"),
        reports_dir: Path = Path("reports"), progress: bool = True) -> dict[str, Any]:
    """The whole stage on explicit folders; returns metrics.json's content."""
    from model.checkpoint import load
    from model.data import ShardDataset, collate
    from pipeline import report
    from pipeline.robot import Robot

    log = get_logger(STAGE)
    clock = Stopwatch()
    ep = EvalParams.from_params(params)
    seed = int(params["seed"])
    board = Board.from_params(params["backgrounds"]["board"])
    target_mode = str(params["ik"]["target"])
    log.info("read params.yaml: evaluate %s, seed %d, backgrounds.board, ik.target %s", ep, seed, target_mode)
    device = pick_device(ep.device)
    model = load(models_dir, device)
    cfg = model.config
    log.info("read %s: %s at %s, step %d, %d classes, vocabulary %d", models_dir, cfg.backbone,
             list(cfg.input_size), model.step, len(model.class_names), len(model.tokenizer))

    meta = read_split_meta(shard_dir, "val")
    n_all = len(meta)
    if ep.max_samples and ep.max_samples < n_all:
        meta = meta.iloc[:ep.max_samples].reset_index(drop=True)
        log.info("evaluate.max_samples %d: the first %d of the %d validation samples (the shards' seeded order; "
                 "per background %s)", ep.max_samples, len(meta), n_all,
                 meta["background_id"].value_counts().sort_index().to_dict())
    rows = range(len(meta)) if len(meta) < n_all else None
    dataset = ShardDataset(shard_dir, "val", input_size=cfg.input_size, tokenizer=model.tokenizer, shuffle=False,
                           rows=rows)
    if tuple(dataset.class_names) != tuple(model.class_names):
        raise InputError(shard_dir / "val", "class_names", f"{dataset.class_names} differ from the model's {model.class_names}")
    lower, upper = dataset.joint_lower.astype(float), dataset.joint_upper.astype(float)
    lim = model.joint_limits
    if not lim or lim.get("normalisation") != dataset.meta.get("joint_normalisation"):
        raise InputError(models_dir, "joints", f"the model was trained on joints normalised as "
                         f"{(lim or {}).get('normalisation') or 'by the joint limits (older shards)'}, the shards as "
                         f"{dataset.meta.get('joint_normalisation')!r}: retrain on these shards")
    if (list(lim["names"]) != list(dataset.joint_names) or
                not np.allclose(lim["lower"], lower, atol=1e-6) or not np.allclose(lim["upper"], upper, atol=1e-6)):
        raise InputError(models_dir, "joints", "the model was trained on joints normalised by another range than the "
                         "shards' (the training split's min/max): retrain on these shards")
    train_meta = read_split_meta(shard_dir, "train", ("layout_id", "block_ids", "present", "joints_norm", "sample_id"))
    if len(train_meta) == 0:
        raise InputError(shard_dir / "train", "files", "no training samples: the constant control needs their mean joints")
    train_mean = np.stack(train_meta["joints_norm"].map(np.asarray)).astype(float).mean(0)
    layout_path = etr_dir / "layouts.parquet"
    cells_by_block = read_layout_cells(layout_path)
    cells = block_cells(meta, cells_by_block, layout_path)
    train_cells = block_cells(train_meta, cells_by_block, layout_path)
    log.info("read %s: %d validation samples, %d training samples (mean joints, block distribution); %s: %d blocks",
             shard_dir, len(meta), len(train_meta), layout_path, len(cells_by_block))
    if len(meta) < 2:
        raise InputError(shard_dir / "val", "samples", f"{len(meta)} sample(s): the shuffled-sentence control needs >= 2")
    sentences = meta["sentence"].tolist()
    check_sentences(sentences, meta["sample_id"].tolist(), cfg.max_tokens, shard_dir / "val")
    perm = M.derangement(len(meta), rng_for(seed, STAGE, "shuffled sentences"))
    shuffled = [sentences[j] for j in perm]
    if target_mode == "actual":
        act = actual_targets(ik_dir / "actual.parquet", meta["sample_id"].tolist())
        targets = np.stack([act[s] for s in meta["sample_id"]])
        log.info("read %s: noisy target centres (ik.target actual)", ik_dir / "actual.parquet")
    else:
        tc = np.stack(meta["target_cell"].map(np.asarray))
        targets = board.cell_centre(tc[:, 0], tc[:, 1], tc[:, 2])
    keep = set()
    if ep.examples:
        keep = set(np.sort(rng_for(seed, STAGE, "examples").choice(len(meta), min(ep.examples, len(meta)),
                                                                  replace=False)).tolist())

    model.eval()
    t_inf = Stopwatch()
    inf = run_inference(model, dataset, collate, shuffled, meta["sample_id"].tolist(), ep, device, keep, progress)
    inf_s = t_inf.seconds
    log.info("inference: %d samples in %.1f s (%.1f samples/s on %s)", len(meta), inf_s, len(meta) / max(inf_s, 1e-9), device)
    robot = Robot(board)
    context = {"checkpoint_step": int(model.step), "backbone": cfg.backbone, "input_size": list(cfg.input_size),
               "fusion": cfg.fusion, "loss_weights": {"reg": cfg.loss_reg, "cls": cfg.loss_cls, "vis": cfg.loss_vis},
               "ik_target": target_mode, "device": str(device), "train_samples": int(len(train_meta))}
    res = compute_results(inf, meta, cells, model.class_names, dataset.joint_names, lower, upper, train_mean,
                          board, robot.fk_board, targets, shuffled, ep.reach_radius,
                          distribution_counts([train_meta, meta], [train_cells, cells]), ep.iou_threshold, context)
    res.examples = example_pictures(res, inf, meta, calib_dir, cfg.input_size, ep.example_score)
    n_classes = len(model.class_names)
    tables = [per_background("val", inf, res, meta, cells, train_mean, n_classes, ep.iou_threshold)]
    if ep.train_samples:
        tmeta = read_split_meta(shard_dir, "train").iloc[:ep.train_samples].reset_index(drop=True)
        tdata = ShardDataset(shard_dir, "train", input_size=cfg.input_size, tokenizer=model.tokenizer, shuffle=False,
                             rows=range(len(tmeta)))
        tsent = tmeta["sentence"].tolist()
        check_sentences(tsent, tmeta["sample_id"].tolist(), cfg.max_tokens, shard_dir / "train")
        tshuf = [tsent[j] for j in M.derangement(len(tmeta), rng_for(seed, STAGE, "shuffled sentences", "train"))]
        tcells = [train_cells[i] for i in range(len(tmeta))]  # train_meta shares the file order
        if target_mode == "actual":
            act_t = actual_targets(ik_dir / "actual.parquet", tmeta["sample_id"].tolist())
            ttargets = np.stack([act_t[s] for s in tmeta["sample_id"]])
        else:
            ttc = np.stack(tmeta["target_cell"].map(np.asarray))
            ttargets = board.cell_centre(ttc[:, 0], ttc[:, 1], ttc[:, 2])
        t_t = Stopwatch()
        tinf = run_inference(model, tdata, collate, tshuf, tmeta["sample_id"].tolist(), ep, device, set(), progress)
        log.info("inference: %d training samples in %.1f s", len(tmeta), t_t.seconds)
        tres = compute_results(tinf, tmeta, tcells, model.class_names, dataset.joint_names, lower, upper, train_mean,
                               board, robot.fk_board, ttargets, tshuf, ep.reach_radius, {}, ep.iou_threshold)
        res.metrics["train_split"] = split_summary(tres)
        tables.append(per_background("train", tinf, tres, tmeta, tcells, train_mean, n_classes, ep.iou_threshold))
    res.tables["per_background"] = pd.concat(tables, ignore_index=True)
    res.metrics["val_split"] = split_summary(res)
    res.metrics["evaluated"] = {"val_samples": len(meta), "val_samples_in_split": n_all,
                                "train_samples": res.metrics.get("train_split", {}).get("samples", 0)}
    metrics = json_safe(res.metrics)
    write_json(reports_dir / "metrics.json", metrics)
    written = report.write_report(reports_dir, res, metrics)
    m = metrics
    log.info("mAP@0.5 %s; MSE %.5f (constant %.5f, shuffled sentence %.5f); reach success %.3f, wrong object %.3f, "
             "mean distance %.4f m; Pearson r %s", _fmt(m["detection"]["map50"]), m["visuomotor"]["mse"],
             m["controls"]["constant_mse"], m["controls"]["shuffled_sentence_mse"], m["reach"]["success_rate"],
             m["reach"]["wrong_object_rate"], m["reach"]["mean_distance_m"], _fmt(m["bias"]["pearson_r"]))
    if m["bias"].get("note"):
        log.info(m["bias"]["note"])
    log.info("wrote %s and %d files: %s", reports_dir / "metrics.json", len(written),
             ", ".join(str(p) for p in written))
    log.info("skipped nothing: all %d validation samples evaluated", len(meta))
    log.info("done in %.1f s", clock.seconds)
    return metrics


def _fmt(v: float | None) -> str:
    return "undefined" if v is None else f"{v:.4f}"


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
    return M.finite_or_none(obj)


def main() -> None:
    run(load_params(backgrounds_params.SECTION, ik_params.SECTION, evaluate_params.SECTION))


if __name__ == "__main__":
    stage_main("evaluate", main)
