"""Tool: the learning study, one row per training recipe -> reports/learning.md.

    python -m tools.learning list                    # the recipes and what each changes
    python -m tools.learning run RECIPE [RECIPE ...] # train + evaluate each on the workspace's data/shards
    python -m tools.learning record NAME             # record the workspace's `dvc repro` run
                                                     # (models/, metrics/train, reports/)
    python -m tools.learning report                  # reports/learning.md + reports/learning/curves.png

A recipe is params.yaml with a few overrides (`RECIPES`). `run` trains into data/learning/<name>/
(models, resume state: not tracked) and evaluates with the params' `evaluate` section (validation
backgrounds, and the first `evaluate.train_samples` training rows beside them); what a row needs
goes to reports/learning/<name>/: summary.json (recipe, wall times, the figures and the controls),
per_background.csv and the loss curves (dvclive TSVs). `report` tabulates every recorded run.
Runs are sequential: one heavy job at a time.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import shutil
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd

from core.errors import InputError
from core.files import write_json, write_text
from core.log import Stopwatch, get_logger
from pipeline.params.all_sections import load_all_params

TOOL = "learning"
OUT = Path("reports/learning")
WORK = Path("data/learning")

SHORT_EVAL = {"evaluate.max_samples": 600, "evaluate.train_samples": 300}  # the short probes' evaluation
# The CPU profile before issue 19 (landed at ef8b601): the whole image at 496 x 272, P3-P7 with the
# paper's anchors scaled, FPN 128, 4-layer heads, batch 2, the grounded head regressing the joints.
CPU_V1: dict[str, Any] = {
    "train.frame": "image",
    "train.input_size": [496, 272],
    "train.pyramid_levels": 5,
    "train.head_depth": 4,
    "train.fpn_channels": 128,
    "train.batch_size": 2,
    "train.iterations": 3600,
    "train.anchors.sizes": [30, 53, 90, 100, 150],
    "train.anchors.ratios": [0.5, 1.0, 1.5],
    "train.anchors.scales": [1.0, 1.26, 1.587],
    "train.anchors.scale_with_input": True,
    "train.optimizer.lr": 2.0e-4,
    "train.warmup": 200,
    "train.visuomotor.reach": "regress",
}
# name -> (what changes against params.yaml, overrides as dotted keys)
# Issue 19's candidates, each the board crop + cell head at ~10 minutes of training here
R18_384: dict[str, Any] = {
    "train.backbone": "resnet18",
    "train.input_size": [384, 224],
    "train.fpn_channels": 96,
    "train.head_depth": 2,
    "train.anchors.sizes": [12, 24, 48],
}
R10_320: dict[str, Any] = {
    "train.backbone": "resnet10",
    "train.input_size": [320, 192],
    "train.fpn_channels": 64,
    "train.head_depth": 2,
    "train.anchors.sizes": [10, 20, 40],
}
RECIPES: dict[str, tuple[str, dict[str, Any]]] = {
    "r18-384-short": (
        "board crop 384 x 224, resnet18, FPN 96, 2-layer heads, P3-P5, batch 8, cell head; 330 iterations (~10 min)",
        {**R18_384, "train.iterations": 330, "train.warmup": 50, "train.visuomotor.replay_batch": 64, **SHORT_EVAL},
    ),
    "r10-320-regress-short": (
        "r10-320-short with the grounded head regressing the joints (reach: regress) instead of the cell head",
        {**R10_320, "train.visuomotor.reach": "regress", "train.iterations": 750, "train.warmup": 50, **SHORT_EVAL},
    ),
    "r10-320-paper-head-short": (
        "r10-320-short with the paper's visuomotor head (visual + semantic nodes, 900-900 sigmoid MLP, "
        "no grounding, no camera)",
        {
            **R10_320,
            "train.visuomotor.fusion": "paper",
            "train.visuomotor.reach": "regress",
            "train.visuomotor.camera": False,
            "train.visuomotor.hidden": [900, 900],
            "train.loss.ground": 0.0,
            "train.iterations": 750,
            "train.warmup": 50,
            **SHORT_EVAL,
        },
    ),
    "r10-320-short": (
        "board crop 320 x 192, resnet10, FPN 64, 2-layer heads, P3-P5, batch 8, cell head; 750 iterations (~10 min)",
        {**R10_320, "train.iterations": 750, "train.warmup": 50, "train.visuomotor.replay_batch": 64, **SHORT_EVAL},
    ),
    "cpu-v1": ("the CPU profile before issue 19 (whole image, batch 2, regression head)", CPU_V1),
    "fit500": (
        "params.yaml's recipe on the first 500 training samples only (the fitting milestone; reach etc. of "
        "the `train` columns are on those 500)",
        {"train.samples": 500},
    ),
    "grounded-camera-1000": (
        "the CPU profile before issue 19 (cpu-v1), 1000 iterations (13 min)",
        {**CPU_V1, "train.iterations": 1000, "train.warmup": 100, **SHORT_EVAL},
    ),
    "grounded-camera-short": (
        "cpu-v1 (grounded fusion + camera), 300 iterations",
        {**CPU_V1, "train.iterations": 300, "train.warmup": 60, **SHORT_EVAL},
    ),
    "grounded-nocamera-short": (
        "cpu-v1's grounded fusion without the camera input, 300 iterations",
        {**CPU_V1, "train.iterations": 300, "train.warmup": 60, "train.visuomotor.camera": False, **SHORT_EVAL},
    ),
    "pooled-paper-head-short": (
        "the paper's visuomotor head (visual + semantic nodes, 900-900 sigmoid MLP, pyramid "
        "pooled) with cpu-v1's backbone and optimiser, 300 iterations",
        {
            **CPU_V1,
            "train.iterations": 300,
            "train.warmup": 60,
            "train.visuomotor.fusion": "pooled",
            "train.visuomotor.camera": False,
            "train.visuomotor.hidden": [900, 900],
            "train.loss.ground": 0.0,
            **SHORT_EVAL,
        },
    ),
    "paper-recipe-short": (
        "the paper's optimisation (Adam 1e-5, batch 1, BN, plateau, anchors not scaled, "
        "paper head pooled) at cpu-v1's size, 300 iterations",
        {
            **CPU_V1,
            "train.iterations": 300,
            "train.batch_size": 1,
            "train.norm": "auto",
            "train.optimizer": {
                "name": "adam",
                "lr": 1.0e-5,
                "betas": [0.9, 0.999],
                "eps": 1.0e-9,
                "weight_decay": 0.0,
            },
            "train.warmup": 0,
            "train.schedule": "plateau",
            "train.grad_clip": 0.0,
            "train.anchors.scale_with_input": False,
            "train.visuomotor.fusion": "pooled",
            "train.visuomotor.camera": False,
            "train.visuomotor.hidden": [900, 900],
            "train.loss.ground": 0.0,
            "train.smooth_l1_beta": 1.0,
            **SHORT_EVAL,
        },
    ),
}


def apply_overrides(params: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """A deep copy of params with dotted keys set (every key must exist, so a typo fails)."""
    out = copy.deepcopy(dict(params))
    for key, value in overrides.items():
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise InputError("params.yaml", key, f"no section {p!r}")
            node = node[p]
        if parts[-1] not in node:
            raise InputError("params.yaml", key, "no such key")
        node[parts[-1]] = copy.deepcopy(value)
    return out


def headline(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The figures of one evaluated run that a row shows."""
    ctl = metrics["controls"]
    out = {
        "val": metrics.get("val_split")
        or {
            "samples": metrics["samples"],
            "map50": metrics["detection"]["map50"],
            "mse": metrics["visuomotor"]["mse"],
            "constant_mse": ctl["constant_mse"],
            "shuffled_sentence_mse": ctl["shuffled_sentence_mse"],
            "reach_success_rate": metrics["reach"]["success_rate"],
            "wrong_object_rate": metrics["reach"]["wrong_object_rate"],
        }
    }
    if metrics.get("train_split"):
        out["train"] = metrics["train_split"]
    return out


