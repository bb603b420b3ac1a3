"""Where a CPU training step's time goes: the train stage's own loop under torch.profiler, each
operator's own (self) time summed into kinds (convolution forward / backward, normalisation,
pooling, matrix products, ...) per step, and the convolutions' forward rate in GFLOP/s.

    python -m bench.step_profile                        # params.yaml: 6 warm-up + 10 profiled steps
    python -m bench.step_profile --profile cpu-v1 --steps 10 --json reports/bench/step_profile_v1.json

--profile: `params` (params.yaml) or any recipe of tools.learning, as in `bench.train_step --profiles`.
The loop trains on the workspace's shards (data/shards, from `dvc repro shards`) in a temporary
directory; the profiler advances once per batch the loop draws, so a profiled step is one of the
loop's own iterations (loader wait, forward, backward, clip, optimiser, logging). Only the
main process is profiled: the DataLoader worker's decoding shows as the loop's wait for a batch.
The profiler's own overhead makes a profiled step ~10-20 % slower than `bench.train_step` reports;
read the shares, and take speed figures from that bench. Writes the figures as JSON to
reports/bench/step_profile.json (`--json PATH` elsewhere), with the CPU's capability.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.figures import run_cli, write_figures

# (kind, substrings of an operator's name), first match wins: backward before forward, since
# "aten::convolution_backward" also names a convolution.
KINDS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("convolution backward", ("convolution_backward", "conv2d_backward", "ConvolutionBackward")),
    ("convolution forward", ("conv",)),
    ("normalisation", ("group_norm", "batch_norm", "layer_norm")),
    ("pooling", ("pool",)),
    ("matrix products", ("aten::mm", "aten::bmm", "aten::addmm", "aten::matmul", "aten::linear")),
    ("activations", ("threshold", "relu", "clamp_min", "sigmoid", "gelu", "softmax")),
    ("upsampling", ("upsample",)),
    ("optimiser", ("adam", "Optimizer", "foreach", "clip_grad", "linalg_vector_norm")),
    ("waiting for a batch", ("enumerate(DataLoader)",)),
    ("copies and layout", ("copy_", "_to_copy", "contiguous", "clone", "cat", "stack")),
    ("loop's Python and dispatch", ("ProfilerStep",)),
)
OTHER = "other (elementwise, indexing, matching, losses)"


def kind_of(name: str) -> str:
    """The kind an operator's self time counts to."""
    for kind, keys in KINDS:
        if any(k in name for k in keys):
            return kind
    return OTHER


@dataclass(frozen=True)
class OpTime:
    """One operator at one input shape, summed over the profiled steps."""

    name: str
    shapes: str
    self_us: float
    total_us: float
    calls: int
    flops: int


def summarise(ops: Iterable[OpTime], steps: int, top: int = 15) -> dict[str, Any]:
    """Per step: milliseconds and share of self time by kind, the convolutions' forward GFLOP/s
    (aten::conv2d's FLOP count over its total time), and the `top` operator-shape pairs."""
    ops = list(ops)
    if steps <= 0:
        raise ValueError(f"steps must be positive, not {steps}")
    total = sum(o.self_us for o in ops)
    by_kind: dict[str, float] = {}
    for o in ops:
        k = kind_of(o.name)
        by_kind[k] = by_kind.get(k, 0.0) + o.self_us
    kinds = [
        {"kind": k, "ms_per_step": us / steps / 1e3, "share": us / total if total else 0.0}
        for k, us in sorted(by_kind.items(), key=lambda kv: -kv[1])
    ]
    conv2d = [o for o in ops if o.name == "aten::conv2d"]
    conv_us = sum(o.total_us for o in conv2d)
    conv_flops = sum(o.flops for o in conv2d)
    backward_us = by_kind.get("convolution backward", 0.0)
    return {
        "ms_per_step": total / steps / 1e3,
        "kinds": kinds,
        "conv_forward": {
            "gflop_per_step": conv_flops / steps / 1e9,
            "ms_per_step": conv_us / steps / 1e3,
            "gflop_per_s": conv_flops / (conv_us * 1e3) if conv_us else None,
            "backward_over_forward": backward_us / conv_us if conv_us else None,
        },
        "top_ops": [
            {
                "name": o.name,
                "shapes": o.shapes,
                "ms_per_step": o.self_us / steps / 1e3,
                "calls_per_step": o.calls / steps,
            }
            for o in sorted(ops, key=lambda o: -o.self_us)[:top]
        ],
    }


