"""What the data path costs a training step: the train stage's own loop, its batches alternating
between the loader's and the last one drawn again.

    python -m bench.loader_cost                       # params.yaml: 240 iterations, phases of 10
    python -m bench.loader_cost --profile cpu-v1 --iterations 120

Three kinds of phase: `loader`, each step draws its batch as the stage does (from the DataLoader
worker, which reads, decodes, crops and collates the next batches on the same cores);
`repeat_drawing`, the step trains on the last loader batch again while a batch is drawn from the
loader and dropped (the worker as busy as in `loader`); `repeat`, the last batch again without
drawing (the worker idle, its prefetch queue full). repeat_drawing - repeat is the worker's cost
to the step beside it (its CPU time and its contention with the step's threads); loader -
repeat_drawing what a new batch costs against the same one again (its arrival, new tensors, the
data-dependent parts of the losses). Phases of `--phase` steps cycle in one run, so drift of a
shared machine falls on all alike; the first two steps of each phase are left out (the worker
refilling its queue). The training itself is a throw-away (temp dir, no
refit). Writes JSON to reports/bench/loader_cost.json (`--json PATH` elsewhere).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from bench.figures import run_cli, write_figures

KINDS = ("loader", "repeat_drawing", "repeat")


@contextlib.contextmanager
def alternating_batches(phase: int, kinds: list[str]) -> Iterator[None]:
    """Make the train loop's Batches cycle through KINDS in phases of `phase` draws: the loader's
    batch; the last batch again while the loader's is drawn and dropped; the last batch again
    without drawing. `kinds` gets each draw's kind."""
    from model.training import loop

    draw = loop.Batches.__next__
    last: list[Any] = []

    def next_batch(self: Any) -> dict[str, Any]:
        kind = KINDS[(len(kinds) // phase) % len(KINDS)] if last else "loader"
        kinds.append(kind)
        if kind == "repeat":
            return last[0]
        batch = draw(self)
        if kind == "loader":
            last[:] = [batch]
            return batch
        return last[0]

    loop.Batches.__next__ = next_batch  # type: ignore[method-assign]
    try:
        yield
    finally:
        loop.Batches.__next__ = draw  # type: ignore[method-assign]


def step_times_by_kind(times: list[float], kinds: list[str], phase: int, skip: int) -> dict[str, list[float]]:
    """Step durations by kind: step i (times[i - 1] -> times[i]) trained on draw i; the first
    `skip` steps of the run and the first two of each phase are left out."""
    out: dict[str, list[float]] = {k: [] for k in KINDS}
    for i in range(max(1, skip), len(times)):
        if i % phase in (0, 1):
            continue
        out[kinds[i]].append(times[i] - times[i - 1])
    return out


def measure(profile: str, iterations: int, phase: int, skip: int, threads: int) -> dict[str, Any]:
    import torch

    from bench.train_step import profile_params
    from core.workspace import stage_paths
    from pipeline import train

    torch.set_num_threads(threads)
    params = profile_params(profile)
    tr = params["train"]
    params["train"] = {
        **tr,
        "iterations": iterations,
        "checkpoint_every": 10**6,
        "refit": {**tr["refit"], "steps": 0, "support": False},
    }
    kinds: list[str] = []
    with tempfile.TemporaryDirectory() as tmp, alternating_batches(phase, kinds):
        t = Path(tmp)
        inputs = stage_paths("train")
        out = train.run(params, inputs["shards"], t / "models", t / "state", t / "live", inputs["ik_grid"])
    steps = step_times_by_kind(out.step_times, kinds, phase, skip)
    if not all(steps.values()):
        raise SystemExit(f"{iterations} iterations in phases of {phase} leave no steps of some kind: run more")
    med = {k: statistics.median(v) for k, v in steps.items()}
    batch = int(tr["batch_size"])
    return {
        "profile": profile,
        "batch": batch,
        "workers": int(tr["workers"]),
        "iterations": iterations,
        "phase": phase,
        "threads": threads,
        "steps": {k: len(v) for k, v in steps.items()},
        "ms_per_step": {k: 1e3 * v for k, v in med.items()},
        # the worker decoding beside the step (the same repeated batch, drawn or not)
        "worker_ms_per_step": 1e3 * (med["repeat_drawing"] - med["repeat"]),
        # a new batch against the same one again (both with the worker decoding)
        "new_batch_ms_per_step": 1e3 * (med["loader"] - med["repeat_drawing"]),
        "data_path_ms_per_step": 1e3 * (med["loader"] - med["repeat"]),
        "data_path_share": (med["loader"] - med["repeat"]) / med["loader"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="params", help="params (params.yaml) or a tools.learning recipe")
    ap.add_argument("--iterations", type=int, default=240)
    ap.add_argument("--phase", type=int, default=10, help="steps per phase (>= 4)")
    ap.add_argument("--skip", type=int, default=20, help="first steps left out (start-up)")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--json", type=Path, default=None, metavar="PATH", help="default reports/bench/loader_cost.json")
    a = ap.parse_args()
    if a.phase < 4 or a.iterations < 1:
        raise SystemExit("--phase must be >= 4 and --iterations >= 1")

    import torch

    f = measure(a.profile, a.iterations, a.phase, a.skip, a.threads)
    f["cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    ms = f["ms_per_step"]
    n = f["steps"]
    print(
        f"{a.profile}: batch {f['batch']}, {f['workers']} loader worker(s), {a.threads} thread(s), CPU capability "
        f"{f['cpu_capability']}; median ms a step over {n['loader']} / {n['repeat_drawing']} / {n['repeat']} steps"
    )
    print(f"  the loader's batch                              {ms['loader']:>8.1f}")
    print(f"  the last batch again, the loader's drawn beside {ms['repeat_drawing']:>8.1f}")
    print(f"  the last batch again, the loader idle           {ms['repeat']:>8.1f}")
    print(
        f"the data path: {f['data_path_ms_per_step']:.1f} ms a step ({100 * f['data_path_share']:.1f} %): the worker "
        f"beside the step {f['worker_ms_per_step']:.1f} ms, a new batch against a repeated one "
        f"{f['new_batch_ms_per_step']:.1f} ms"
    )
    print(f"wrote {write_figures('loader_cost', f, a.json)}")


if __name__ == "__main__":
    raise SystemExit(run_cli(main))
