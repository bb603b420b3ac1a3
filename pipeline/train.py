"""Stage `train`: the shared visuomotor model on the train shards, with the paper's schedule.

    python -m pipeline.train                          # one process: CUDA if present, else CPU
    torchrun --nproc_per_node N -m pipeline.train     # DDP (NCCL on GPUs, gloo on CPUs)

Reads data/shards/ (train split) and params.yaml (`seed`, `train`); writes models/ (model.pt:
weights + config + vocabulary + class order, loadable by model.checkpoint.load; vocab.json;
config.json), dvclive metrics and plots under metrics/train/, and the resume state
data/train/state.pt (a persistent output, git-ignored and not cached: a rerun after an
interruption continues from it; one for another configuration is replaced).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from core import joints
from core.cli import stage_main
from core.crop import BoardRegion
from core.errors import InputError
from core.files import publish_dir
from core.log import get_logger
from datagen.shards.inputs import load_grid_labels
from model.config import config_from_params
from model.training.distributed import init_distributed
from model.training.loop import STAGE, Outcome, build_tokenizer, train
from model.training.params import TrainParams
from pipeline.params import backgrounds as backgrounds_params
from pipeline.params import load_params
from pipeline.params import train as train_params


def run(
    params: Mapping[str, Any],
    shard_dir: Path = Path("data/shards"),
    models_dir: Path = Path("models"),
    state_dir: Path = Path("data/train"),
    live_dir: Path = Path("metrics/train"),
    ik_grid: Path = Path("data/ik/grid.parquet"),
) -> Outcome:
    """The stage: vocabulary from the train sentences, ShardDataset, train()."""
    from core.shards import read_manifest
    from model.data import ShardDataset, collate, sentences

    log = get_logger(STAGE)
    d = init_distributed()
    train_params = params["train"]
    tp = TrainParams.from_params(train_params)
    board = params["backgrounds"]["board"]
    texts = sentences(shard_dir, "train")
    tokenizer = build_tokenizer(texts, int(train_params["language"]["max_tokens"]), shard_dir / "train")
    n_train = int(read_manifest(shard_dir)["splits"]["train"])
    rows = range(min(tp.samples, n_train)) if tp.samples and tp.samples < n_train else None
    dataset = ShardDataset(
        shard_dir,
        "train",
        input_size=tuple(train_params["input_size"]),
        tokenizer=tokenizer,
        shuffle=True,
        seed=tp.seed,
        batch_size=tp.batch_size,
        rows=rows,
        crop=BoardRegion.from_board(board, float(train_params["crop_margin"]))
        if train_params["frame"] == "board"
        else None,
    )
    if rows is not None and d.main:
        log.info(f"train.samples {tp.samples}: the first {len(rows)} of the {n_train} training samples")
    config = config_from_params(train_params, vocab_size=len(tokenizer), image_size=dataset.image_size, board=board)
    if tuple(dataset.class_names) != tuple(config.class_names):
        raise InputError(shard_dir / "train", "class_names", f"{dataset.class_names} differ from the model's")
    manifest = json.dumps(read_manifest(shard_dir), sort_keys=True)
    data_id = hashlib.sha256(manifest.encode()).hexdigest()
    if d.main:
        log.info(
            f"read {len(texts)} training sentences from {shard_dir}/train ({len(dataset.files)} shard files); "
            f"vocabulary of {len(tokenizer)} words; {tp.iterations} iterations, batch {tp.batch_size} "
            f"per process, {d.world} process(es)"
        )
    cells = None
    if config.reach == "cell":
        cells = cell_table(ik_grid, config.squares, config.levels, dataset.joint_lower, dataset.joint_upper)
        if d.main:
            log.info(f"cell head: the IK table of {ik_grid} ({len(cells)} cells) as its outputs")
    live_work = state_dir / "live"  # dvclive logs into the resume state; live_dir is replaced only on success
    try:
        outcome = train(
            config, tokenizer, dataset, collate, tp, models_dir, state_dir, live_work, data_id, d, log, cells
        )
    finally:
        if d.world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    if d.main:
        publish_dir(live_work, live_dir)
        log.info(f"published the training curves of {live_work} to {live_dir}")
    return outcome


def cell_table(path: Path, squares: int, levels: int, lower: np.ndarray, upper: np.ndarray) -> torch.Tensor:
    """The IK table's final-step joints per grid cell (x, y, z order), normalised as the shards'."""
    labels = load_grid_labels(path)
    cells = [(x, y, z) for x in range(squares) for y in range(squares) for z in range(levels)]
    missing = [c for c in cells if c not in labels]
    if missing:
        raise InputError(path, f"cell {missing[0]}", f"missing ({len(missing)} of {len(cells)} cells)")
    q = np.stack([labels[c][0] for c in cells])
    return torch.from_numpy(joints.normalise(q, lower, upper).astype(np.float32))


def main() -> None:
    run(load_params(backgrounds_params.SECTION, train_params.SECTION))


if __name__ == "__main__":
    stage_main("train", main)
