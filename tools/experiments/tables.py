"""The studies' tables from their experiments: reports/ablation.md (Fig. 9) and
reports/backbones.md (Table II), ours as mean +- sample std over the seeds beside the paper's."""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from core.errors import InputError
from core.files import write_text
from core.log import get_logger
from evaluation.paper import PAPER_ABLATION_MSE, PAPER_BACKBONE_MAP
from tools.experiments.exp_show import ExpResult, flatten
from tools.experiments.studies import ABLATION_ROWS, BACKBONES, STAGE, STUDY_PREFIX, plain_number

EVAL_METRICS = "reports/metrics.json"
TRAIN_METRICS = "metrics/train/metrics.json"
# The auxiliary training losses at the end of the paper's runs (specs/paper.md): FL, SL1.
PAPER_AUX_LOSS: dict[str, tuple[float | None, float | None]] = {
    "classification only": (0.3139, None),
    "no auxiliary task": (None, None),
    "classification + regression": (0.3666, 0.6912),
    "regression only": (None, 0.5995),
}
SETTINGS = ("subset", "train.backbone", "train.iterations", "train.input_size", "train.pretrained")
PAPER_SOURCE = "Kerzel et al., IEEE TCDS 2020 (specs/paper.md)"


def mean_std(values: Sequence[float]) -> str:
    """'m +- s' with the sample std over runs; one run has no std."""
    if not values:
        return "-"
    m = statistics.fmean(values)
    return f"{m:.4f} +- {statistics.stdev(values):.4f}" if len(values) > 1 else f"{m:.4f} (1 run)"


def _num(metrics: Mapping[str, Mapping[str, Any]], path: str, key: str) -> float | None:
    v = flatten(metrics.get(path) or {}).get(key)
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None


def _study_runs(results: Sequence[ExpResult], study: str, log: Any) -> list[ExpResult]:
    """The study's finished experiments (by name prefix); one per (name), newest first."""
    prefix = STUDY_PREFIX[study] + "-"
    runs: dict[str, ExpResult] = {}
    for e in sorted(results, key=lambda e: e.timestamp, reverse=True):
        if not e.name.startswith(prefix):
            continue
        if e.state != "success":
            log.info(f"skipped {e.name}: {e.state}")
        elif e.name in runs:
            log.info(f"skipped {e.name} ({e.rev[:7]}): an older run of a name already counted")
        else:
            runs[e.name] = e
    return list(runs.values())


def _settings(runs: Sequence[ExpResult], keys: Sequence[str]) -> str:
    parts = []
    for k in keys:
        vals = sorted({json.dumps(r.params.get(k)) for r in runs})
        parts.append(f"`{k}` = {', '.join(vals)}")
    return "; ".join(parts)


def ablation_table(results: Sequence[ExpResult]) -> str:
    """reports/ablation.md: Fig. 9's rows, validation MSE and the auxiliary losses at the end."""
    log = get_logger(STAGE)
    runs = _study_runs(results, "ablation", log)
    with_eval = [r for r in runs if _num(r.metrics, EVAL_METRICS, "visuomotor.mse") is not None]
    use_eval = bool(with_eval) and len(with_eval) == len(runs)
    if runs and not use_eval:
        log.info(f"{len(runs) - len(with_eval)} run(s) without {EVAL_METRICS}: the table shows the training MSE")
    lines = ["# Visuomotor ablation (the paper's Fig. 9)", ""]
    if use_eval:
        lines.append(
            f"MSE: validation MSE of the six joint angles normalised to [0, 1] (`visuomotor.mse` of {EVAL_METRICS})."
        )
    else:
        lines.append(
            f"MSE: **training** MSE of the last logging window (`train.loss.vis` of {TRAIN_METRICS}); "
            f"no validation metrics ({EVAL_METRICS}) in these runs."
        )
    lines += [
        "FL and SL1: the classification (focal) and box (smooth L1) training losses at the end "
        f"(last logging window of {TRAIN_METRICS}); a task that is off has none.",
        "Ours: mean +- sample std over the runs (seeds `train.seed`). "
        f"Paper: {PAPER_SOURCE}, ResNet-152, 32k iterations, three runs each.",
        "",
    ]
    header = (
        "| auxiliary tasks | loss weights reg, cls, vis | runs | seeds | MSE (ours) | MSE (paper) "
        "| FL (ours) | FL (paper) | SL1 (ours) | SL1 (paper) |"
    )
    lines += [header, "|" + "---|" * 10]
    for key, label, w in ABLATION_ROWS:
        rows = [r for r in runs if _weights(r) == w]
        odd = [r.name for r in runs if r.name.startswith(f"abl-{key}-s") and _weights(r) != w]
        if odd:
            raise InputError("dvc exp show", ", ".join(odd), f"loss weights differ from the {label} row's {w}")
        metric = ("visuomotor.mse", EVAL_METRICS) if use_eval else ("train.loss.vis", TRAIN_METRICS)
        mse = [v for r in rows if (v := _num(r.metrics, metric[1], metric[0])) is not None]
        fl = [v for r in rows if (v := _num(r.metrics, TRAIN_METRICS, "train.loss.cls")) is not None]
        sl1 = [v for r in rows if (v := _num(r.metrics, TRAIN_METRICS, "train.loss.reg")) is not None]
        pm, ps = PAPER_ABLATION_MSE[label]
        pfl, psl1 = PAPER_AUX_LOSS[label]
        seeds = ", ".join(
            str(r.params.get("train.seed")) for r in sorted(rows, key=lambda r: str(r.params.get("train.seed")))
        )
        lines.append(
            f"| {label} | {', '.join(plain_number(x) for x in w)} | {len(rows)} | {seeds or '-'} | {mean_std(mse)} "
            f"| {pm:.4f} +- {ps:.5f} | {mean_std(fl)} | {_paper(pfl)} | {mean_std(sl1)} | {_paper(psl1)} |"
        )
    lines += ["", f"Our settings: {_settings(runs, SETTINGS)}." if runs else "No finished ablation runs.", ""]
    return "\n".join(lines)


