"""The paper's two studies as DVC experiments: queue them, run them, tabulate them.

    python -m tools.experiments queue paper     [--seeds 0]     # the paper's exact configuration (GPU-sized)
    python -m tools.experiments queue ablation  [--seeds 0 1 2] [--profile paper|cpu] [-S key=value ...]
    python -m tools.experiments queue backbones [--seeds 0 1 2] [--backbones resnet50 ...] [-S key=value ...]
    python -m tools.experiments run --jobs 2      # dvc queue start -j 2, and wait for the queue
    python -m tools.experiments report            # dvc exp show --json -> reports/ablation.md, backbones.md

params.yaml is the CPU profile (a from-scratch recipe that learns in about an hour on 2 cores); every
study runs by default in the paper's profile, `PAPER_PROFILE`: params.yaml's keys set back to the
paper's ResNet-152 at 990 x 540, Adam 1e-5, batch 1, 32k iterations, the paper's fusion, no
grounding or camera (`--profile cpu` keeps params.yaml's recipe instead).
`queue` stages one `dvc exp run --queue -n <name> -S ...` per (row, seed): the visuomotor ablation's
four loss combinations (Fig. 9: classification only, no auxiliary task, both, regression only; the
visuomotor loss always on) and the detection backbone study (Table II: detection only, vis = 0).
Extra `-S` overrides (e.g. a subset) apply to every queued run. `report` reads every experiment
of the current commit from `dvc exp show --json` and writes the paper's tables, mean +- sample
std over the seeds, the number of runs per row, and the paper's numbers beside ours.

This is a tool, not a pipeline stage: it drives `dvc` in the current directory (the project root).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from core.errors import InputError
from core.files import write_text
from core.log import Stopwatch, get_logger
from evaluation.paper import PAPER_ABLATION_MSE, PAPER_BACKBONE_MAP

STAGE = "experiments"
EVAL_METRICS = "reports/metrics.json"
TRAIN_METRICS = "metrics/train/metrics.json"

# Fig. 9's rows in the paper's order: (row key, label, loss weights reg, cls, vis).
ABLATION_ROWS: tuple[tuple[str, str, tuple[float, float, float]], ...] = (
    ("cls-only", "classification only", (0.0, 1.0, 1.0)),
    ("none", "no auxiliary task", (0.0, 0.0, 1.0)),
    ("both", "classification + regression", (1.0, 1.0, 1.0)),
    ("reg-only", "regression only", (1.0, 0.0, 1.0)),
)
# The auxiliary training losses at the end of the paper's runs (specs/paper.md): FL, SL1.
PAPER_AUX_LOSS: dict[str, tuple[float | None, float | None]] = {
    "classification only": (0.3139, None),
    "no auxiliary task": (None, None),
    "classification + regression": (0.3666, 0.6912),
    "regression only": (None, 0.5995),
}
# Our backbones (model.network) and the paper's Table II row each corresponds to, if any. The
# paper's MobileNets are v1 at 128/160/224 px ImageNet weights, which torchvision does not have.
BACKBONES: tuple[tuple[str, str | None], ...] = (
    ("mobilenet_v3_small", None),
    ("mobilenet_v3_large", None),
    ("mobilenet_v2", None),
    ("densenet121", "Densenet121"),
    ("resnet50", "Resnet50"),
    ("resnet101", "Resnet101"),
    ("resnet152", "Resnet152"),
)
STUDY_PREFIX = {"ablation": "abl", "backbones": "bb", "paper": "paper"}
# Keys each study sets itself (an extra -S on them is an error) and defaults extras may replace.
FIXED_KEYS = {
    "ablation": ("train.loss.reg", "train.loss.cls", "train.loss.vis", "train.seed"),
    "backbones": ("train.backbone", "train.loss.reg", "train.loss.cls", "train.loss.vis", "train.seed"),
    "paper": ("train.seed",),
}
# The paper's configuration (specs/paper.md) as overrides of params.yaml's CPU profile.
PAPER_PROFILE: dict[str, str] = {
    "train.backbone": "resnet152",
    "train.norm": "auto",
    "train.fpn_channels": "256",
    "train.input_size": "[990,540]",
    "train.iterations": "32000",
    "train.batch_size": "1",
    "train.optimizer.name": "adam",
    "train.optimizer.lr": "1e-05",
    "train.optimizer.eps": "1e-09",
    "train.optimizer.weight_decay": "0",
    "train.warmup": "0",
    "train.schedule": "plateau",
    "train.grad_clip": "0",
    "train.plateau_every": "1000",
    "train.checkpoint_every": "1000",
    "train.log_every": "100",
    "train.workers": "2",
    "train.anchors.scale_with_input": "false",
    "train.anchors.sizes": "[30,53,90,100,150]",
    "train.anchors.ratios": "[0.5,1.0,1.5]",
    "train.anchors.scales": "[1.0,1.26,1.587]",
    "train.pyramid_levels": "5",
    "train.head_depth": "4",
    "train.frame": "image",
    "train.visuomotor.fusion": "paper",
    "train.visuomotor.reach": "regress",
    "train.visuomotor.camera": "false",
    "train.visuomotor.hidden": "[900,900]",
    "train.loss.reg": "1",
    "train.loss.cls": "1",
    "train.loss.vis": "1",
    "train.loss.ground": "0",
    "evaluate.max_samples": "0",
    "evaluate.train_samples": "0",
}
PROFILES = ("paper", "cpu")
# The paper trained its detectors for 50k iterations (SGD; our train stage has Adam only).
STUDY_DEFAULTS = {"ablation": {}, "backbones": {"train.iterations": "50000"}, "paper": {}}
DEFAULT_SEEDS = (0, 1, 2)
ACTIVE_STATES = ("queued", "running")


@dataclass(frozen=True)
class ExpSpec:
    """One queued experiment: its name, its study row and seed, and its `-S` overrides."""

    name: str
    study: str
    row: str
    seed: int
    overrides: tuple[str, ...]


@dataclass
class ExpResult:
    """One experiment of `dvc exp show`: name, state, params (flat keys) and metrics per file."""

    name: str
    rev: str
    state: str
    timestamp: str
    params: dict[str, Any]
    metrics: dict[str, dict[str, Any]] = field(default_factory=dict)


# ----------------------------------------------------------------------------- queueing


def _fmt(v: Any) -> str:
    return str(int(v)) if isinstance(v, float) and v.is_integer() else str(v)


def parse_overrides(extra: Sequence[str], study: str) -> dict[str, str]:
    """`key=value` strings -> dict; a key the study sets itself is an error."""
    out: dict[str, str] = {}
    for kv in extra:
        key, sep, value = kv.partition("=")
        if not sep or not key:
            raise InputError("command line", f"-S {kv}", "expected key=value")
        if key in FIXED_KEYS[study]:
            raise InputError("command line", f"-S {kv}", f"the {study} study sets {key} itself")
        out[key] = value
    return out


def _specs(
    study: str,
    rows: Iterable[tuple[str, dict[str, Any]]],
    seeds: Sequence[int],
    extra: Sequence[str],
    profile: str = "paper",
) -> list[ExpSpec]:
    if not seeds:
        raise InputError("command line", "--seeds", "no seeds given")
    if len(set(seeds)) != len(seeds):
        raise InputError("command line", "--seeds", f"repeated seeds in {list(seeds)}")
    if profile not in PROFILES:
        raise InputError("command line", "--profile", f"{profile!r}: expected one of {PROFILES}")
    base = {k: v for k, v in PAPER_PROFILE.items() if k not in FIXED_KEYS[study]} if profile == "paper" else {}
    merged = {**base, **STUDY_DEFAULTS[study], **parse_overrides(extra, study)}
    specs = []
    for row, sets in rows:
        for seed in seeds:
            kv = {**merged, **{k: _fmt(v) for k, v in sets.items()}, "train.seed": str(seed)}
            specs.append(
                ExpSpec(
                    f"{STUDY_PREFIX[study]}-{row}-s{seed}",
                    study,
                    row,
                    int(seed),
                    tuple(f"{k}={v}" for k, v in kv.items()),
                )
            )
    return specs


def ablation_specs(
    seeds: Sequence[int] = DEFAULT_SEEDS, extra: Sequence[str] = (), profile: str = "paper"
) -> list[ExpSpec]:
    """The four loss combinations x seeds; every weight set explicitly (vis always 1)."""
    rows = [
        (key, {"train.loss.reg": w[0], "train.loss.cls": w[1], "train.loss.vis": w[2]}) for key, _, w in ABLATION_ROWS
    ]
    return _specs("ablation", rows, seeds, extra, profile)


def paper_specs(seeds: Sequence[int] = (0,), extra: Sequence[str] = ()) -> list[ExpSpec]:
    """The paper's configuration (PAPER_PROFILE), one run per seed."""
    return _specs("paper", [("run", {})], seeds, extra, "paper")


