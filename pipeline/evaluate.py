"""Stage `evaluate`: the trained model on the validation shards -> the reports folder.

    python -m pipeline.evaluate --shards SHARDS --models MODELS --etr ETR --ik IK
                                --calibration CALIBRATION --reports REPORTS   (one line)

Reads the model in MODELS, the shards in SHARDS (val; the train split's joints for the constant
control), ETR's layouts (grid cell of every block), CALIBRATION's cameras (to draw the predicted
grasp point on the example images) and, with `ik.target: actual`, IK's noisy target centres.
Writes REPORTS/metrics.json, the CSV tables and figures in REPORTS/evaluate/ and REPORTS/index.html
(evaluation/report.py). The work is evaluation.split.evaluate_split's, once for the validation
rows and once for the training rows beside them (`evaluate.train_samples`).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from core.board import Board
from core.cli import stage_main
from core.files import write_json
from core.log import Stopwatch, get_logger
from core.rng import rng_for
from core.tables import LAYOUTS_NAME
from evaluation import report
from evaluation.devices import require_device
from evaluation.examples import example_rows
from evaluation.inference import device_named
from evaluation.inputs import check_model_fits, describe_model, read_layout_cells, read_training_reference
from evaluation.params import EvalParams
from evaluation.results import distribution_counts, headline, json_safe, run_context
from evaluation.split import combine_splits, evaluate_split, make_evaluator, read_split_rows
from pipeline.params import backgrounds as backgrounds_params
from pipeline.params import evaluate as evaluate_params
from pipeline.params import ik as ik_params
from pipeline.params import load_params

STAGE = "evaluate"


def run(
    params: Mapping[str, Any],
    shard_dir: Path,
    models_dir: Path,
    etr_dir: Path,
    ik_dir: Path,
    calib_dir: Path,
    reports_dir: Path,
    progress: bool = True,
) -> dict[str, Any]:
    """The whole stage on explicit folders; returns metrics.json's content."""
    from model.checkpoint import load

    log = get_logger(STAGE)
    clock = Stopwatch()
    settings = EvalParams.from_params(params)
    require_device(settings.device)
    seed, target_mode = int(params["seed"]), str(params["ik"]["target"])
    board = Board.from_params(params["backgrounds"]["board"])
    log.info("read params.yaml: evaluate %s, seed %d, backgrounds.board, ik.target %s", settings, seed, target_mode)
    device = device_named(settings.device)
    model = load(models_dir, device)
    log.info("read %s: %s", models_dir, describe_model(model))
    layout_path = etr_dir / LAYOUTS_NAME
    cells_by_block = read_layout_cells(layout_path)
    val = read_split_rows(shard_dir, "val", settings.max_samples, model, cells_by_block, layout_path)
    if len(val.meta) < val.samples_in_split:
        log.info("evaluate.max_samples %d: %s", settings.max_samples, val.describe_first_rows())
    check_model_fits(model, val.dataset, models_dir, shard_dir)
    train = read_training_reference(shard_dir, cells_by_block, layout_path)
    log.info(
        f"read {shard_dir}: {len(val.meta)} validation samples, {len(train.meta)} training samples (mean joints, "
        f"block distribution); {layout_path}: {len(cells_by_block)} blocks"
    )
    evaluator = make_evaluator(model, device, settings, board, val, train, target_mode, ik_dir, calib_dir, progress)
    if target_mode == "actual":
        log.info("ik.target actual: reaches measured to the noisy targets of %s", evaluator.actual_targets_path)
    examples = example_rows(settings.examples, len(val.meta), rng_for(seed, STAGE, "examples"))
    distribution = distribution_counts([train.meta, val.meta], [train.cells, val.cells])
    context = run_context(model, target_mode, device, len(train.meta))
    val_rng = rng_for(seed, STAGE, "shuffled sentences")
    val_evaluation = evaluate_split(evaluator, val, val_rng, examples, distribution, context)
    log.info("inference: %s on %s", val_evaluation.describe_speed(), device)
    train_evaluation = None
    if settings.train_samples:
        rows = read_split_rows(shard_dir, "train", settings.train_samples, model, cells_by_block, layout_path)
        train_rng = rng_for(seed, STAGE, "shuffled sentences", "train")
        train_evaluation = evaluate_split(evaluator, rows, train_rng, set(), {})
        log.info("inference: %s on %s", train_evaluation.describe_speed(), device)
    results = combine_splits(val_evaluation, train_evaluation)
    metrics = json_safe(results.metrics)
    write_json(reports_dir / report.METRICS_NAME, metrics)
    written = report.write_report(reports_dir, results, metrics)
    log.info("%s", headline(metrics))
    if metrics["bias"].get("note"):
        log.info(metrics["bias"]["note"])
    log.info("wrote %s and %d files: %s", reports_dir / report.METRICS_NAME, len(written), ", ".join(map(str, written)))
    log.info("skipped nothing: all %d validation samples evaluated", len(val.meta))
    log.info("done in %.1f s", clock.seconds)
    return metrics


def main(argv: Sequence[str] | None = None) -> None:
    """The command line: every input and output folder named, none by default."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for option in ("--shards", "--models", "--etr", "--ik", "--calibration", "--reports"):
        parser.add_argument(option, required=True, type=Path, metavar=option.removeprefix("--").upper())
    args = parser.parse_args(argv)
    params = load_params(backgrounds_params.SECTION, ik_params.SECTION, evaluate_params.SECTION)
    run(params, args.shards, args.models, args.etr, args.ik, args.calibration, args.reports)


if __name__ == "__main__":
    stage_main(STAGE, main)