def record(
    name: str,
    what: str,
    overrides: Mapping[str, Any],
    params: Mapping[str, Any],
    models_dir: Path,
    live_dir: Path,
    reports_dir: Path,
    train_seconds: float | None,
    eval_seconds: float | None,
) -> Path:
    """reports/learning/<name>/: summary.json, per_background.csv, the loss curves."""
    out = OUT / name
    out.mkdir(parents=True, exist_ok=True)
    metrics = json.loads((reports_dir / "metrics.json").read_text())
    config = json.loads((models_dir / "config.json").read_text())
    pb = reports_dir / "evaluate" / "per_background.csv"
    if pb.exists():
        shutil.copyfile(pb, out / "per_background.csv")
    curves = live_dir / "plots" / "metrics"
    if curves.is_dir():
        shutil.rmtree(out / "curves", ignore_errors=True)
        shutil.copytree(curves, out / "curves")
    summary = {
        "recipe": name,
        "what": what,
        "overrides": dict(overrides),
        "step": config["step"],
        "train": config["train"],
        "model": config["model"],
        "train_seconds": train_seconds,
        "eval_seconds": eval_seconds,
        "figures": headline(metrics),
        "cpu": cpu_name(),
        "context": metrics.get("context", {}),
        "evaluated": metrics.get("evaluated", {}),
    }
    write_json(out / "summary.json", summary)
    return out