def backbone_specs(
    seeds: Sequence[int] = DEFAULT_SEEDS,
    backbones: Sequence[str] | None = None,
    extra: Sequence[str] = (),
    profile: str = "paper",
) -> list[ExpSpec]:
    """Detection only (boxes + classes, no visuomotor loss) per backbone x seeds."""
    known = [b for b, _ in BACKBONES]
    chosen = list(backbones) if backbones else known
    for b in chosen:
        if b not in known:
            raise InputError("command line", f"--backbones {b}", f"not one of {known}")
    rows = [(b, {"train.backbone": b, "train.loss.reg": 1, "train.loss.cls": 1, "train.loss.vis": 0}) for b in chosen]
    return _specs("backbones", rows, seeds, extra, profile)


def dvc(
    *args: str, cwd: Path = Path("."), check: bool = True, timeout_s: float | None = None
) -> subprocess.CompletedProcess:
    """`dvc <args>` with this interpreter's DVC, output captured; a call past `timeout_s` is killed
    and raised as RuntimeError."""
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "dvc", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout_s
        )
    except subprocess.TimeoutExpired as e:
        raise RuntimeError(f"ERROR: dvc {' '.join(args)} did not answer within {timeout_s:.0f} s (killed)") from e
    if check and proc.returncode != 0:
        raise RuntimeError(
            f"dvc {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
        )
    return proc


