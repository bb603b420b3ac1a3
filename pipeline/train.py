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
import math
import os
import pickle
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import torch
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm

from model.checkpoint import model_record, save_record, unwrap
from model.config import ModelConfig, config_from_params
from model.network import build_model, parameter_count
from model.vocab import Tokenizer
from pipeline.common import stage_main, InputError, Stopwatch, get_logger, rng_for, write_json
from pipeline.params import backgrounds as backgrounds_params, train as train_params, load_params

STAGE = "train"
STATE_FILE = "state.pt"
STATE_FORMAT = "nico-visuomotor-train-state/1"
LOSS_KEYS = ("reg", "cls", "vis", "ground", "replay", "total")


@dataclass(frozen=True)
class TrainParams:
    """How to train (params.yaml `train`, less the model's own keys)."""

    iterations: int
    seed: int
    batch_size: int
    lr: float
    betas: tuple[float, float]
    eps: float
    optimizer: str  # adam (the paper) | adamw (decoupled weight decay)
    weight_decay: float
    warmup: int  # iterations of linear learning-rate warm-up from lr / 100
    schedule: str  # plateau (the paper: reduce on plateau) | cosine (to 0 at `iterations`)
    grad_clip: float  # clip the gradients' global norm to this; 0 = off
    plateau_every: int
    plateau_patience: int
    plateau_factor: float
    checkpoint_every: int
    log_every: int
    workers: int
    worker_start: str
    pretrained: str | None
    samples: int  # train on the first N rows of the train split only (0 = all)

    @classmethod
    def from_params(cls, train: Mapping[str, Any]) -> "TrainParams":
        """From `train` (checked by pipeline.params.train; every key required)."""
        opt = train["optimizer"]
        return cls(
            iterations=int(train["iterations"]), seed=int(train["seed"]), batch_size=int(train["batch_size"]),
            lr=float(opt["lr"]), betas=tuple(float(b) for b in opt["betas"]),  # type: ignore[arg-type]
            eps=float(opt["eps"]), optimizer=str(opt["name"]), weight_decay=float(opt["weight_decay"]),
            warmup=int(train["warmup"]), schedule=str(train["schedule"]), grad_clip=float(train["grad_clip"]),
            plateau_every=int(train["plateau_every"]), plateau_patience=int(train["plateau_patience"]),
            plateau_factor=float(train["plateau_factor"]), checkpoint_every=int(train["checkpoint_every"]),
            log_every=int(train["log_every"]), workers=int(train["workers"]),
            worker_start=str(train["worker_start"]), pretrained=train["pretrained"] or None,
            samples=int(train["samples"]),
        )


# ----------------------------------------------------------------------------- processes


@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed() -> Dist:
    """Join the torchrun process group when WORLD_SIZE > 1 (NCCL with CUDA, else gloo)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    dist = torch.distributed
    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def pick_device(d: Dist) -> torch.device:
    """CUDA (this process's GPU) when available, else the CPU."""
    if torch.cuda.is_available():
        torch.cuda.set_device(d.local_rank % torch.cuda.device_count())
        return torch.device("cuda", d.local_rank % torch.cuda.device_count())
    return torch.device("cpu")


def all_mean(values: dict[str, float], d: Dist, device: torch.device) -> dict[str, float]:
    """Mean of each value over the ranks (every rank gets the same numbers)."""
    if d.world == 1 or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=device)
    torch.distributed.all_reduce(t)
    return {k: float(v) / d.world for k, v in zip(keys, t.tolist())}


def all_gather(obj: Any, d: Dist) -> list[Any]:
    if d.world == 1:
        return [obj]
    out: list[Any] = [None] * d.world
    torch.distributed.all_gather_object(out, obj)
    return out


# ----------------------------------------------------------------------------- pieces


def build_tokenizer(sentences: list[str], max_tokens: int, source: str | os.PathLike) -> Tokenizer:
    """The vocabulary of the training sentences; a sentence longer than the model's
    max_tokens is an error (it would otherwise be cut silently)."""
    if not sentences:
        raise InputError(source, "sentences", "the training split has none")
    tok = Tokenizer.build(sentences)
    longest = max(sentences, key=lambda s: len(Tokenizer.split(s)))
    if len(Tokenizer.split(longest)) > max_tokens:
        raise InputError(source, "sentence", f"{longest!r} has {len(Tokenizer.split(longest))} words; "
                         f"raise train.language.max_tokens (now {max_tokens})")
    return tok


