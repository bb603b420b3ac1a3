"""The training loop: steps, logging (dvclive), checkpoints and resuming."""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from core.crop import BoardRegion
from core.errors import InputError
from core.files import write_json
from core.log import Stopwatch, get_logger
from core.rng import rng_for
from model.checkpoint import model_record, save_record, unwrap
from model.config import ModelConfig
from model.data import ShardDataset
from model.grounding import GroundedReachHead
from model.network import build_model, parameter_count
from model.training.batches import Batches, to_device
from model.training.distributed import Dist, all_mean, process_device
from model.training.optim import make_optimizer, make_scheduler, warmup_factor
from model.training.params import TrainParams
from model.training.precision import autocast_dtype, resolve_precision
from model.training.refit import refit_cell_head
from model.training.state import STATE_FILE, read_state, save_state
from model.vocab import Tokenizer

STAGE = "train"


LOSS_KEYS = ("reg", "cls", "vis", "cell", "level", "sentence_level", "ground", "named", "replay", "total")


def build_tokenizer(sentences: list[str], max_tokens: int, source: str | os.PathLike) -> Tokenizer:
    """The vocabulary of the training sentences; a sentence longer than the model's
    max_tokens is an error (it would otherwise be cut silently)."""
    if not sentences:
        raise InputError(source, "sentences", "the training split has none")
    tok = Tokenizer.build(sentences)
    longest = max(sentences, key=lambda s: len(Tokenizer.split(s)))
    if len(Tokenizer.split(longest)) > max_tokens:
        raise InputError(
            source,
            "sentence",
            f"{longest!r} has {len(Tokenizer.split(longest))} words; "
            f"raise train.language.max_tokens (now {max_tokens})",
        )
    return tok


def training_dataset(
    params: Mapping[str, Any], shard_dir: str | Path, tokenizer: Tokenizer, rows: range | None = None
) -> ShardDataset:
    """The train split as the stage reads it: seeded order, the model's input size, the board crop
    and its jitter (`rows`: the first N rows only)."""
    section = params["train"]
    settings = TrainParams.from_params(section)
    return ShardDataset(
        shard_dir,
        "train",
        input_size=tuple(section["input_size"]),
        tokenizer=tokenizer,
        shuffle=True,
        seed=settings.seed,
        batch_size=settings.batch_size,
        rows=rows,
        crop=BoardRegion.of_train(section, params["backgrounds"]["board"]),
        crop_jitter=settings.crop_jitter,
    )


def fingerprint(config: ModelConfig, settings: TrainParams, data_id: str, world: int) -> str:
    """What a resume state must match: everything that shapes the run except its length, its
    bookkeeping and the refit after it (so raising `iterations` continues a finished run, and
    another `train.refit` refits the saved model without training it again)."""
    run = {
        k: v
        for k, v in settings.record().items()
        if k not in ("iterations", "checkpoint_every", "log_every", "workers", "worker_start", "refit")
    }
    text = json.dumps(
        {"model": config.to_dict(), "train": run, "data": data_id, "world": world}, sort_keys=True, default=list
    )
    return hashlib.sha256(text.encode()).hexdigest()


def truncate_dvclive(live_dir: Path, after_step: int) -> None:
    """Drop plot rows logged after `after_step` (written between the last checkpoint and an
    interruption), so that the resumed run does not log those steps twice."""
    for tsv in (live_dir / "plots" / "metrics").rglob("*.tsv"):
        lines = tsv.read_text().splitlines()
        if not lines:
            continue
        keep = [lines[0]] + [ln for ln in lines[1:] if int(ln.split("\t", 1)[0]) <= after_step]
        if len(keep) != len(lines):
            tsv.write_text("\n".join(keep) + "\n")


@dataclass
class Outcome:
    step: int
    resumed_from: int
    losses: dict[str, float]
    lr: float
    seconds: float
    model: nn.Module
    step_times: list[float]  # time.perf_counter() after each step of this run (throughput benchmarks)