def cpu_name() -> str:
    """The machine a wall time was measured on: the CPU's model and torch's kernel level."""
    import platform

    import torch

    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model} ({torch.backends.cpu.get_cpu_capability()}, {os.cpu_count()} cores)"


def run_recipe(name: str, base: Mapping[str, Any]) -> Path:
    """Train and evaluate one recipe on the workspace's shards; record it."""
    from pipeline import evaluate, train

    if name not in RECIPES:
        raise InputError("tools/learning.py", f"recipe {name!r}", f"unknown; known: {sorted(RECIPES)}")
    what, overrides = RECIPES[name]
    params = apply_overrides(base, overrides)
    work = WORK / name
    shutil.rmtree(work, ignore_errors=True)
    models, state, live, reports = work / "models", work / "state", work / "live", work / "reports"
    t = Stopwatch()
    out = train.run(params, models_dir=models, state_dir=state, live_dir=live)
    train_s = t.seconds
    t = Stopwatch()
    evaluate.run(params, models_dir=models, reports_dir=reports)
    eval_s = t.seconds
    get_logger(TOOL).info("%s: %d iterations in %.0f s, evaluated in %.0f s", name, out.step, train_s, eval_s)
    return record(name, what, overrides, params, models, live, reports, train_s, eval_s)


def _ratio(a: Any, b: Any) -> str:
    return "–" if a is None or b is None or not b else f"{a / b:.2f}"


def _f(v: Any, fmt: str = ".4f") -> str:
    return "–" if v is None else format(v, fmt)