def queue(specs: Sequence[ExpSpec], cwd: Path = Path("."), force: bool = False) -> None:
    """`dvc exp run --queue -n <name> -S ...` for every spec."""
    log = get_logger(STAGE)
    for spec in specs:
        args = ["exp", "run", "--queue", "-n", spec.name, *(["-f"] if force else [])]
        dvc(*args, *[a for kv in spec.overrides for a in ("-S", kv)], cwd=cwd)
        log.info(f"queued {spec.name}: {' '.join(spec.overrides)}")


# ----------------------------------------------------------------------------- running


def parse_exp_show(entries: Sequence[Mapping[str, Any]]) -> list[ExpResult]:
    """The experiments (not the baselines or the workspace) of `dvc exp show --json` output."""
    out: list[ExpResult] = []
    for base in entries:
        for exp in base.get("experiments") or []:
            executor = exp.get("executor") or {}
            state = str(executor.get("state") or "success").lower()
            for rev in exp.get("revs") or []:
                data = rev.get("data") or {}
                params: dict[str, Any] = {}
                for src in (data.get("params") or {}).values():
                    params.update(flatten(src.get("data") or {}))
                metrics = {path: (src.get("data") or {}) for path, src in (data.get("metrics") or {}).items()}
                out.append(
                    ExpResult(
                        str(rev.get("name") or exp.get("name") or rev.get("rev", "")[:7]),
                        str(rev.get("rev", "")),
                        state,
                        str(data.get("timestamp") or ""),
                        params,
                        metrics,
                    )
                )
    return out


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{'a': {'b': 1}} -> {'a.b': 1}."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


SHOW_TIMEOUT_S = 120.0  # `dvc exp show` was seen to deadlock (a futex wait) while the queue worked


def show(cwd: Path = Path(".")) -> list[ExpResult]:
    """Every experiment of the current commit, with its params and metrics."""
    return parse_exp_show(json.loads(dvc("exp", "show", "--json", cwd=cwd, timeout_s=SHOW_TIMEOUT_S).stdout))


def _show_retrying(cwd: Path, poll_s: float, log: Any, tries: int = 6) -> list[ExpResult]:
    """show(), retried: `dvc exp show` can fail on a run-info file a worker is just replacing,
    and was seen to hang (killed after SHOW_TIMEOUT_S, then retried)."""
    for attempt in range(1, tries + 1):
        try:
            return show(cwd)
        except RuntimeError as e:
            if attempt == tries:
                raise
            lines = str(e).strip().splitlines()
            why = next((line for line in lines if line.startswith("ERROR")), lines[-1])
            log.info(
                f"dvc exp show failed while the queue changes state (try {attempt}/{tries}), retrying: {why[:200]}"
            )
            time.sleep(poll_s)
    raise AssertionError("unreachable")


