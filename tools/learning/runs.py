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
            "wrong_object_kinds": metrics["reach"].get("wrong_object_kinds"),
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
    wall_from_step: int = 0,
) -> Path:
    """reports/learning/<name>/: summary.json, per_background.csv, the loss curves.
    `wall_from_step`: the step `train_seconds` counts from (a run resumed from its own state
    measured only its resumed part)."""
    for needed in (reports_dir / "metrics.json", models_dir / "config.json"):
        if not needed.is_file():
            raise InputError(needed, f"record {name}", "missing: the run to record is the workspace's `dvc repro`")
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
        "wall_from_step": wall_from_step,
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


def run_recipe(name: str, base: Mapping[str, Any], resume_from: str | None = None) -> Path:
    """Train and evaluate one recipe on the workspace's shards; record it. `resume_from`: start
    from that recorded run's resume state (the train stage resumes where its fingerprint matches,
    e.g. the same training with another `train.refit`, or the run itself after an interruption);
    the row's train wall time adds that run's."""
    from pipeline import evaluate, train

    if name not in RECIPES:
        raise InputError("tools/learning/recipes.py", f"recipe {name!r}", f"unknown; known: {sorted(RECIPES)}")
    what, overrides = RECIPES[name]
    params = apply_overrides(base, overrides)
    work = WORK / name
    models, state, live, reports = work / "models", work / "state", work / "live", work / "reports"
    earlier = None
    if resume_from is not None:
        source = WORK / resume_from / "state"
        if not (source / "state.pt").is_file():
            raise InputError(source, "state.pt", f"no resume state of {resume_from!r} to start from")
        earlier = json.loads((OUT / resume_from / "summary.json").read_text()) if resume_from != name else None
        if resume_from != name:
            shutil.rmtree(work, ignore_errors=True)
            shutil.copytree(source, state)
    else:
        shutil.rmtree(work, ignore_errors=True)
    t = Stopwatch()
    inputs = stage_paths("train")  # the workspace's data, as dvc.yaml gives it to the stages
    out = train.run(params, inputs["shards"], models, state, live, inputs["ik_grid"])
    train_s = t.seconds
    t = Stopwatch()
    inputs = stage_paths("evaluate")
    evaluate.run(params, inputs["shards"], models, inputs["etr"], inputs["ik"], inputs["calibration"], reports)
    eval_s = t.seconds
    log = get_logger(TOOL)
    log.info(
        "%s: %d iterations (resumed from %d) in %.0f s, evaluated in %.0f s",
        *(name, out.step, out.resumed_from, train_s, eval_s),
    )
    wall_from = 0
    if earlier is not None and out.resumed_from:
        train_s += float(earlier.get("train_seconds") or 0.0)
        what = f"{what} (resumed from {resume_from}'s state at step {out.resumed_from}: its train wall time included)"
    elif out.resumed_from:  # its own interrupted run: no wall time of the first part was recorded
        wall_from = out.resumed_from
        what = f"{what} (resumed from its own state at step {out.resumed_from}: train wall and images/s of the rest)"
    return record(name, what, overrides, params, models, live, reports, train_s, eval_s, wall_from)
