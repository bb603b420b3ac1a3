"""One recorded run of a recipe: train and evaluate it into data/learning/<name>/, and keep what a
report row needs in reports/learning/<name>/ (summary.json, per_background.csv, the loss curves)."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from core.errors import InputError
from core.files import write_json
from core.log import Stopwatch, get_logger
from core.workspace import stage_paths
from tools.learning.recipes import RECIPES, apply_overrides

TOOL = "learning"
OUT = Path("reports/learning")
WORK = Path("data/learning")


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
        raise InputError("tools/learning/recipes.py", f"recipe {name!r}", f"unknown; known: {sorted(RECIPES)}")
    what, overrides = RECIPES[name]
    params = apply_overrides(base, overrides)
    work = WORK / name
    shutil.rmtree(work, ignore_errors=True)
    models, state, live, reports = work / "models", work / "state", work / "live", work / "reports"
    t = Stopwatch()
    inputs = stage_paths("train")  # the workspace's data, as dvc.yaml gives it to the stages
    out = train.run(params, inputs["shards"], models, state, live, inputs["ik_grid"])
    train_s = t.seconds
    t = Stopwatch()
    inputs = stage_paths("evaluate")
    evaluate.run(params, inputs["shards"], models, inputs["etr"], inputs["ik"], inputs["calibration"], reports)
    eval_s = t.seconds
    get_logger(TOOL).info("%s: %d iterations in %.0f s, evaluated in %.0f s", name, out.step, train_s, eval_s)
    return record(name, what, overrides, params, models, live, reports, train_s, eval_s)