@contextlib.contextmanager
def stepping_at_each_batch(prof: Any) -> Iterator[None]:
    """Advance `prof` each time the train loop draws a batch (model.training.loop's Batches)."""
    from model.training import loop

    draw = loop.Batches.__next__

    def next_batch(self: Any) -> dict[str, Any]:
        prof.step()
        return draw(self)

    loop.Batches.__next__ = next_batch  # type: ignore[method-assign]
    try:
        yield
    finally:
        loop.Batches.__next__ = draw  # type: ignore[method-assign]


def profile_loop(name: str, warmup: int, steps: int, threads: int) -> tuple[list[OpTime], float, str]:
    """(operators of the `steps` profiled iterations, the loop's own seconds per step over them,
    the training precision) for a profile trained `warmup + steps` iterations in a temp dir."""
    import torch
    from torch.profiler import ProfilerActivity, profile, schedule

    from bench.train_step import profile_params
    from core.workspace import stage_paths
    from model.training.precision import resolve_precision
    from pipeline import train

    torch.set_num_threads(threads)
    params = profile_params(name)
    # one iteration more than profiled: its draw closes the profiler's window (else the window would
    # run on through the refit and the writing of models/); no refit, which only costs time here
    tr = params["train"]
    params["train"] = {
        **tr,
        "iterations": warmup + steps + 1,
        "checkpoint_every": 10**6,
        "refit": {**tr["refit"], "steps": 0, "support": False},
    }
    # profiler step k is the loop's iteration k (step 0: the build before the first draw)
    plan = schedule(wait=1, warmup=warmup, active=steps, repeat=1)
    prof = profile(activities=[ProfilerActivity.CPU], schedule=plan, record_shapes=True, with_flops=True)
    with tempfile.TemporaryDirectory() as tmp, stepping_at_each_batch(prof):
        t = Path(tmp)
        inputs = stage_paths("train")
        prof.start()
        try:
            out = train.run(params, inputs["shards"], t / "models", t / "state", t / "live", inputs["ik_grid"])
        finally:
            prof.stop()
    ops = [
        OpTime(e.key, str(e.input_shapes), e.self_cpu_time_total, e.cpu_time_total, e.count, e.flops or 0)
        for e in prof.key_averages(group_by_input_shape=True)
    ]
    times = out.step_times  # the loop's clock after each iteration; the profiled ones end at times[-2]
    sec = (times[-2] - times[-steps - 2]) / steps
    return ops, sec, resolve_precision(params["train"]["precision"], torch.device("cpu"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="params", help="params (params.yaml) or a tools.learning recipe")
    ap.add_argument("--warmup", type=int, default=6, help="iterations before the profiled ones (>= 1)")
    ap.add_argument("--steps", type=int, default=10, help="profiled iterations")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--top", type=int, default=15, help="operator-shape pairs listed")
    ap.add_argument("--json", type=Path, default=None, metavar="PATH", help="default reports/bench/step_profile.json")
    a = ap.parse_args()
    if a.warmup < 1 or a.steps < 1:
        raise SystemExit("--warmup and --steps must be >= 1")

    import torch

    cap = torch.backends.cpu.get_cpu_capability()
    ops, sec, precision = profile_loop(a.profile, a.warmup, a.steps, a.threads)
    s = summarise(ops, a.steps, a.top)
    print(
        f"{a.profile}: {a.steps} profiled steps after {a.warmup} warm-up, {a.threads} thread(s), CPU capability "
        f"{cap}, convolutions in {precision}: {sec:.3f} s a step by the loop's clock (profiled), "
        f"{s['ms_per_step']:.0f} ms of operator self time"
    )
    for k in s["kinds"]:
        print(f"  {k['kind']:<48}{k['ms_per_step']:>8.1f} ms{100 * k['share']:>7.1f} %")
    c = s["conv_forward"]
    if c["gflop_per_s"]:
        print(
            f"convolution forward: {c['gflop_per_step']:.1f} GFLOP a step in {c['ms_per_step']:.0f} ms = "
            f"{c['gflop_per_s']:.0f} GFLOP/s; backward {c['backward_over_forward']:.2f} x its time"
        )
    print("top operators by self time (ms a step, calls a step, input shapes):")
    for o in s["top_ops"]:
        print(f"  {o['ms_per_step']:>7.1f} {o['calls_per_step']:>5.1f}  {o['name']:<34} {o['shapes'][:90]}")
    figures = {
        "profile": a.profile,
        "cpu_capability": cap,
        "precision": precision,
        "threads": a.threads,
        "warmup": a.warmup,
        "steps": a.steps,
        "sec_per_step_profiled": sec,
        **s,
    }
    print(f"wrote {write_figures('step_profile', figures, a.json)}")


if __name__ == "__main__":
    raise SystemExit(run_cli(main))
