"""One training step (forward + backward + Adam step, batch 1) of the visuomotor model vs a plain
torchvision RetinaNet with the same backbone, anchors and input size, measured in the same run.

    python -m bench.train_step                       # resnet18 and resnet50 at 990 x 540, CPU
    python -m bench.train_step --backbones resnet152 --reps 20 --warmup 3   # e.g. on a GPU
    python -m bench.train_step --profiles cpu-v1 params   # the train stage's own loop on data/shards

--profiles: each profile (`params` = params.yaml; any other name = a recipe of tools.learning,
e.g. `cpu-v1`, the CPU profile before issue 19; `fp32-short`, params.yaml with float32
convolutions) trains with the train stage's own code (loader, crop, losses, grounding, replay,
optimiser) on the workspace's shards in a subprocess, for
--warmup + --reps iterations, `--rounds` times in turn (A B A B: drift falls on both alike);
images/s = batch x timed iterations / their wall time, from the loop's per-step clock.

Per backbone one subprocess builds the baseline, the paper's fusion and the pooled option and
times their steps interleaved (round robin; median), so that load from other processes falls on
all alike. Prints seconds per step, images/s, the ratio to the baseline, parameter counts, the
training state per model (fp32 weights + gradients + Adam moments) and the process's peak memory,
and writes them as JSON to reports/bench/train_step.json (`--json PATH` elsewhere).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

from bench.figures import write_figures

ROOT = Path(__file__).resolve().parents[1]


def build(backbone: str, variant: str, size: tuple[int, int], device):
    """(model, optimiser, step function) for one variant: retinanet | paper | pooled."""
    import torch

    from model.config import ModelConfig, VisuomotorConfig
    from model.network import build_baseline_retinanet, build_model
    from model.training import TrainParams, make_optimizer
    from pipeline.params.all_sections import load_all_params

    torch.manual_seed(0)
    fusion = "pooled" if variant == "pooled" else "paper"
    cfg = ModelConfig(backbone=backbone, input_size=size, vocab_size=200, visuomotor=VisuomotorConfig(fusion=fusion))
    model = (build_baseline_retinanet(cfg) if variant == "retinanet" else build_model(cfg)).to(device).train()
    opt = make_optimizer(model, TrainParams.from_params(load_all_params()["train"]))  # the stage's optimiser
    w, h = size
    image = torch.rand(1, 3, h, w, device=device)
    scale = torch.tensor([w / 990, h / 540, w / 990, h / 540], device=device)
    targets = [
        {
            "boxes": torch.tensor(
                [[100.0, 80.0, 140.0, 125.0], [400.0, 200.0, 450.0, 260.0], [700.0, 300.0, 735.0, 330.0]], device=device
            )
            * scale,
            "labels": torch.tensor([1, 5, 12], device=device),
        }
    ]
    tokens = torch.randint(2, 200, (1, 14), device=device)
    joints = torch.rand(1, 6, device=device)

    def step() -> None:
        if variant == "retinanet":
            total = sum(model(image, targets).values())
        else:
            total = model(image, tokens, tokens != 0, targets, joints)[0]["total"]
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()

    return model, step


def one(backbone: str, variants: list[str], size: tuple[int, int], reps: int, warmup: int, threads: int) -> list[dict]:
    """Build the variants in one process and time their steps interleaved (round robin), so that
    load from other processes falls on all of them alike; median seconds per step."""
    import statistics

    import torch

    from model.network import parameter_count

    torch.set_num_threads(threads)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    built = {v: build(backbone, v, size, device) for v in variants}
    for _ in range(warmup):
        for _, step in built.values():
            step()
    times: dict[str, list[float]] = {v: [] for v in variants}
    for _ in range(reps):
        for v, (_, step) in built.items():
            t0 = time.perf_counter()
            step()
            times[v].append(time.perf_counter() - t0)
    out = []
    for v, (model, _) in built.items():
        sec = statistics.median(times[v])
        trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
        out.append(
            {
                "backbone": backbone,
                "variant": v,
                "sec_per_step": sec,
                "images_per_s": 1 / sec,
                "params_M": parameter_count(model) / 1e6,
                "visuomotor_M": parameter_count(model.visuomotor) / 1e6 if v != "retinanet" else 0.0,
                # weights + gradients + Adam's two moments, fp32
                "state_GiB": 16 * trainable / 2**30,
                "device": "cpu" if device.type == "cpu" else torch.cuda.get_device_name(),
            }
        )
    peak = (
        torch.cuda.max_memory_allocated()
        if device.type == "cuda"
        else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    ) / 2**30
    for r in out:
        r["process_peak_GiB"] = peak
    return out


def profile_params(name: str) -> dict:
    """params.yaml (`params`) or params.yaml with a tools.learning recipe's overrides."""
    from pipeline.params.all_sections import load_all_params
    from tools.learning import RECIPES, apply_overrides

    base = load_all_params()
    if name == "params":
        return base
    if name not in RECIPES:
        raise SystemExit(f"unknown profile {name!r}: params or one of {sorted(RECIPES)}")
    return apply_overrides(base, RECIPES[name][1])