def _weights(r: ExpResult) -> tuple[float, float, float]:
    return tuple(float(r.params.get(f"train.loss.{k}", math.nan)) for k in ("reg", "cls", "vis"))  # type: ignore[return-value]


def _paper(v: float | None) -> str:
    return "-" if v is None else f"{v:.4f}"


def backbone_table(results: Sequence[ExpResult]) -> str:
    """reports/backbones.md: Table II, detection mAP (IoU >= 0.5) per backbone."""
    log = get_logger(STAGE)
    runs = _study_runs(results, "backbones", log)
    lines = [
        "# Detection backbones (the paper's Table II)",
        "",
        f"mAP: PASCAL VOC mean average precision at IoU >= 0.5 on the validation set (`detection.map50` of "
        f"{EVAL_METRICS}), detection only (`train.loss.vis` = 0). Ours: mean +- sample std over the runs "
        f"(seeds `train.seed`). Paper: {PAPER_SOURCE}, ImageNet-pretrained, SGD, 50k iterations, three trials.",
        "",
        "| backbone | runs | seeds | mAP (ours) | paper row | mAP (paper) |",
        "|---|---|---|---|---|---|",
    ]
    for backbone, paper_row in BACKBONES:
        rows = [r for r in runs if r.params.get("train.backbone") == backbone]
        maps = [v for r in rows if (v := _num(r.metrics, EVAL_METRICS, "detection.map50")) is not None]
        if len(maps) < len(rows):
            log.info(f"{backbone}: {len(rows) - len(maps)} run(s) without detection.map50 in {EVAL_METRICS}")
        seeds = ", ".join(sorted(str(r.params.get("train.seed")) for r in rows))
        paper = PAPER_BACKBONE_MAP.get(paper_row) if paper_row else None
        lines.append(
            f"| {backbone} | {len(maps)} | {seeds or '-'} | {mean_std(maps)} | {paper_row or '-'} | {_paper(paper)} |"
        )
    for paper_row in ("Mobilenet128", "Mobilenet160", "Mobilenet224"):
        lines.append(
            f"| - (MobileNet v1, not in torchvision) | - | - | - | {paper_row} | "
            f"{_paper(PAPER_BACKBONE_MAP[paper_row])} |"
        )
    lines += ["", f"Our settings: {_settings(runs, SETTINGS)}." if runs else "No finished backbone runs.", ""]
    return "\n".join(lines)


def report(results: Sequence[ExpResult], reports_dir: Path = Path("reports")) -> list[Path]:
    """Write reports/ablation.md and reports/backbones.md; returns the paths."""
    paths = [reports_dir / "ablation.md", reports_dir / "backbones.md"]
    write_text(paths[0], ablation_table(results))
    write_text(paths[1], backbone_table(results))
    return paths