def make_optimizer(model: nn.Module, tp: TrainParams) -> torch.optim.Optimizer:
    """Adam (or AdamW) over the parameters that train (heads of tasks switched off are left out);
    with weight decay, norms and biases are not decayed.

    fused=True: the same update in one kernel; on the CPU it cuts the step of the paper's
    ~390M-parameter model by several seconds (the 365M-weight fusion layer dominates)."""
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if tp.weight_decay > 0:
        groups = [{"params": [p for _, p in named if p.ndim > 1], "weight_decay": tp.weight_decay},
                  {"params": [p for _, p in named if p.ndim <= 1], "weight_decay": 0.0}]
    else:
        groups = [{"params": [p for _, p in named]}]
    cls = torch.optim.AdamW if tp.optimizer == "adamw" else torch.optim.Adam
    return cls(groups, lr=tp.lr, betas=tp.betas, eps=tp.eps, fused=True,
               **({} if tp.weight_decay > 0 else {"weight_decay": 0.0}))


def make_scheduler(opt: torch.optim.Optimizer, tp: TrainParams) -> Any:
    """plateau: reduce on plateau of the monitored loss, stepped once per `plateau_every`
    iterations (the paper); cosine: per-iteration cosine decay to 0 at `iterations`. Warm-up is
    applied on top by `warmup_factor`."""
    if tp.schedule == "cosine":
        return torch.optim.lr_scheduler.LambdaLR(
            opt, lambda step: 0.5 * (1 + math.cos(math.pi * min(step, tp.iterations) / tp.iterations)))
    return torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=tp.plateau_factor,
                                                      patience=tp.plateau_patience)


def warmup_factor(step: int, warmup: int) -> float:
    """Linear warm-up from 1/100 of the learning rate to all of it over `warmup` iterations."""
    if warmup <= 0 or step >= warmup:
        return 1.0
    return 0.01 + 0.99 * step / warmup


def fingerprint(config: ModelConfig, tp: TrainParams, data_id: str, world: int) -> str:
    """What a resume state must match: everything that shapes the run except its length and
    its bookkeeping (so raising `iterations` continues a finished run)."""
    run = {k: v for k, v in asdict(tp).items()
           if k not in ("iterations", "checkpoint_every", "log_every", "workers", "worker_start")}
    text = json.dumps({"model": config.to_dict(), "train": run, "data": data_id, "world": world},
                      sort_keys=True, default=list)
    return hashlib.sha256(text.encode()).hexdigest()


class Batches:
    """Endless batches over epochs of an IterableDataset with set_epoch/skip (ShardDataset),
    counting (epoch, position) so that a resumed run gets exactly the batches that follow."""

    def __init__(self, dataset: Any, collate: Callable, batch_size: int, workers: int,
                 epoch: int = 0, position: int = 0, worker_start: str = "spawn"):
        self.dataset, self.collate = dataset, collate
        self.batch_size, self.workers, self.worker_start = batch_size, workers, worker_start
        self.epoch, self.position = epoch, position
        self._it: Iterator | None = None

    def _start(self) -> None:
        self.dataset.set_epoch(self.epoch)
        if self.position:
            self.dataset.skip(self.position * self.batch_size)
        # Workers start by `spawn` by default: a forked child of a process whose thread pools
        # (OpenMP, pyarrow, OpenCV) are running can deadlock on a lock copied mid-use.
        context = self.worker_start if self.workers else None
        loader = DataLoader(self.dataset, batch_size=self.batch_size, collate_fn=self.collate,
                            num_workers=self.workers, persistent_workers=False, multiprocessing_context=context)
        self._it = iter(loader)

    def __next__(self) -> dict[str, Any]:
        for _ in range(2):
            if self._it is None:
                self._start()
            try:
                batch = next(self._it)
                self.position += 1
                return batch
            except StopIteration:
                self._it = None
                self.epoch, self.position = self.epoch + 1, 0
        raise InputError(getattr(self.dataset, "shard_dir", "dataset"), "train split",
                         "yields no batch (fewer samples than ranks x batch size?)")

    def close(self) -> None:
        self._it = None


def to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    """The model's inputs from a collated batch."""
    return {
        "images": batch["image"].to(device, non_blocking=True),
        "tokens": batch["tokens"].to(device),
        "token_mask": batch["token_mask"].to(device),
        "targets": [{"boxes": b.to(device), "labels": l.to(device)} for b, l in zip(batch["boxes"], batch["labels"])],
        "joints": batch["joints"].to(device),
        "camera": batch["camera"].to(device) if "camera" in batch else None,
        "target_boxes": batch["target_box"].to(device),
    }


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


# ----------------------------------------------------------------------------- the loop


@dataclass
class Outcome:
    step: int
    resumed_from: int
    losses: dict[str, float]
    lr: float
    seconds: float
    model: nn.Module