def train(
    config: ModelConfig,
    tokenizer: Tokenizer,
    dataset: Any,
    collate: Callable,
    settings: TrainParams,
    models_dir: Path,
    state_dir: Path,
    live_dir: Path,
    data_id: str,
    dist: Dist | None = None,
    log: Any = None,
    cell_joints: torch.Tensor | None = None,
    refit_rows: dict[str, Any] | None = None,
) -> Outcome:
    """Train (or resume) and write models/. Every rank calls this with its own dataset copy.
    `cell_joints`: the IK table (normalised joints per grid cell) that a cell head outputs;
    `refit_rows`: the training rows' true boxes (ShardDataset.target_rows) for the cell head's
    refit (`settings.refit`, model.training.refit) after the last step, on the written model only."""
    log = log or get_logger(STAGE)
    d = dist or Dist()
    device = process_device(d)
    watch = Stopwatch()
    seed = int(rng_for(settings.seed, "train", "init").integers(2**31))
    torch.manual_seed(seed)
    model = build_model(config, settings.pretrained).to(device)
    settings = replace(settings, precision=resolve_precision(settings.precision, device))
    model.set_training_precision(autocast_dtype(settings.precision), settings.precision_scope)
    if config.visuomotor.reach == "cell":
        if cell_joints is None:
            raise ValueError("a cell head needs the IK table (cell_joints)")
        model.visuomotor.set_cell_joints(cell_joints)
    if d.main:
        log.info(
            f"model: {config.backbone} at {config.input_size[0]}x{config.input_size[1]}, fusion "
            f"{config.visuomotor.fusion}, {parameter_count(model) / 1e6:.1f}M parameters "
            f"(visuomotor head {parameter_count(model.visuomotor) / 1e6:.1f}M), device {device}, "
            f"{d.world} process(es); training convolutions in {settings.precision}"
            f"{' (the grounding tower too)' if settings.precision_scope == 'grounding' else ''}"
        )
        if settings.pretrained:
            log.info(f"backbone weights from {settings.pretrained}")
        else:
            log.info("no train.pretrained given: the backbone starts from random weights (no ImageNet)")
        for task, w in (("reg", config.loss.reg), ("cls", config.loss.cls), ("vis", config.loss.vis)):
            if w == 0:
                log.info(f"loss weight {task} = 0: that task is off (its head gets no gradient)")
        fusion, ground = config.visuomotor.fusion, config.loss.ground
        if ground and fusion != "grounded":
            log.info(f"loss weight ground = {ground} is unused: fusion {fusion} has no grounding")
    opt = make_optimizer(model, settings)
    sched = make_scheduler(opt, settings)
    fp = fingerprint(config, settings, data_id, d.world)

    # Resume from the last checkpoint when it belongs to this configuration.
    step, epochs, positions = 0, [0] * d.world, [0] * d.world
    window: dict[str, float] = {}
    state_path = state_dir / STATE_FILE
    if state_path.exists():
        state = read_state(state_path)
        if state.get("fingerprint") != fp:
            if d.main:
                log.info(f"{state_path}: written for another configuration or data; starting afresh")
        else:
            unwrap(model).load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            sched.load_state_dict(state["scheduler"])
            step, epochs, positions = int(state["step"]), state["epochs"], state["positions"]
            window = dict(state["window"])
            torch.set_rng_state(state["rng"][d.rank])
            if torch.cuda.is_available() and state.get("cuda_rng", [None] * d.world)[d.rank] is not None:
                torch.cuda.set_rng_state(state["cuda_rng"][d.rank])
            if d.main:
                log.info(f"resuming from {state_path} at step {step} (epoch {epochs[0]}, position {positions[0]})")
                if step > settings.iterations:
                    log.info(
                        f"the saved step {step} is past train.iterations={settings.iterations}: "
                        "writing that model as it is"
                    )
    resumed_from = step

    if d.world > 1:
        model = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    model.train()
    live = None
    if d.main:
        from dvclive import Live

        if resumed_from:
            truncate_dvclive(live_dir, resumed_from)
        live = Live(dir=str(live_dir), resume=bool(resumed_from), dvcyaml=None, save_dvc_exp=False, report=None)
        if resumed_from:
            live.step = step  # dvclive resumes at its saved step + 1; a finished run trains no step to set it

    batches = Batches(
        dataset,
        collate,
        settings.batch_size,
        settings.workers,
        epochs[d.rank],
        positions[d.rank],
        settings.worker_start,
    )
    base_lrs = [g["lr"] for g in opt.param_groups]  # the scheduled rates; warm-up scales a copy
    sums: dict[str, float] = {}
    count = 0
    monitor = "vis" if config.loss.vis > 0 else "total"
    last: dict[str, float] = {}
    step_times: list[float] = []
    bar = tqdm(total=settings.iterations, initial=step, desc="train", unit="it", disable=not d.main, dynamic_ncols=True)
    try:
        while step < settings.iterations:
            batch = next(batches)
            inputs = to_device(batch, device, (config.board.squares, config.board.levels))
            losses, _ = model(**inputs)
            if not torch.isfinite(losses["total"]):
                raise FloatingPointError(
                    f"step {step + 1}: loss {float(losses['total'])} on samples {batch['sample_id']}"
                )
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            if settings.grad_clip > 0:
                nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], settings.grad_clip)
            ramp = warmup_factor(step, settings.warmup)
            for g, base in zip(opt.param_groups, base_lrs):
                g["lr"] = base * ramp if ramp < 1 else g["lr"]
            opt.step()
            if ramp < 1:
                for g, base in zip(opt.param_groups, base_lrs):
                    g["lr"] = base
            if settings.schedule == "cosine":
                sched.step()
                base_lrs = [g["lr"] for g in opt.param_groups]
            step += 1
            count += 1
            step_times.append(time.perf_counter())
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
                window[k] = window.get(k, 0.0) + float(v.detach())
            window["n"] = window.get("n", 0.0) + 1
            bar.update(1)

            if step % settings.log_every == 0 or step == settings.iterations:
                means = all_mean({k: v / count for k, v in sums.items()}, d, device)
                last = means
                sums, count = {}, 0
                lr = opt.param_groups[0]["lr"]
                if live is not None:
                    live.step = step
                    for k, v in means.items():
                        live.log_metric(f"train/loss/{k}", v)
                    live.log_metric("train/lr", lr)
                    live.make_summary()
                bar.set_postfix({k: f"{v:.4f}" for k, v in means.items()} | {"lr": f"{lr:.1e}"})
            if step % settings.plateau_every == 0:
                n = window.pop("n")
                metric = all_mean({monitor: window[monitor] / n}, d, device)[monitor]
                if settings.schedule == "plateau":
                    sched.step(metric)
                    base_lrs = [g["lr"] for g in opt.param_groups]
                if d.main:
                    log.info(
                        f"step {step}: mean {monitor} loss over the last {int(n)} iterations {metric:.5f}, "
                        f"lr {opt.param_groups[0]['lr']:.2e}"
                    )
                window = {}
            if step % settings.checkpoint_every == 0 or step == settings.iterations:
                save_state(state_path, model, opt, sched, step, batches, window, fp, d)
    finally:
        bar.close()
        batches.close()
    if d.world > 1:
        # DDP keeps parameters in step; batch-norm statistics of the last step are per rank:
        # take rank 0's, so that every rank holds the model that is written.
        for buf in unwrap(model).buffers():
            torch.distributed.broadcast(buf, 0)

    if d.main and refit_rows is not None:
        refit_seed = int(rng_for(settings.seed, "train", "refit").integers(2**31))
        grid = (config.board.squares, config.board.levels)
        watch_refit = Stopwatch()
        head = unwrap(model).visuomotor
        if not isinstance(head, GroundedReachHead):  # pipeline.train builds refit rows for the cell head only
            raise TypeError(f"the cell refit needs the grounded cell head, not {type(head).__name__}")
        fit = refit_cell_head(head, refit_rows, grid, settings.refit, refit_seed)
        log.info(
            f"cell refit: {settings.refit.steps} steps of {settings.refit.batch} of the {fit.rows} training rows' "
            f"true boxes at lr {settings.refit.lr:g} in {watch_refit.seconds:.1f} s: loss {fit.loss_before:.4f} -> "
            f"{fit.loss_after:.4f}, cell accuracy {fit.cell_accuracy_before:.4f} -> {fit.cell_accuracy_after:.4f}"
            + (f"; {fit.support_cells} cells of training targets keep a probability" if fit.support_cells else "")
        )
        if live is not None:
            for key in ("loss_before", "loss_after", "cell_accuracy_before", "cell_accuracy_after"):
                live.log_metric(f"train/refit/{key}", getattr(fit, key), plot=False)
            live.make_summary()
    if d.main:
        write_models(models_dir, model, config, tokenizer, step, settings, d, joint_limits(dataset))
        if live is not None:
            live.end()
        log.info(
            f"trained to step {step} (resumed from {resumed_from}) in {watch.seconds:.1f} s; "
            f"wrote {models_dir}/model.pt, vocab.json, config.json; metrics in {live_dir}"
        )
    if d.world > 1:
        torch.distributed.barrier()
    return Outcome(step, resumed_from, last, opt.param_groups[0]["lr"], watch.seconds, unwrap(model), step_times)


def joint_limits(dataset: Any) -> dict[str, Any] | None:
    """The joints' names and the range (radians: the training split's min/max) the dataset
    normalised them by, when it has them."""
    if not hasattr(dataset, "joint_names"):
        return None
    return {
        "names": list(dataset.joint_names),
        "lower": [float(v) for v in dataset.joint_lower],
        "upper": [float(v) for v in dataset.joint_upper],
        "normalisation": dataset.meta.get("joint_normalisation") if hasattr(dataset, "meta") else None,
    }


def write_models(
    models_dir: Path,
    model: nn.Module,
    config: ModelConfig,
    tokenizer: Tokenizer,
    step: int,
    settings: TrainParams,
    d: Dist,
    joints: dict[str, Any] | None = None,
) -> None:
    """models/: model.pt (self-contained, for model.checkpoint.load), vocab.json, config.json."""
    models_dir.mkdir(parents=True, exist_ok=True)
    save_record(models_dir / "model.pt", model_record(model, config, tokenizer, step, joints))
    tokenizer.save(models_dir / "vocab.json")
    write_json(
        models_dir / "config.json",
        {"model": config.to_dict(), "train": settings.record(), "step": step, "world_size": d.world},
    )
