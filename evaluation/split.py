"""One split evaluated (the validation rows, or the training rows beside them): inference with the
true and the shuffled sentences, the metrics and tables, the example pictures, the per-background
table; and the splits joined into what metrics.json and the report show."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Set
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from core.board import Board
from core.errors import InputError
from core.log import Stopwatch
from evaluation.examples import example_pictures
from evaluation.inference import Inference, run_inference
from evaluation.inputs import (
    ACTUAL_TARGETS_NAME,
    TrainingReference,
    block_cells,
    board_targets,
    check_sentences,
    read_split_meta,
)
from evaluation.params import EvalParams
from evaluation.results import Results, background_summaries, compute_results, per_background, split_summary
from model.metrics import derangement

SPLIT_NAMES = {"val": "validation", "train": "training"}


@dataclass(frozen=True)
class SplitRows:
    """The rows of one split to evaluate (the first of the shards' order), with their loader."""

    split: str  # "val" or "train"
    source: Path  # the split's shard folder, for messages
    meta: pd.DataFrame  # evaluation.inputs.META_COLUMNS of these rows
    samples_in_split: int
    dataset: Any  # model.data.ShardDataset over exactly these rows, unshuffled
    cells: list[np.ndarray]  # (x, y, z) of every block of each row's layout

    def describe_first_rows(self) -> str:
        """Which rows of the split these are, per background."""
        per_background = self.meta["background_id"].value_counts().sort_index().to_dict()
        return (
            f"the first {len(self.meta)} of the {self.samples_in_split} {SPLIT_NAMES[self.split]} samples "
            f"(the shards' seeded order; per background {per_background})"
        )


def read_split_rows(
    shard_dir: Path,
    split: str,
    limit: int,
    model: Any,
    cells_by_block: Mapping[tuple[int, int], tuple[int, int, int]],
    layout_path: Path,
) -> SplitRows:
    """The first `limit` rows of `split` (0 = all) with a loader in the model's input frame."""
    from model.data import ShardDataset

    meta = read_split_meta(shard_dir, split)
    samples_in_split = len(meta)
    if limit and limit < samples_in_split:
        meta = meta.iloc[:limit].reset_index(drop=True)
    config = model.config
    dataset = ShardDataset(
        shard_dir,
        split,
        input_size=config.input_size,
        tokenizer=model.tokenizer,
        shuffle=False,
        rows=range(len(meta)) if len(meta) < samples_in_split else None,
        crop=config.board_region(),
    )
    cells = block_cells(meta, cells_by_block, layout_path)
    return SplitRows(split, shard_dir / split, meta, samples_in_split, dataset, cells)


@dataclass(frozen=True)
class Evaluator:
    """What the evaluation of every split shares."""

    model: Any  # model.checkpoint.load's model, in eval mode
    device: torch.device
    settings: EvalParams
    board: Board
    fk_board: Callable[[np.ndarray], np.ndarray]  # the robot's forward kinematics, angles -> board frame
    joint_names: tuple[str, ...]
    joint_lower: np.ndarray  # the shards' normalisation range of the joints
    joint_upper: np.ndarray
    train_mean_joints: np.ndarray  # the constant predictor
    target_mode: str  # ik.target
    actual_targets_path: Path  # the ik stage's noisy targets, read when target_mode is actual
    calib_dir: Path  # the backgrounds' calibrations, for the example pictures
    progress: bool = True


def make_evaluator(
    model: Any,
    device: torch.device,
    settings: EvalParams,
    board: Board,
    val: SplitRows,
    train: TrainingReference,
    target_mode: str,
    ik_dir: Path,
    calib_dir: Path,
    progress: bool = True,
) -> Evaluator:
    """The Evaluator of a model: the validation shards' joint ranges, the training split's mean
    joints, the robot on `board`, the targets of `ik_dir` when `target_mode` is actual."""
    from datagen.ik import Robot

    dataset = val.dataset
    return Evaluator(
        model=model,
        device=device,
        settings=settings,
        board=board,
        fk_board=Robot(board).fk_board,
        joint_names=tuple(dataset.joint_names),
        joint_lower=dataset.joint_lower.astype(float),
        joint_upper=dataset.joint_upper.astype(float),
        train_mean_joints=train.mean_joints,
        target_mode=target_mode,
        actual_targets_path=ik_dir / ACTUAL_TARGETS_NAME,
        calib_dir=calib_dir,
        progress=progress,
    )


@dataclass(frozen=True)
class SplitEvaluation:
    """One split's evaluation."""

    rows: SplitRows
    inference: Inference
    results: Results
    per_background: pd.DataFrame
    inference_s: float

    def describe_speed(self) -> str:
        """How long the inference took."""
        samples = len(self.rows.meta)
        return (
            f"{samples} {SPLIT_NAMES[self.rows.split]} samples in {self.inference_s:.1f} s "
            f"({samples / max(self.inference_s, 1e-9):.1f} samples/s)"
        )


def evaluate_split(
    evaluator: Evaluator,
    rows: SplitRows,
    shuffle_rng: np.random.Generator,
    example_rows: Set[int],
    distribution: Mapping[tuple[int, int], int],
    context: Mapping[str, Any] | None = None,
) -> SplitEvaluation:
    """The model on `rows` with their sentences and a seeded derangement of them; the metrics and
    tables (compute_results; `distribution` and `context` as there), the pictures of `example_rows`,
    the per-background table."""
    from model.batch import collate

    meta, model, settings = rows.meta, evaluator.model, evaluator.settings
    if len(meta) < 2:
        raise InputError(rows.source, "samples", f"{len(meta)} sample(s): the shuffled-sentence control needs >= 2")
    sentences = meta["sentence"].tolist()
    sample_ids = meta["sample_id"].tolist()
    check_sentences(sentences, sample_ids, model.config.language.max_tokens, rows.source)
    shuffled = [sentences[j] for j in derangement(len(meta), shuffle_rng)]
    targets = board_targets(meta, evaluator.target_mode, evaluator.board, evaluator.actual_targets_path)
    model.eval()
    clock = Stopwatch()
    inference = run_inference(
        model, rows.dataset, collate, shuffled, sample_ids, settings, evaluator.device, example_rows, evaluator.progress
    )
    inference_s = clock.seconds
    results = compute_results(
        inference,
        meta,
        rows.cells,
        model.class_names,
        evaluator.joint_names,
        evaluator.joint_lower,
        evaluator.joint_upper,
        evaluator.train_mean_joints,
        evaluator.board,
        evaluator.fk_board,
        targets,
        shuffled,
        settings.reach_radius,
        distribution,
        settings.iou_threshold,
        context,
    )
    results.examples = example_pictures(
        results,
        inference,
        meta,
        evaluator.calib_dir,
        model.config.input_size,
        settings.example_score,
        rows.dataset.crops,
        rows.dataset.image_size,
    )
    table = per_background(
        rows.split,
        inference,
        results,
        meta,
        rows.cells,
        evaluator.train_mean_joints,
        len(model.class_names),
        settings.iou_threshold,
    )
    return SplitEvaluation(rows, inference, results, table, inference_s)


def combine_splits(val: SplitEvaluation, train: SplitEvaluation | None) -> Results:
    """The validation results with the training rows' headline figures beside them (train_split),
    both splits' per-background table, val_split, val_per_background and what was evaluated."""
    results = val.results
    tables = [val.per_background]
    if train is not None:
        results.metrics["train_split"] = split_summary(train.results)
        tables.append(train.per_background)
    results.tables["per_background"] = pd.concat(tables, ignore_index=True)
    results.metrics["val_split"] = split_summary(results)
    results.metrics["val_per_background"] = background_summaries(val.per_background)
    results.metrics["evaluated"] = {
        "val_samples": len(val.rows.meta),
        "val_samples_in_split": val.rows.samples_in_split,
        "train_samples": results.metrics.get("train_split", {}).get("samples", 0),
    }
    return results
