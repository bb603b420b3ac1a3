"""reports/learning.md and reports/learning/curves.png: one row per recorded run, the geometry
oracle's reference, the per-background tables and the training curves."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd

from core.errors import InputError
from core.files import write_text
from model.metrics import WRONG_OBJECT_KINDS
from tools.learning.runs import OUT


def _ratio(a: Any, b: Any) -> str:
    return "–" if a is None or b is None or not b else f"{a / b:.2f}"


def _f(v: Any, fmt: str = ".4f") -> str:
    return "–" if v is None else format(v, fmt)


def write_report(out_dir: Path = OUT) -> Path:
    """reports/learning.md, reports/learning/curves.png and, where some runs were shorter,
    curves_full_budget.png (the full-budget runs alone) from every recorded run."""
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
        "Wrong obj. split by where the arm went instead (shares of all samples): a block on the target's own "
        "square (stack: the level is wrong), one elsewhere of the target's class (class: the sentence's relation "
        "misread), one of another class (other). "
        "Wall times on the 2-core CPU of this machine, shared with other work while measured.",
        "",
        "| recipe | what changed | iterations | images seen | images/s | train wall | CPU | val samples | val MSE "
        "| x const | shuffled / model | mAP@0.5 | reach | wrong obj. | stack / class / other | train MSE "
        "| train x const | train shuffled / model | train mAP |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        v, t = r["figures"]["val"], r["figures"].get("train", {})
        wall = r.get("train_seconds")
        seen = int(r["step"]) * int(r["train"]["batch_size"])
        timed = (int(r["step"]) - int(r.get("wall_from_step") or 0)) * int(r["train"]["batch_size"])
        rate = "–" if not wall else f"{timed / wall:.2f}"  # the images the wall time covers
        lines.append(
            f"| {r['recipe']} | {r['what']} | {r['step']} | {seen} | {rate} | "
            f"{'–' if wall is None else f'{wall / 60:.1f} min'} | {r.get('cpu', '–')} | "
            f"{v['samples']} | {_f(v['mse'])} | {_ratio(v['mse'], v['constant_mse'])} | "
            f"{_ratio(v['shuffled_sentence_mse'], v['mse'])} | {_f(v['map50'], '.3f')} | "
            f"{_f(v['reach_success_rate'], '.3f')} | {_f(v['wrong_object_rate'], '.3f')} | {_kinds(v)} | "
            f"{_f(t.get('mse'))} | "
            f"{_ratio(t.get('mse'), t.get('constant_mse'))} | {_ratio(t.get('shuffled_sentence_mse'), t.get('mse'))} | "
            f"{_f(t.get('map50'), '.3f')} |"
        )
    oracle = out_dir / "geometry_oracle.json"
    if oracle.exists():
        lines += [
            "",
            "Reference, perfect grounding (`python -m bench.geometry_oracle`): the head's joints MLP fed the "
            "TRUE target box of every sample, trained on the training backgrounds (metadata only, no images). "
            "Reach is of mean decoding (the expected joints) unless named; `level given`: the best cell of the "
            "target's true level, what a head that knows how high the target stands gets from the same box:",
            "",
            "| head | MLP input | frame | val MSE | x const | train x const | reach | median distance | cell accuracy "
            "| level accuracy | reach, mode decoding | reach, level given | per val background (x const) "
            "| per val background (reach) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for o in json.loads(oracle.read_text()):
            reach = o.get("per_background_reach_success", {})
            lines.append(
                f"| {o.get('head', 'regress')} | true box {'+ camera rays' if o['camera'] else 'alone'} "
                f"({o['steps']} steps of {o['batch']}) | {o.get('frame', 'image')} | "
                f"{o['val_mse']:.4f} | {o['val_ratio']:.3f} | {o['train_mse'] / o['train_constant_mse']:.3f} | "
                f"{_f(o.get('val_reach_success'), '.3f')} | {_f(o.get('val_median_distance_mm'), '.1f')} mm | "
                f"{_f(o.get('val_cell_accuracy'), '.3f')} | {_f(o.get('val_level_accuracy'), '.3f')} | "
                f"{_f(o.get('val_reach_success_mode'), '.3f')} | {_f(o.get('val_reach_success_level_given'), '.3f')} | "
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
    styles = dict(zip((r["recipe"] for r in runs), recipe_styles(len(runs))))  # one per recipe, both figures
    fig = plot_curves(runs, out_dir / "curves.png", styles)
    if fig is not None:
        lines += ["## Learning curves", "", f"![training losses](learning/{fig.name})", ""]
    full = full_budget_runs(runs)
    fig = plot_curves(full, out_dir / "curves_full_budget.png", styles, smooth=10) if len(full) < len(runs) else None
    if fig is not None:
        lines += [
            f"The runs at the full budget ({_iterations(full)} iterations) alone, each curve a running mean over "
            "10 logged points:",
            "",
            f"![training losses at the full budget](learning/{fig.name})",
            "",
        ]
    path = out_dir.parent / "learning.md"
    write_text(path, "\n".join(lines) + "\n")
    return path


Style = tuple[str, str, str]  # colour, line style, marker
LINE_STYLES = ("-", "--", ":", "-.")
MARKERS = ("", "o", "s", "^", "x", "d")


def recipe_styles(n: int) -> list[Style]:
    """n distinct (colour, line style, marker) triples: tab10's ten well-separated hues, then the
    same hues dashed, dotted, dash-dotted, then with markers (tab20's light and dark shade of one
    hue read as one recipe)."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_hex

    tab10 = plt.get_cmap("tab10")
    hues = [to_hex(tab10(i)) for i in range(10)]
    per_marker = len(hues) * len(LINE_STYLES)
    if n > per_marker * len(MARKERS):
        raise ValueError(f"{n} recipes: the curves tell at most {per_marker * len(MARKERS)} apart")
    return [
        (hues[i % len(hues)], LINE_STYLES[(i % per_marker) // len(hues)], MARKERS[i // per_marker]) for i in range(n)
    ]


def _kinds(figures: dict[str, Any]) -> str:
    """The wrong-object rate split by where the arm went (evaluate's wrong_object_kinds), or a dash
    for runs recorded before it existed."""
    k = figures.get("wrong_object_kinds")
    return "–" if not k else " / ".join(f"{k[name]:.3f}" for name in WRONG_OBJECT_KINDS)


FULL_BUDGET_SHARE = 0.75  # a profile's budget grew by a fifth at most (5,400 -> 6,600); short runs train 750


def full_budget_runs(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The runs trained for at least FULL_BUDGET_SHARE of the most iterations of any: the
    full-budget rows that compare, the profile before the latest budget included."""
    most = max(int(r["step"]) for r in runs)
    return [r for r in runs if int(r["step"]) >= FULL_BUDGET_SHARE * most]


def _iterations(runs: list[dict[str, Any]]) -> str:
    """The runs' iterations: one figure, or the range they span."""
    steps = sorted({int(r["step"]) for r in runs})
    return f"{steps[0]:,}" if len(steps) == 1 else f"{steps[0]:,}-{steps[-1]:,}"


def plot_curves(runs: list[dict[str, Any]], path: Path, styles: Mapping[str, Style], smooth: int = 1) -> Path | None:
    """Training losses (dvclive means) of every run: one panel per loss, each recipe drawn in its
    `styles` entry in every panel (and every figure given the same map); `smooth` > 1 draws each
    curve's running mean over that many logged points."""
    from evaluation.figures import pyplot, save_figure

    plt = pyplot()
    keys = ("vis", "cell", "ground", "cls", "reg")
    columns = min(5, max(1, len(runs)))
    legend_inches = 0.2 + 0.15 * -(-len(runs) // columns)  # its rows below the panels, clear of their labels
    fig, axes = plt.subplots(1, len(keys), figsize=(4.0 * len(keys), 3.6 + legend_inches))
    drawn = False
    handles: dict[str, Any] = {}
    for r in runs:
        colour, dashes, marker = styles[r["recipe"]]
        for ax, k in zip(axes, keys):
            tsv = path.parent / r["recipe"] / "curves" / "train" / "loss" / f"{k}.tsv"
            if tsv.exists():
                df = pd.read_csv(tsv, sep="\t")
                values = df.iloc[:, -1].rolling(smooth, min_periods=1).mean()
                (line,) = ax.plot(df["step"], values, label=r["recipe"], lw=1.2, color=colour, ls=dashes)
                if marker:
                    line.set_marker(marker)
                    line.set_markevery(0.1)
                handles.setdefault(r["recipe"], line)
                drawn = True
    titles = {"vis": "joints MSE", "cell": "cell cross-entropy", "ground": "grounding loss"}
    for ax, k in zip(axes, keys):
        ax.set_title({**titles, "cls": "focal loss", "reg": "smooth L1"}[k])
        ax.set_xlabel("iteration")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=columns, fontsize=7)
    fig.tight_layout(rect=(0, legend_inches / fig.get_figheight(), 1, 1))
    if not drawn:
        plt.close(fig)
        return None
    return save_figure(fig, path)
