"""Stage `train`: the shared visuomotor model on the train shards, with the paper's schedule.

    python -m pipeline.train --shards SHARDS --ik-grid GRID --models MODELS --state STATE --live LIVE
    torchrun --nproc_per_node N -m pipeline.train ...   # DDP (NCCL on GPUs, gloo on CPUs)

One process uses CUDA if present, else the CPU. Reads SHARDS (train split), the IK table GRID (the cell head's
outputs) and params.yaml (`seed`, `train`); after the last step a cell head's MLP is refitted on the training rows'
true boxes (`train.refit`, model.training.refit); writes MODELS (model.pt: weights, config, vocabulary, classes,
loadable by model.checkpoint.load; vocab.json; config.json), dvclive metrics and plots under LIVE, and the resume
state STATE/state.pt (persistent, not cached: a rerun after an interruption continues from it).
"""

from __future__ import annotations

import argparse
import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from core.cli import stage_main
from core.errors import InputError
from core.files import publish_dir
from core.log import get_logger
from datagen.shards.inputs import cell_joints
from model.config import config_from_params
from model.training.distributed import init_distributed
from model.training.loop import STAGE, Outcome, build_tokenizer, train, training_dataset
from model.training.params import TrainParams
from pipeline.params import backgrounds as backgrounds_params
from pipeline.params import load_params
from pipeline.params import train as train_params


def run(
    params: Mapping[str, Any], shard_dir: Path, models_dir: Path, state_dir: Path, live_dir: Path, ik_grid: Path
) -> Outcome:
    """The stage: vocabulary from the train sentences, ShardDataset, train()."""
    from core.shards import read_manifest
    from model.batch import collate
    from model.data import sentences

    log = get_logger(STAGE)
    dist = init_distributed()
    section = params["train"]
    settings = TrainParams.from_params(section)
    board = params["backgrounds"]["board"]
    texts = sentences(shard_dir, "train")
    tokenizer = build_tokenizer(texts, int(section["language"]["max_tokens"]), shard_dir / "train")
    n_train = int(read_manifest(shard_dir)["splits"]["train"])
    rows = range(min(settings.samples, n_train)) if settings.samples and settings.samples < n_train else None
    dataset = training_dataset(params, shard_dir, tokenizer, rows)
    if rows is not None and dist.main:
        log.info(f"train.samples {settings.samples}: the first {len(rows)} of the {n_train} training samples")
    # the rules across keys (e.g. reach cell needs the camera) were checked with params.yaml
    config = config_from_params(section, vocab_size=len(tokenizer), image_size=dataset.image_size, board=board)
    if tuple(dataset.class_names) != tuple(config.class_names):
        raise InputError(shard_dir / "train", "class_names", f"{dataset.class_names} differ from the model's")
    manifest = json.dumps(read_manifest(shard_dir), sort_keys=True)
    data_id = hashlib.sha256(manifest.encode()).hexdigest()
    if dist.main:
        log.info(
            f"read {len(texts)} training sentences from {shard_dir}/train ({len(dataset.files)} shard files); "
            f"vocabulary of {len(tokenizer)} words; {settings.iterations} iterations, batch {settings.batch_size} "
            f"per process, {dist.world} process(es)"
        )
    cells = None
    if config.visuomotor.reach == "cell":
        grid = (config.board.squares, config.board.levels)
        cells = torch.from_numpy(cell_joints(ik_grid, *grid, dataset.joint_lower, dataset.joint_upper))
        if dist.main:
            log.info(f"cell head: the IK table of {ik_grid} ({len(cells)} cells) as its outputs")
    refit_on = bool(settings.refit.steps or settings.refit.support)
    refit = dataset.target_rows() if refit_on and cells is not None and dist.main else None
    if refit_on and dist.main:
        note = f"on the true boxes of {len(refit['joints'])} training rows" if refit else "unused: no cell MLP to refit"
        log.info(f"train.refit after the last step: {note} (reach {config.visuomotor.reach})")
    work = state_dir / "live"  # dvclive logs into the resume state; live_dir is replaced only on success
    try:
        outcome = train(
            config, tokenizer, dataset, collate, settings, models_dir, state_dir, work, data_id, dist, log, cells, refit
        )
    finally:
        if dist.world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    if dist.main:
        publish_dir(work, live_dir)
        log.info(f"published the training curves of {work} to {live_dir}")
    return outcome


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", type=Path, required=True, help="the shards folder (train split)")
    ap.add_argument("--ik-grid", type=Path, required=True, help="the IK table (the cell head's outputs)")
    ap.add_argument("--models", type=Path, required=True, help="the model folder")
    ap.add_argument("--state", type=Path, required=True, help="the resume state's folder")
    ap.add_argument("--live", type=Path, required=True, help="the dvclive folder (metrics, plots)")
    args = ap.parse_args(argv)
    params = load_params(backgrounds_params.SECTION, train_params.SECTION)
    run(params, args.shards, args.models, args.state, args.live, args.ik_grid)


if __name__ == "__main__":
    stage_main("train", main)
