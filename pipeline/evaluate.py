"""Stage `evaluate`: the trained model on the validation shards -> reports/.

    python -m pipeline.evaluate

Reads models/model.pt, data/shards (val; the train split's joints for the constant control),
data/etr/layouts.parquet (grid cell of every block), data/calibration/<id>.json (to draw the
predicted grasp point on the example images) and, with `ik.target: actual`, data/ik/actual.parquet
(the noisy target centres). Writes reports/metrics.json, reports/evaluate/*.csv,
reports/evaluate/figures/*.png and reports/index.html (evaluation/report.py).

One pass over the validation set gives detections, joints, and the joints for the shuffled
sentences (the backbone's features are reused for the second sentence; see run_inference).
Then: VOC mAP (overall, per class, per grid cell) and the location-bias correlation; MSE on the
normalised joints, per-joint errors, MSE by number of blocks; the constant-predictor and
shuffled-sentence controls; FK of the predicted angles (MuJoCo) for the simulated reach.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from core.board import Board
from core.cli import stage_main
from core.errors import InputError, quote
from core.files import write_json
from core.log import Stopwatch, get_logger
from core.params import ParamsError
from core.rng import rng_for
from evaluation.devices import device_problem
from evaluation.examples import example_pictures
from evaluation.inference import pick_device, run_inference
from evaluation.inputs import actual_targets, block_cells, check_sentences, read_layout_cells, read_split_meta
from evaluation.params import EvalParams
from evaluation.results import (
    background_summaries,
    compute_results,
    distribution_counts,
    json_safe,
    per_background,
    split_summary,
)
from model import metrics as M
from pipeline.params import backgrounds as backgrounds_params
from pipeline.params import evaluate as evaluate_params
from pipeline.params import ik as ik_params
from pipeline.params import load_params

STAGE = "evaluate"


def run(
    params: Mapping[str, Any],
    shard_dir: Path = Path("data/shards"),
    models_dir: Path = Path("models"),
    etr_dir: Path = Path("data/etr"),
    ik_dir: Path = Path("data/ik"),
    calib_dir: Path = Path("data/calibration"),
    reports_dir: Path = Path("reports"),
    progress: bool = True,
) -> dict[str, Any]:
    """The whole stage on explicit folders; returns metrics.json's content."""
    from datagen.robot import Robot
    from evaluation import report
    from model.checkpoint import load
    from model.data import ShardDataset, collate

    log = get_logger(STAGE)
    clock = Stopwatch()
    ep = EvalParams.from_params(params)
    problem = device_problem(ep.device)
    if problem:
        raise ParamsError("evaluate.device", f"{quote(ep.device)}: {problem}; set auto or cpu")
    seed = int(params["seed"])
    board = Board.from_params(params["backgrounds"]["board"])
    target_mode = str(params["ik"]["target"])
    log.info("read params.yaml: evaluate %s, seed %d, backgrounds.board, ik.target %s", ep, seed, target_mode)
    device = pick_device(ep.device)
    model = load(models_dir, device)
    assert model.class_names is not None  # build_model always gives the config's class names
    cfg = model.config
    log.info(
        "read %s: %s at %s, step %d, %d classes, vocabulary %d",
        models_dir,
        cfg.backbone,
        list(cfg.input_size),
        model.step,
        len(model.class_names),
        len(model.tokenizer),
    )

    meta = read_split_meta(shard_dir, "val")
    n_all = len(meta)
    if ep.max_samples and ep.max_samples < n_all:
        meta = meta.iloc[: ep.max_samples].reset_index(drop=True)
        log.info(
            "evaluate.max_samples %d: the first %d of the %d validation samples (the shards' seeded order; "
            "per background %s)",
            ep.max_samples,
            len(meta),
            n_all,
            meta["background_id"].value_counts().sort_index().to_dict(),
        )
    rows = range(len(meta)) if len(meta) < n_all else None
    dataset = ShardDataset(
        shard_dir,
        "val",
        input_size=cfg.input_size,
        tokenizer=model.tokenizer,
        shuffle=False,
        rows=rows,
        crop=cfg.board_region(),
    )
    if tuple(dataset.class_names) != tuple(model.class_names):
        raise InputError(
            shard_dir / "val", "class_names", f"{dataset.class_names} differ from the model's {model.class_names}"
        )
    lower, upper = dataset.joint_lower.astype(float), dataset.joint_upper.astype(float)
    lim = model.joint_limits
    if not lim or lim.get("normalisation") != dataset.meta.get("joint_normalisation"):
        raise InputError(
            models_dir,
            "joints",
            f"the model was trained on joints normalised as "
            f"{(lim or {}).get('normalisation') or 'by the joint limits (older shards)'}, the shards as "
            f"{dataset.meta.get('joint_normalisation')!r}: retrain on these shards",
        )
    if (
        list(lim["names"]) != list(dataset.joint_names)
        or not np.allclose(lim["lower"], lower, atol=1e-6)
        or not np.allclose(lim["upper"], upper, atol=1e-6)
    ):
        raise InputError(
            models_dir,
            "joints",
            "the model was trained on joints normalised by another range than the "
            "shards' (the training split's min/max): retrain on these shards",
        )
    train_meta = read_split_meta(shard_dir, "train", ("layout_id", "block_ids", "present", "joints_norm", "sample_id"))
    if len(train_meta) == 0:
        raise InputError(
            shard_dir / "train", "files", "no training samples: the constant control needs their mean joints"
        )
    train_mean = np.stack(train_meta["joints_norm"].map(np.asarray)).astype(float).mean(0)
    layout_path = etr_dir / "layouts.parquet"
    cells_by_block = read_layout_cells(layout_path)
    cells = block_cells(meta, cells_by_block, layout_path)
    train_cells = block_cells(train_meta, cells_by_block, layout_path)
    log.info(
        "read %s: %d validation samples, %d training samples (mean joints, block distribution); %s: %d blocks",
        shard_dir,
        len(meta),
        len(train_meta),
        layout_path,
        len(cells_by_block),
    )
    if len(meta) < 2:
        raise InputError(
            shard_dir / "val", "samples", f"{len(meta)} sample(s): the shuffled-sentence control needs >= 2"
        )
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
        keep = set(
            np.sort(
                rng_for(seed, STAGE, "examples").choice(len(meta), min(ep.examples, len(meta)), replace=False)
            ).tolist()
        )

    model.eval()
    t_inf = Stopwatch()
    inf = run_inference(model, dataset, collate, shuffled, meta["sample_id"].tolist(), ep, device, keep, progress)
    inf_s = t_inf.seconds
    log.info(
        "inference: %d samples in %.1f s (%.1f samples/s on %s)", len(meta), inf_s, len(meta) / max(inf_s, 1e-9), device
    )
    robot = Robot(board)
    context = {
        "checkpoint_step": int(model.step),
        "backbone": cfg.backbone,
        "input_size": list(cfg.input_size),
        "fusion": cfg.fusion,
        "loss_weights": {"reg": cfg.loss_reg, "cls": cfg.loss_cls, "vis": cfg.loss_vis},
        "ik_target": target_mode,
        "device": str(device),
        "train_samples": int(len(train_meta)),
    }
    res = compute_results(
        inf,
        meta,
        cells,
        model.class_names,
        dataset.joint_names,
        lower,
        upper,
        train_mean,
        board,
        robot.fk_board,
        targets,
        shuffled,
        ep.reach_radius,
        distribution_counts([train_meta, meta], [train_cells, cells]),
        ep.iou_threshold,
        context,
    )
    res.examples = example_pictures(
        res, inf, meta, calib_dir, cfg.input_size, ep.example_score, dataset.crops, dataset.image_size
    )
    n_classes = len(model.class_names)
    tables = [per_background("val", inf, res, meta, cells, train_mean, n_classes, ep.iou_threshold)]
    if ep.train_samples:
        tmeta = read_split_meta(shard_dir, "train").iloc[: ep.train_samples].reset_index(drop=True)
        tdata = ShardDataset(
            shard_dir,
            "train",
            input_size=cfg.input_size,
            tokenizer=model.tokenizer,
            shuffle=False,
            rows=range(len(tmeta)),
            crop=cfg.board_region(),
        )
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
        tres = compute_results(
            tinf,
            tmeta,
            tcells,
            model.class_names,
            dataset.joint_names,
            lower,
            upper,
            train_mean,
            board,
            robot.fk_board,
            ttargets,
            tshuf,
            ep.reach_radius,
            {},
            ep.iou_threshold,
        )
        res.metrics["train_split"] = split_summary(tres)
        tables.append(per_background("train", tinf, tres, tmeta, tcells, train_mean, n_classes, ep.iou_threshold))
    res.tables["per_background"] = pd.concat(tables, ignore_index=True)
    res.metrics["val_split"] = split_summary(res)
    res.metrics["val_per_background"] = background_summaries(tables[0])
    res.metrics["evaluated"] = {
        "val_samples": len(meta),
        "val_samples_in_split": n_all,
        "train_samples": res.metrics.get("train_split", {}).get("samples", 0),
    }
    metrics = json_safe(res.metrics)
    write_json(reports_dir / "metrics.json", metrics)
    written = report.write_report(reports_dir, res, metrics)
    m = metrics
    log.info(
        "mAP@0.5 %s; MSE %.5f (constant %.5f, shuffled sentence %.5f); reach success %.3f, wrong object %.3f, "
        "mean distance %.4f m; Pearson r %s",
        _fmt(m["detection"]["map50"]),
        m["visuomotor"]["mse"],
        m["controls"]["constant_mse"],
        m["controls"]["shuffled_sentence_mse"],
        m["reach"]["success_rate"],
        m["reach"]["wrong_object_rate"],
        m["reach"]["mean_distance_m"],
        _fmt(m["bias"]["pearson_r"]),
    )
    if m["bias"].get("note"):
        log.info(m["bias"]["note"])
    log.info(
        "wrote %s and %d files: %s", reports_dir / "metrics.json", len(written), ", ".join(str(p) for p in written)
    )
    log.info("skipped nothing: all %d validation samples evaluated", len(meta))
    log.info("done in %.1f s", clock.seconds)
    return metrics


def _fmt(v: float | None) -> str:
    return "undefined" if v is None else f"{v:.4f}"


def main() -> None:
    run(load_params(backgrounds_params.SECTION, ik_params.SECTION, evaluate_params.SECTION))


if __name__ == "__main__":
    stage_main("evaluate", main)