def one_profile(name: str, warmup: int, reps: int, threads: int) -> dict:
    """Train `warmup + reps` iterations of a profile into a temp dir; its throughput."""
    import tempfile

    import torch

    from core.workspace import stage_paths
    from pipeline import train

    torch.set_num_threads(threads)
    params = profile_params(name)
    # train.log_every stays the profile's: a dvclive point every step cost ~0.06 s of a 0.55 s step
    # (issue 19, tenth session), a fixed cost that took more from the faster profiles' ratios
    params["train"] = {**params["train"], "iterations": warmup + reps, "checkpoint_every": 10**6}
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        inputs = stage_paths("train")  # the workspace's data set, as dvc.yaml gives it to the stage
        out = train.run(params, inputs["shards"], t / "models", t / "state", t / "live", inputs["ik_grid"])
    from model.training.precision import resolve_precision

    times = out.step_times
    sec = (times[-1] - times[warmup - 1]) / reps if warmup else (times[-1] - times[0]) / max(1, len(times) - 1)
    tr = params["train"]
    return {
        "profile": name,
        "batch": tr["batch_size"],
        "input_size": tr["input_size"],
        "frame": tr["frame"],
        "pyramid_levels": tr["pyramid_levels"],
        "fpn_channels": tr["fpn_channels"],
        "head_depth": tr["head_depth"],
        "head_tower": tr["head_tower"],
        "padding": tr["language"]["padding"],
        "focal_loss": tr["focal_loss"],
        "precision_scope": tr["precision_scope"],
        "reach": tr["visuomotor"]["reach"],
        "precision": resolve_precision(tr["precision"], torch.device("cpu")),
        "sec_per_step": sec,
        "images_per_s": tr["batch_size"] / sec,
        "peak_rss_GiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 2**30,
    }


