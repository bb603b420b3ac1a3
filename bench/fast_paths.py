"""The model's CPU fast paths on and off: one training step (forward, backward, clip, AdamW) of a
profile's model on real batches, steps of the two interleaved in one process.

    python -m bench.fast_paths                       # params.yaml: 5 warm-up + 30 timed pairs
    python -m bench.fast_paths --profile cpu-v1 --pairs 20

The fast paths, each with the same bits as what it replaces: model/transform.py's batched
transform (no identity resize, one normalisation of the batch) for torchvision's per-image one,
and model/pooling.py's stem for torchvision's ReLU then nn.MaxPool2d: the max-pool first, in
channels-last, then the ReLU on its quarter of the activations. Both models start from the
same weights and see the same batches and RNG draws; every step's losses must be bit-equal, or
the bench stops. Pairs alternate their order (A B, B A, ...), so drift of a shared machine falls on
both alike; prints each one's median milliseconds a step and the median of the pairs' ratios. The
batches are drawn before timing (the DataLoader's decoding is not in it). Writes JSON to
reports/bench/fast_paths.json (`--json PATH` elsewhere), with the CPU's capability.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path
from typing import Any, cast

from bench.figures import run_cli, write_figures


def plain(model: Any) -> Any:
    """`model` with torchvision's transform and stem (ReLU, then nn.MaxPool2d) in place of the fast
    paths."""
    from torch import nn
    from torchvision.models.detection.transform import GeneralizedRCNNTransform

    from model.pooling import StemPoolReLU

    t = model.transform
    w, h = t.fixed_size
    model.transform = GeneralizedRCNNTransform(
        h, max(w, h), t.image_mean, t.image_std, size_divisible=t.size_divisible, fixed_size=(w, h)
    )
    body = model.backbone.body
    if hasattr(body, "maxpool") and isinstance(body.maxpool, StemPoolReLU):
        m = body.maxpool.pool
        body.relu = nn.ReLU(inplace=True)  # torchvision's stem: ReLU, then the max-pool
        body.maxpool = nn.MaxPool2d(m.kernel_size, m.stride, m.padding)
    return model


def setup(profile: str, batches: int) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(the models, optimisers and settings of both variants, `batches` real training batches)."""
    import torch

    from bench.train_step import profile_params
    from core.workspace import stage_paths
    from datagen.shards.inputs import cell_joints
    from model.batch import collate
    from model.config import config_from_params
    from model.data import sentences
    from model.grounding import GroundedReachHead
    from model.network import build_model
    from model.training import TrainParams, make_optimizer
    from model.training.batches import to_device
    from model.training.loop import build_tokenizer, training_dataset
    from model.training.precision import autocast_dtype, resolve_precision

    params = profile_params(profile)
    section = params["train"]
    settings = TrainParams.from_params(section)
    paths = stage_paths("train")
    shards = paths["shards"]
    tokenizer = build_tokenizer(sentences(shards, "train"), int(section["language"]["max_tokens"]), shards / "train")
    dataset = training_dataset(params, shards, tokenizer)
    config = config_from_params(
        section, vocab_size=len(tokenizer), image_size=dataset.image_size, board=params["backgrounds"]["board"]
    )
    grid = (config.board.squares, config.board.levels)
    items = iter(dataset)
    drawn = [collate([next(items) for _ in range(settings.batch_size)]) for _ in range(batches)]
    inputs = [to_device(b, torch.device("cpu"), grid) for b in drawn]
    precision = resolve_precision(settings.precision, torch.device("cpu"))
    variants: dict[str, Any] = {}
    for name in ("torchvision", "fast"):
        torch.manual_seed(0)
        model = build_model(config)
        if name == "torchvision":
            plain(model)
        model.set_training_precision(autocast_dtype(precision), settings.precision_scope)
        if config.visuomotor.reach == "cell":
            lower, upper = dataset.joint_lower, dataset.joint_upper
            joints = torch.from_numpy(cell_joints(paths["ik_grid"], *grid, lower, upper))
            cast(GroundedReachHead, model.visuomotor).set_cell_joints(joints)
        variants[name] = {"model": model.train(), "opt": make_optimizer(model, settings)}
    variants["settings"], variants["precision"] = settings, precision
    return variants, inputs