def train(config: ModelConfig, tokenizer: Tokenizer, dataset: Any, collate: Callable, tp: TrainParams,
          models_dir: Path, state_dir: Path, live_dir: Path, data_id: str, dist: Dist | None = None,
          log: Any = None) -> Outcome:
    """Train (or resume) and write models/. Every rank calls this with its own dataset copy."""
    log = log or get_logger(STAGE)
    d = dist or Dist()
    device = pick_device(d)
    watch = Stopwatch()
    seed = int(rng_for(tp.seed, "train", "init").integers(2**31))
    torch.manual_seed(seed)
    model = build_model(config, tp.pretrained).to(device)
    if d.main:
        log.info(f"model: {config.backbone} at {config.input_size[0]}x{config.input_size[1]}, fusion "
                 f"{config.fusion}, {parameter_count(model) / 1e6:.1f}M parameters "
                 f"(visuomotor head {parameter_count(model.visuomotor) / 1e6:.1f}M), device {device}, "
                 f"{d.world} process(es)")
        if tp.pretrained:
            log.info(f"backbone weights from {tp.pretrained}")
        else:
            log.info("no train.pretrained given: the backbone starts from random weights (no ImageNet)")
        for task, w in (("reg", config.loss_reg), ("cls", config.loss_cls), ("vis", config.loss_vis)):
            if w == 0:
                log.info(f"loss weight {task} = 0: that task is off (its head gets no gradient)")
        if config.loss_ground and config.fusion != "grounded":
            log.info(f"loss weight ground = {config.loss_ground} is unused: fusion {config.fusion} has no grounding")
    opt = make_optimizer(model, tp)
    sched = make_scheduler(opt, tp)
    fp = fingerprint(config, tp, data_id, d.world)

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
                log.info(f"resuming from {state_path} at step {step} (epoch {epochs[0]}, "
                         f"position {positions[0]})")
                if step > tp.iterations:
                    log.info(f"the saved step {step} is past train.iterations={tp.iterations}: "
                             "writing that model as it is")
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

    batches = Batches(dataset, collate, tp.batch_size, tp.workers, epochs[d.rank], positions[d.rank], tp.worker_start)
    base_lrs = [g["lr"] for g in opt.param_groups]  # the scheduled rates; warm-up scales a copy
    sums: dict[str, float] = {}
    count = 0
    monitor = "vis" if config.loss_vis > 0 else "total"
    last: dict[str, float] = {}
    bar = tqdm(total=tp.iterations, initial=step, desc="train", unit="it", disable=not d.main, dynamic_ncols=True)
    try:
        while step < tp.iterations:
            batch = next(batches)
            inputs = to_device(batch, device)
            losses, _ = model(inputs["images"], inputs["tokens"], inputs["token_mask"], inputs["targets"],
                              inputs["joints"], camera=inputs["camera"], target_boxes=inputs["target_boxes"])
            if not torch.isfinite(losses["total"]):
                raise FloatingPointError(f"step {step + 1}: loss {float(losses['total'])} on samples {batch['sample_id']}")
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            if tp.grad_clip > 0:
                nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], tp.grad_clip)
            ramp = warmup_factor(step, tp.warmup)
            for g, base in zip(opt.param_groups, base_lrs):
                g["lr"] = base * ramp if ramp < 1 else g["lr"]
            opt.step()
            if ramp < 1:
                for g, base in zip(opt.param_groups, base_lrs):
                    g["lr"] = base
            if tp.schedule == "cosine":
                sched.step()
                base_lrs = [g["lr"] for g in opt.param_groups]
            step += 1
            count += 1
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
                window[k] = window.get(k, 0.0) + float(v.detach())
            window["n"] = window.get("n", 0.0) + 1
            bar.update(1)

            if step % tp.log_every == 0 or step == tp.iterations:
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
            if step % tp.plateau_every == 0:
                n = window.pop("n")
                metric = all_mean({monitor: window[monitor] / n}, d, device)[monitor]
                if tp.schedule == "plateau":
                    sched.step(metric)
                    base_lrs = [g["lr"] for g in opt.param_groups]
                if d.main:
                    log.info(f"step {step}: mean {monitor} loss over the last {int(n)} iterations {metric:.5f}, "
                             f"lr {opt.param_groups[0]['lr']:.2e}")
                window = {}
            if step % tp.checkpoint_every == 0 or step == tp.iterations:
                save_state(state_path, model, opt, sched, step, batches, window, fp, d)
    finally:
        bar.close()
        batches.close()
    if d.world > 1:
        # DDP keeps parameters in step; batch-norm statistics of the last step are per rank:
        # take rank 0's, so that every rank holds the model that is written.
        for buf in unwrap(model).buffers():
            torch.distributed.broadcast(buf, 0)

    if d.main:
        write_models(models_dir, model, config, tokenizer, step, tp, d, joint_limits(dataset))
        if live is not None:
            live.end()
        log.info(f"trained to step {step} (resumed from {resumed_from}) in {watch.seconds:.1f} s; "
                 f"wrote {models_dir}/model.pt, vocab.json, config.json; metrics in {live_dir}")
    if d.world > 1:
        torch.distributed.barrier()
    return Outcome(step, resumed_from, last, opt.param_groups[0]["lr"], watch.seconds, unwrap(model))