def run_profiles(a: argparse.Namespace) -> None:
    import statistics

    import torch

    cap = torch.backends.cpu.get_cpu_capability()
    print(
        f"train stage's loop on data/shards: {a.warmup} warm-up + {a.reps} timed iterations per run, "
        f"{a.rounds} round(s), {a.threads} thread(s), CPU capability {cap}"
    )
    runs: dict[str, list[dict]] = {p: [] for p in a.profiles}
    for r in range(a.rounds):
        for p in a.profiles:
            cmd = [sys.executable, "-m", "bench.train_step", "--one-profile", p, "--reps", str(a.reps)]
            cmd += ["--warmup", str(a.warmup), "--threads", str(a.threads)]
            res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
            if res.returncode != 0:
                raise SystemExit(f"profile {p} failed: {res.stderr.strip().splitlines()[-3:]}")
            row = json.loads(res.stdout.strip().splitlines()[-1])
            runs[p].append(row)
            print(f"  round {r + 1} {p:<10} {row['sec_per_step']:.3f} s/step  {row['images_per_s']:.2f} images/s")
    base = statistics.median(x["images_per_s"] for x in runs[a.profiles[0]])
    rows = []
    head = f"{'profile':<10}{'batch':>6}{'input':>10}{'frame':>7}{'conv':>6}{'s/step':>9}{'img/s':>8}"
    print(head + f"{'x ' + a.profiles[0]:>10}")
    for p in a.profiles:
        r0 = runs[p][0]
        ips = statistics.median(x["images_per_s"] for x in runs[p])
        row = {
            **r0,
            "images_per_s": ips,
            "sec_per_step": r0["batch"] / ips,
            "rounds": [x["images_per_s"] for x in runs[p]],
        }
        row["ratio_to_baseline"] = ips / base
        rows.append(row)
        size = "x".join(map(str, r0["input_size"]))
        print(
            f"{p:<10}{r0['batch']:>6}{size:>10}{r0['frame']:>7}{r0['precision']:>6}{row['sec_per_step']:>9.3f}{ips:>8.2f}"
            f"{ips / base:>9.2f}x"
        )
    figures = {
        "mode": "profiles",
        "baseline": a.profiles[0],
        "cpu_capability": cap,
        "warmup": a.warmup,
        "reps": a.reps,
        "threads": a.threads,
        "statistic": "median over rounds",
        "rows": rows,
    }
    print(f"wrote {write_figures('train_step', figures, a.json)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backbones", nargs="+", default=["resnet18", "resnet50"])
    ap.add_argument("--variants", nargs="+", default=["retinanet", "paper", "pooled"])
    ap.add_argument("--size", nargs=2, type=int, default=[990, 540], metavar=("W", "H"))
    ap.add_argument("--reps", type=int, default=2, help="timed steps per model (a CPU step takes seconds)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="PATH",
        help="where to write the figures (default reports/bench/train_step.json)",
    )
    ap.add_argument("--profiles", nargs="+", help="params profiles to train side by side (the first is the baseline)")
    ap.add_argument("--rounds", type=int, default=2, help="with --profiles: runs per profile, in turn")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("--one-profile", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one_profile:
        print(json.dumps(one_profile(a.one_profile, a.warmup, a.reps, a.threads)))
        return
    if a.profiles:
        run_profiles(a)
        return
    size = (a.size[0], a.size[1])
    if a.one:
        print(json.dumps(one(a.one, a.variants, size, a.reps, a.warmup, a.threads)))
        return
    print(
        f"train step, batch 1, {size[0]} x {size[1]}, {a.warmup} warm-up + {a.reps} timed steps each, "
        f"interleaved, median; {a.threads} thread(s)"
    )
    print(
        f"{'backbone':<11}{'model':<11}{'s/step':>9}{'img/s':>8}{'ratio':>7}{'params M':>10}{'head M':>8}"
        f"{'state GiB':>10}"
    )
    figures = {
        "batch": 1,
        "size": list(size),
        "warmup": a.warmup,
        "reps": a.reps,
        "threads": a.threads,
        "statistic": "median",
        "rows": [],
        "failed": {},
    }
    for backbone in a.backbones:
        cmd = [
            sys.executable,
            "-m",
            "bench.train_step",
            "--one",
            backbone,
            "--variants",
            *a.variants,
            "--size",
            *map(str, size),
            "--reps",
            str(a.reps),
            "--warmup",
            str(a.warmup),
            "--threads",
            str(a.threads),
        ]
        res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if res.returncode != 0:
            print(f"{backbone:<11} failed: {res.stderr.strip().splitlines()[-1:]}")
            figures["failed"][backbone] = "\n".join(res.stderr.strip().splitlines()[-1:])
            continue
        rows = json.loads(res.stdout.strip().splitlines()[-1])
        base = next((r["sec_per_step"] for r in rows if r["variant"] == "retinanet"), None)
        for r in rows:
            ratio = f"{r['sec_per_step'] / base:.2f}x" if base else "-"
            print(
                f"{backbone:<11}{r['variant']:<11}{r['sec_per_step']:>9.3f}{r['images_per_s']:>8.3f}{ratio:>7}"
                f"{r['params_M']:>10.1f}{r['visuomotor_M']:>8.1f}{r['state_GiB']:>10.2f}   {r['device']}"
            )
            figures["rows"].append({**r, "ratio_to_retinanet": r["sec_per_step"] / base if base else None})
        print(
            f"{backbone:<11}peak memory of the process holding all {len(rows)} models: "
            f"{rows[0]['process_peak_GiB']:.2f} GiB",
            flush=True,
        )
    path = write_figures("train_step", figures, a.json)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