def run_queue(jobs: int, cwd: Path = Path("."), poll_s: float = 5.0, timeout_s: float | None = None) -> list[ExpResult]:
    """`dvc queue start -j jobs`, then wait until nothing is queued or running; a failed
    experiment is an error naming it (its log: `dvc queue logs <name>`)."""
    log = get_logger(STAGE)
    watch = Stopwatch()
    if jobs < 1:
        raise InputError("command line", f"--jobs {jobs}", "need at least one worker")
    pending = [e.name for e in show(cwd) if e.state in ACTIVE_STATES]
    if not pending:
        log.info("nothing queued")
        return []
    log.info(f"{len(pending)} experiment(s) to run with {jobs} worker(s): {', '.join(pending)}")
    # The detached workers inherit the starter's stdout/stderr: a file, not a pipe, or reading
    # the starter's output would wait for the workers to end.
    with tempfile.TemporaryFile("w+") as out:
        rc = subprocess.call(
            [sys.executable, "-m", "dvc", "queue", "start", "-j", str(jobs)],
            cwd=cwd,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
        out.seek(0)
        started = out.read().strip()
    if rc != 0:
        raise RuntimeError(f"dvc queue start -j {jobs} failed ({rc}): {started}")
    log.info(started)
    done: set[str] = set()
    absent = dict.fromkeys(pending, 0)  # consecutive polls without the experiment (mid-commit, or removed)
    while True:
        exps = {e.name: e for e in _show_retrying(cwd, poll_s, log) if e.name in pending}
        for name in pending:
            absent[name] = 0 if name in exps else absent[name] + 1
        for name, e in exps.items():
            if e.state not in ACTIVE_STATES and name not in done:
                done.add(name)
                log.info(f"{name}: {e.state} ({len(done)}/{len(pending)}, {watch.seconds:.0f} s)")
        missing = [n for n in pending if absent[n] >= 6]
        active = [n for n in pending if n not in missing and (n not in exps or exps[n].state in ACTIVE_STATES)]
        if not active:
            break
        if timeout_s is not None and watch.seconds > timeout_s:
            raise TimeoutError(f"queue still running after {timeout_s:.0f} s: {active}")
        time.sleep(poll_s)
    failed = [n for n, e in exps.items() if e.state != "success"]
    if failed or missing:
        raise RuntimeError(f"experiments failed: {failed + missing}; see `dvc queue logs <name>`")
    log.info(f"ran {len(exps)} experiment(s) in {watch.seconds:.0f} s")
    return list(exps.values())


# ----------------------------------------------------------------------------- tables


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


SETTINGS = ("subset", "train.backbone", "train.iterations", "train.input_size", "train.pretrained")
PAPER_SOURCE = "Kerzel et al., IEEE TCDS 2020 (specs/paper.md)"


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
            f"| {label} | {', '.join(_fmt(x) for x in w)} | {len(rows)} | {seeds or '-'} | {mean_std(mse)} "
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


# ----------------------------------------------------------------------------- command line


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m tools.experiments", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    q = sub.add_parser("queue", help="queue one study as `dvc exp run --queue` experiments")
    q.add_argument("study", choices=sorted(STUDY_PREFIX))
    q.add_argument("--seeds", type=int, nargs="+", default=None, help="default: 0 1 2 (paper: 0)")
    q.add_argument(
        "--profile",
        choices=PROFILES,
        default="paper",
        help="paper: the paper's configuration (PAPER_PROFILE); cpu: params.yaml's recipe",
    )
    q.add_argument("--backbones", nargs="+", help="backbone study only: a subset of the backbones")
    q.add_argument(
        "-S",
        "--set-param",
        dest="extra",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an override for every queued run, like dvc exp run -S",
    )
    q.add_argument("-f", "--force", action="store_true", help="replace experiments of the same names")
    r = sub.add_parser("run", help="dvc queue start -j N and wait for the queue to finish")
    r.add_argument("-j", "--jobs", type=int, default=1)
    r.add_argument("--timeout", type=float, default=None, help="give up waiting after this many seconds")
    sub.add_parser("report", help="dvc exp show --json -> reports/ablation.md, reports/backbones.md")
    args = ap.parse_args(argv)

    log = get_logger(STAGE)
    watch = Stopwatch()
    if args.command == "queue":
        if args.backbones and args.study != "backbones":
            raise InputError("command line", "--backbones", "only for the backbones study")
        if args.study == "paper":
            if args.profile != "paper":
                raise InputError("command line", "--profile", "the paper study is the paper's profile")
            specs = paper_specs(args.seeds or [0], args.extra)
        elif args.study == "ablation":
            specs = ablation_specs(args.seeds or list(DEFAULT_SEEDS), args.extra, args.profile)
        else:
            specs = backbone_specs(args.seeds or list(DEFAULT_SEEDS), args.backbones, args.extra, args.profile)
        queue(specs, force=args.force)
        log.info(
            f"queued {len(specs)} {args.study} experiment(s) in {watch.seconds:.1f} s; "
            f"run them with `python -m tools.experiments run --jobs N`"
        )
    elif args.command == "run":
        run_queue(args.jobs, timeout_s=args.timeout)
    else:
        results = show()
        log.info(f"read {len(results)} experiment(s) from dvc exp show --json")
        for p in report(results):
            log.info(f"wrote {p}")
        log.info(f"done in {watch.seconds:.1f} s")


if __name__ == "__main__":
    main()