def write_report(out_dir: Path = OUT) -> Path:
    """reports/learning.md and reports/learning/curves.png from every recorded run."""
    runs = []
    for p in sorted(out_dir.glob("*/summary.json")):
        runs.append(json.loads(p.read_text()))
    if not runs:
        raise InputError(out_dir, "runs", "none recorded: `python -m tools.learning run RECIPE` first")
    runs.sort(key=lambda r: r.get("train_seconds") or 0)
    lines = [
        "# Learning from random weights: one row per recipe",
        "",
        "Written by `python -m tools.learning report` from reports/learning/*/summary.json "
        "(runs: `python -m tools.learning run RECIPE`, or `record NAME` for the workspace's `dvc repro`). "
        "Validation = the 3 held-out backgrounds (camera poses never seen in training), the first "
        "`evaluate.max_samples` validation rows; train = the first `evaluate.train_samples` training rows. "
        "MSE on joints min/max-normalised over the training split (the original code's; comparable with the "
        "paper's 0.0347). x const = MSE / constant predictor's; shuffled / model = MSE with every sentence "
        "replaced by another sample's, over the model's own (1 = the sentence is ignored). "
        "Wall times on the 2-core CPU of this machine, shared with other work while measured.",
        "",
        "| recipe | what changed | iterations | images seen | images/s | train wall | CPU | val samples | val MSE "
        "| x const | shuffled / model | mAP@0.5 | reach | wrong obj. | train MSE | train x const "
        "| train shuffled / model | train mAP |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        v, t = r["figures"]["val"], r["figures"].get("train", {})
        wall = r.get("train_seconds")
        seen = int(r["step"]) * int(r["train"]["batch_size"])
        rate = "–" if not wall else f"{seen / wall:.2f}"
        lines.append(
            f"| {r['recipe']} | {r['what']} | {r['step']} | {seen} | {rate} | "
            f"{'–' if wall is None else f'{wall / 60:.1f} min'} | {r.get('cpu', '–')} | "
            f"{v['samples']} | {_f(v['mse'])} | {_ratio(v['mse'], v['constant_mse'])} | "
            f"{_ratio(v['shuffled_sentence_mse'], v['mse'])} | {_f(v['map50'], '.3f')} | "
            f"{_f(v['reach_success_rate'], '.3f')} | {_f(v['wrong_object_rate'], '.3f')} | {_f(t.get('mse'))} | "
            f"{_ratio(t.get('mse'), t.get('constant_mse'))} | {_ratio(t.get('shuffled_sentence_mse'), t.get('mse'))} | "
            f"{_f(t.get('map50'), '.3f')} |"
        )
    oracle = out_dir / "geometry_oracle.json"
    if oracle.exists():
        lines += [
            "",
            "Reference, perfect grounding (`python -m bench.geometry_oracle`): the head's joints MLP fed the "
            "TRUE target box of every sample, trained on the training backgrounds (metadata only, no images):",
            "",
            "| head | MLP input | frame | val MSE | x const | train x const | reach | median distance | cell accuracy "
            "| per val background (x const) | per val background (reach) |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for o in json.loads(oracle.read_text()):
            reach = o.get("per_background_reach_success", {})
            lines.append(
                f"| {o.get('head', 'regress')} | true box {'+ camera rays' if o['camera'] else 'alone'} "
                f"({o['steps']} steps of {o['batch']}) | {o.get('frame', 'image')} | "
                f"{o['val_mse']:.4f} | {o['val_ratio']:.3f} | {o['train_mse'] / o['train_constant_mse']:.3f} | "
                f"{_f(o.get('val_reach_success'), '.3f')} | {_f(o.get('val_median_distance_mm'), '.1f')} mm | "
                f"{_f(o.get('val_cell_accuracy'), '.3f')} | "
                + ", ".join(f"{k} {v:.3f}" for k, v in o["per_background"].items())
                + " | "
                + ", ".join(f"{k} {v:.2f}" for k, v in reach.items())
                + " |"
            )
    lines += [
        "",
        "Targets (issue: validation, a run of at most 60 min): val MSE <= 0.5 x const; shuffled / model "
        ">= 1.5; mAP@0.5 >= 0.5; reach >= 0.5, wrong object <= 0.25; fitting (500 training samples): "
        "train x const <= 0.25 and shuffled / model >= 2.",
        "",
        "## Per background",
        "",
    ]
    for r in runs:
        pb = out_dir / r["recipe"] / "per_background.csv"
        if not pb.exists():
            continue
        df = pd.read_csv(pb)
        lines += [
            f"### {r['recipe']}",
            "",
            "| split | background | samples | MSE | x const | shuffled / model | mAP@0.5 | reach | wrong obj. |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for row in df.to_dict("records"):
            lines.append(
                f"| {row['split']} | {row['background_id']} | {row['samples']} | {row['mse']:.4f} | "
                f"{_ratio(row['mse'], row['constant_mse'])} | {_ratio(row['shuffled_mse'], row['mse'])} | "
                f"{_f(None if pd.isna(row['map50']) else row['map50'], '.3f')} | {row['reach_success']:.3f} | "
                f"{row['wrong_object']:.3f} |"
            )
        lines.append("")
    findings = out_dir / "findings.md"
    if findings.exists():  # the team's reading of the rows above, written by hand
        lines += ["## What the rows say", "", findings.read_text().strip(), ""]
    fig = plot_curves(runs, out_dir / "curves.png")
    if fig is not None:
        lines += ["## Learning curves", "", f"![training losses](learning/{fig.name})", ""]
    path = out_dir.parent / "learning.md"
    write_text(path, "\n".join(lines) + "\n")
    return path


def plot_curves(runs: list[dict[str, Any]], path: Path) -> Path | None:
    """Training losses (dvclive means) of every run: one panel per loss."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = ("vis", "cell", "ground", "cls", "reg")
    fig, axes = plt.subplots(1, len(keys), figsize=(4.0 * len(keys), 3.6))
    cmap = plt.get_cmap("tab20")
    drawn = False
    handles: dict[str, Any] = {}
    for i, r in enumerate(runs):  # a recipe keeps its colour in every panel
        colour = cmap(i % cmap.N)
        for ax, k in zip(axes, keys):
            tsv = OUT / r["recipe"] / "curves" / "train" / "loss" / f"{k}.tsv"
            if tsv.exists():
                df = pd.read_csv(tsv, sep="\t")
                (line,) = ax.plot(df["step"], df.iloc[:, -1], label=r["recipe"], lw=1.2, color=colour)
                handles.setdefault(r["recipe"], line)
                drawn = True
    titles = {"vis": "joints MSE", "cell": "cell cross-entropy", "ground": "grounding loss"}
    for ax, k in zip(axes, keys):
        ax.set_title({**titles, "cls": "focal loss", "reg": "smooth L1"}[k])
        ax.set_xlabel("iteration")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=min(5, max(1, len(handles))), fontsize=7)
    fig.tight_layout(rect=(0, 0.06 + 0.03 * (len(handles) // 5), 1, 1))
    if not drawn:
        plt.close(fig)
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.learning", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list")
    r = sub.add_parser("run")
    r.add_argument("recipes", nargs="+")
    rec = sub.add_parser("record")
    rec.add_argument("name")
    rec.add_argument("--what", default="params.yaml as it is, through `dvc repro` (the README's first command)")
    rec.add_argument("--train-seconds", type=float, default=None)
    sub.add_parser("report")
    a = ap.parse_args(argv)
    log = get_logger(TOOL)
    try:
        if a.cmd == "list":
            for k, (what, ov) in RECIPES.items():
                print(f"{k}: {what}\n    {json.dumps(ov)}")
        elif a.cmd == "run":
            base = load_all_params()
            for name in a.recipes:
                log.info("wrote %s", run_recipe(name, base))
            log.info("wrote %s", write_report())
        elif a.cmd == "record":
            log.info(
                "wrote %s",
                record(
                    a.name,
                    a.what,
                    {},
                    load_all_params(),
                    Path("models"),
                    Path("metrics/train"),
                    Path("reports"),
                    a.train_seconds,
                    None,
                ),
            )
            log.info("wrote %s", write_report())
        else:
            log.info("wrote %s", write_report())
    except InputError as e:
        log.error(str(e))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