def step(v: dict[str, Any], x: dict[str, Any], clip: float, seed: int) -> tuple[float, dict[str, Any]]:
    """One training step as the train stage's loop takes it; (seconds, losses)."""
    import torch
    from torch import nn

    model, opt = v["model"], v["opt"]
    torch.manual_seed(seed)  # both variants draw the same dropout masks
    t0 = time.perf_counter()
    losses, _ = model(**x)
    opt.zero_grad(set_to_none=True)
    losses["total"].backward()
    if clip > 0:
        nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], clip)
    opt.step()
    return time.perf_counter() - t0, {k: v.detach().clone() for k, v in losses.items()}


def measure(profile: str, warmup: int, pairs: int, batches: int, threads: int) -> dict[str, Any]:
    """Both variants' step times, interleaved; stops at the first step whose losses differ."""
    import torch

    torch.set_num_threads(threads)
    variants, inputs = setup(profile, batches)
    clip = variants["settings"].grad_clip
    times: dict[str, list[float]] = {"torchvision": [], "fast": []}
    ratios = []
    for i in range(warmup + pairs):
        order = ("torchvision", "fast") if i % 2 == 0 else ("fast", "torchvision")
        got = {n: step(variants[n], inputs[i % len(inputs)], clip, seed=i) for n in order}
        for k in got["fast"][1]:
            if not torch.equal(got["fast"][1][k], got["torchvision"][1][k]):
                raise SystemExit(f"step {i + 1}: loss {k!r} differs between the fast paths and torchvision's")
        if i >= warmup:
            for n in order:
                times[n].append(got[n][0])
            ratios.append(got["torchvision"][0] / got["fast"][0])
    batch = variants["settings"].batch_size
    rows = {
        n: {"ms_per_step": 1e3 * statistics.median(t), "images_per_s": batch / statistics.median(t)}
        for n, t in times.items()
    }
    return {
        "profile": profile,
        "precision": variants["precision"],
        "batch": batch,
        "warmup": warmup,
        "pairs": pairs,
        "threads": threads,
        "variants": rows,
        "speedup_median_of_pairs": statistics.median(ratios),
        "speedup_quartiles": statistics.quantiles(ratios, n=4) if len(ratios) > 1 else None,
        "losses_bit_equal_steps": warmup + pairs,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="params", help="params (params.yaml) or a tools.learning recipe")
    ap.add_argument("--warmup", type=int, default=5, help="pairs of steps before the timed ones")
    ap.add_argument("--pairs", type=int, default=30, help="timed pairs of steps")
    ap.add_argument("--batches", type=int, default=4, help="real batches drawn, cycled through")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--json", type=Path, default=None, metavar="PATH", help="default reports/bench/fast_paths.json")
    a = ap.parse_args()
    if a.pairs < 1 or a.batches < 1 or a.warmup < 0:
        raise SystemExit("--pairs and --batches must be >= 1, --warmup >= 0")

    import torch

    cap = torch.backends.cpu.get_cpu_capability()
    f = measure(a.profile, a.warmup, a.pairs, a.batches, a.threads)
    f["cpu_capability"] = cap
    print(
        f"{a.profile}: batch {f['batch']}, convolutions in {f['precision']}, {a.threads} thread(s), CPU capability "
        f"{cap}; {a.pairs} timed pairs after {a.warmup}; losses bit-equal at all {f['losses_bit_equal_steps']} steps"
    )
    for n, r in f["variants"].items():
        print(f"  {n:<12}{r['ms_per_step']:>8.1f} ms a step{r['images_per_s']:>8.2f} images/s")
    q = f["speedup_quartiles"]
    spread = f" (quartiles {q[0]:.3f}-{q[2]:.3f})" if q else ""
    print(f"fast paths: {f['speedup_median_of_pairs']:.3f} x torchvision's, median of the pairs{spread}")
    print(f"wrote {write_figures('fast_paths', f, a.json)}")


if __name__ == "__main__":
    raise SystemExit(run_cli(main))