def save_state(path: Path, model: nn.Module, opt: torch.optim.Optimizer, sched: Any, step: int,
               batches: Batches, window: dict[str, float], fp: str, d: Dist) -> None:
    """The resume state (rank 0 writes it; every rank's data position and RNG are gathered)."""
    cuda_rng = torch.cuda.get_rng_state() if torch.cuda.is_available() else None  # dropout on the GPU
    positions = all_gather((batches.epoch, batches.position, torch.get_rng_state(), cuda_rng), d)
    if not d.main:
        return
    save_record(path, {
        "format": STATE_FORMAT,
        "fingerprint": fp,
        "model": {k: v.detach().cpu() for k, v in unwrap(model).state_dict().items()},
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "step": step,
        "epochs": [p[0] for p in positions],
        "positions": [p[1] for p in positions],
        "rng": [p[2] for p in positions],
        "cuda_rng": [p[3] for p in positions],
        "window": dict(window),
    })


def read_state(path: Path) -> dict[str, Any]:
    """A resume state written by save_state."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as e:
        raise InputError(path, "resume state", f"cannot read (delete it to start afresh): {e}") from e
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise InputError(path, "format", f"not a {STATE_FORMAT} file (delete it to start afresh)")
    return state


def joint_limits(dataset: Any) -> dict[str, Any] | None:
    """The joints' names and the range (radians: the training split's min/max) the dataset
    normalised them by, when it has them."""
    if not hasattr(dataset, "joint_names"):
        return None
    return {"names": list(dataset.joint_names), "lower": [float(v) for v in dataset.joint_lower],
            "upper": [float(v) for v in dataset.joint_upper],
            "normalisation": dataset.meta.get("joint_normalisation") if hasattr(dataset, "meta") else None}


def write_models(models_dir: Path, model: nn.Module, config: ModelConfig, tokenizer: Tokenizer, step: int,
                 tp: TrainParams, d: Dist, joints: dict[str, Any] | None = None) -> None:
    """models/: model.pt (self-contained, for model.checkpoint.load), vocab.json, config.json."""
    models_dir.mkdir(parents=True, exist_ok=True)
    save_record(models_dir / "model.pt", model_record(model, config, tokenizer, step, joints))
    tokenizer.save(models_dir / "vocab.json")
    write_json(models_dir / "config.json", {"model": config.to_dict(), "train": asdict(tp), "step": step,
                                            "world_size": d.world})


# ----------------------------------------------------------------------------- the stage


def run(params: Mapping[str, Any], shard_dir: Path = Path("data/shards"), models_dir: Path = Path("models"),
        state_dir: Path = Path("data/train"), live_dir: Path = Path("metrics/train")) -> Outcome:
    """The stage: vocabulary from the train sentences, ShardDataset, train()."""
    from model.data import ShardDataset, collate, read_manifest, sentences

    log = get_logger(STAGE)
    d = init_distributed()
    train_params = params["train"]
    tp = TrainParams.from_params(train_params)
    board = params["backgrounds"]["board"]
    texts = sentences(shard_dir, "train")
    tokenizer = build_tokenizer(texts, int(train_params["language"]["max_tokens"]), shard_dir / "train")
    n_train = int(read_manifest(shard_dir)["splits"]["train"])
    rows = range(min(tp.samples, n_train)) if tp.samples and tp.samples < n_train else None
    dataset = ShardDataset(shard_dir, "train", input_size=tuple(train_params["input_size"]), tokenizer=tokenizer,
                           shuffle=True, seed=tp.seed, batch_size=tp.batch_size, rows=rows)
    if rows is not None and d.main:
        log.info(f"train.samples {tp.samples}: the first {len(rows)} of the {n_train} training samples")
    config = config_from_params(train_params, vocab_size=len(tokenizer), image_size=dataset.image_size, board=board)
    if tuple(dataset.class_names) != tuple(config.class_names):
        raise InputError(shard_dir / "train", "class_names", f"{dataset.class_names} differ from the model's")
    manifest = json.dumps(read_manifest(shard_dir), sort_keys=True)
    data_id = hashlib.sha256(manifest.encode()).hexdigest()
    if d.main:
        log.info(f"read {len(texts)} training sentences from {shard_dir}/train ({len(dataset.files)} shard files); "
                 f"vocabulary of {len(tokenizer)} words; {tp.iterations} iterations, batch {tp.batch_size} "
                 f"per process, {d.world} process(es)")
    try:
        return train(config, tokenizer, dataset, collate, tp, models_dir, state_dir, live_dir, data_id, d, log)
    finally:
        if d.world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def main() -> None:
    run(load_params(backgrounds_params.SECTION, train_params.SECTION))


if __name__ == "__main__":
    stage_main("train", main)
