"""The evaluation's figures (matplotlib, written as PNG under reports/evaluate/figures/)."""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from core.files import write_bytes
from evaluation.paper import (
    _SHORT,
    PAPER_ABLATION_MSE,
    PAPER_CLASS_AP,
    PAPER_MAP,
    PAPER_PEARSON_P_BELOW,
    PAPER_PEARSON_R,
)

FIGURES = "evaluate/figures"


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (files only: no display is needed or opened)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: Path) -> Path:
    """PNG, atomically; no timestamp metadata (the same data gives the same file)."""
    plt = pyplot()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    write_bytes(path, buf.getvalue())
    return path


def fig_per_class(per_class: Any, path: Path) -> Path:
    """Horizontal bars: our AP per class beside the paper's, instance counts in the labels."""
    plt = pyplot()
    names = list(per_class["class"])
    ours = [np.nan if v is None or v != v else v for v in per_class["ap"]]
    paper = [PAPER_CLASS_AP.get(n, (0, np.nan))[1] for n in names]
    y = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(7.5, 0.36 * len(names) + 1.2))
    ax.barh(y - 0.2, paper, 0.4, color="#bbbbbb", label=f"paper (ResNet-152, mAP {PAPER_MAP:.3f})")
    ax.barh(y + 0.2, np.nan_to_num(ours), 0.4, color="#2b6cb0", label="ours")
    for yi, v in zip(y, ours):
        ax.text(
            (0 if np.isnan(v) else v) + 0.01, yi + 0.2, "n/a" if np.isnan(v) else f"{v:.3f}", va="center", fontsize=7
        )
    ax.set_yticks(
        y,
        [f"{n}  (ours {i}, paper {PAPER_CLASS_AP.get(n, ('?',))[0]})" for n, i in zip(names, per_class["instances"])],
        fontsize=8,
    )
    ax.invert_yaxis()
    ax.set_xlim(0, 1.08)
    ax.set_xlabel("average precision (VOC, IoU >= 0.5); labels: validation instances")
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=2, fontsize=8, frameon=False)
    ax.set_title("Detection AP per class", pad=24)
    return save_figure(fig, path)


def fig_pr_curves(detection: Any, class_names: Sequence[str], path: Path) -> Path:
    """Precision-recall curve of every class (4 x 4 small multiples)."""
    plt = pyplot()
    k = len(class_names)
    cols = 4
    rows = int(np.ceil(k / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(10, 2.3 * rows), sharex=True, sharey=True, squeeze=False)
    for i, ax in enumerate(axes.ravel()):
        if i >= k:
            ax.axis("off")
            continue
        c = detection.classes[i]
        if len(c.recall) and c.instances and c.recall.max() > 0:
            ax.plot(np.r_[0, c.recall], np.r_[1, c.precision], color="#2b6cb0", lw=1.2, drawstyle="steps-post")
        elif c.instances:
            ax.text(0.5, 0.5, "no true positives", ha="center", va="center", fontsize=8, color="#c53030")
        ap = "no GT" if c.ap is None else f"AP {c.ap:.3f}"
        ax.set_title(f"{class_names[i]}\n{ap}, {c.instances} GT, {c.detections} det", fontsize=7.5)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.tick_params(labelsize=7)
    fig.supxlabel("recall", fontsize=9)
    fig.supylabel("precision", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)


def _heatmap(
    ax: Any,
    grid: np.ndarray,
    labels: np.ndarray,
    title: str,
    cmap: str,
    vmin: float | None = None,
    vmax: float | None = None,
) -> Any:
    n = grid.shape[0]
    masked = np.ma.masked_invalid(grid)
    im = ax.imshow(masked, cmap=cmap, vmin=vmin, vmax=vmax, origin="upper")
    lo = np.nanmin(grid) if vmin is None and np.isfinite(grid).any() else (vmin or 0.0)
    hi = np.nanmax(grid) if vmax is None and np.isfinite(grid).any() else (1.0 if vmax is None else vmax)
    for y in range(n):
        for x in range(n):
            v = grid[y, x]
            # dark text on the light (yellow) end of viridis, white elsewhere and on empty cells
            light = not np.isnan(v) and hi > lo and (v - lo) / (hi - lo) > 0.6
            ax.text(x, y, labels[y, x], ha="center", va="center", fontsize=6.5, color="black" if light else "white")
    ax.set_facecolor("#555555")
    ax.set_xticks(range(n), [str(i + 1) for i in range(n)], fontsize=8)
    ax.set_yticks(range(n), [str(i + 1) for i in range(n)], fontsize=8)
    ax.set_xlabel("grid x (paper's 1-based; grows to the robot's left)", fontsize=8)
    ax.set_ylabel("grid y (grows towards the robot)", fontsize=8)
    ax.set_title(title, fontsize=9)
    return im


def fig_heatmaps(per_cell: Any, n: int, path: Path) -> Path:
    """Left: block distribution (visible instances, train + val; normalised to the densest cell
    in parentheses). Right: per-cell mAP (validation instances, mAP in parentheses)."""
    plt = pyplot()
    count = np.zeros((n, n))
    norm = np.zeros((n, n))
    mp = np.full((n, n), np.nan)
    inst = np.zeros((n, n), int)
    for r in per_cell.itertuples(index=False):
        count[r.y, r.x] = r.all_instances
        norm[r.y, r.x] = r.all_instances_norm_max
        inst[r.y, r.x] = r.instances
        if r.map is not None and r.map == r.map:
            mp[r.y, r.x] = r.map
    lab_l = np.array([[f"{int(count[y, x])}\n({norm[y, x]:.2f})" for x in range(n)] for y in range(n)])
    lab_r = np.array(
        [[f"{inst[y, x]}\n({'-' if np.isnan(mp[y, x]) else f'{mp[y, x]:.2f}'})" for x in range(n)] for y in range(n)]
    )
    fig, axes = plt.subplots(1, 2, figsize=(11.5, 5.2))
    im0 = _heatmap(axes[0], count, lab_l, "Block distribution, train + val (normalised)", "viridis")
    fig.colorbar(im0, ax=axes[0], fraction=0.046)
    im1 = _heatmap(axes[1], mp, lab_r, "mAP per cell: val instances (mAP); grey = no instances", "viridis", 0, 1)
    fig.colorbar(im1, ax=axes[1], fraction=0.046)
    fig.suptitle("Location bias (cell (8,8) = nearest leftmost from the robot, as in the paper)", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def fig_bias_scatter(per_cell: Any, bias: Mapping[str, Any], path: Path) -> Path:
    """Per-cell mAP against per-cell instances, with a quadratic fit as the paper's figure."""
    plt = pyplot()
    d = per_cell[[m is not None and m == m for m in per_cell["map"]]]
    fig, ax = plt.subplots(figsize=(6.5, 4))
    ax.plot(d["instances"], d["map"].astype(float), "+", color="#2b6cb0", ms=8, label="cells")
    if len(d) >= 3 and d["instances"].nunique() >= 3:
        c = np.polyfit(d["instances"].astype(float), d["map"].astype(float), 2)
        xs = np.linspace(d["instances"].min(), d["instances"].max(), 100)
        ax.plot(xs, np.polyval(c, xs), color="#2b6cb0", lw=1, label="quadratic fit")
    r = bias.get("pearson_r")
    ours = "undefined" if r is None else f"r = {r:.3f}, p = {bias['pearson_p']:.3g}"
    ax.set_title(
        f"mAP vs instances per cell: ours {ours}\npaper r(64) = {PAPER_PEARSON_R}, p < {PAPER_PEARSON_P_BELOW}",
        fontsize=9,
    )
    ax.set_xlabel("validation instances in the cell")
    ax.set_ylabel("mAP of the cell")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def fig_joint_errors(errors_deg: np.ndarray, joint_names: Sequence[str], path: Path) -> Path:
    """Histograms of the absolute error of each joint, degrees."""
    plt = pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(10, 5.2), squeeze=False)
    for k, ax in enumerate(axes.ravel()):
        if k >= len(joint_names):
            ax.axis("off")
            continue
        e = errors_deg[:, k]
        ax.hist(e, bins=30, color="#2b6cb0")
        ax.axvline(e.mean(), color="k", lw=1, ls="--")
        ax.set_title(f"{joint_names[k]}: mean {e.mean():.1f} deg", fontsize=9)
        ax.set_xlabel("|error| (deg)", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def fig_mse(metrics: Mapping[str, Any], by_blocks: Any, path: Path) -> Path:
    """Left: our MSE, the two controls and the paper's ablation MSEs. Right: MSE by blocks."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    names = ["ours", "constant\n(mean train\njoints)", "ours,\nshuffled\nsentences"]
    vals = [
        metrics["visuomotor"]["mse"],
        metrics["controls"]["constant_mse"],
        metrics["controls"]["shuffled_sentence_mse"],
    ]
    colours = ["#2b6cb0", "#e07b39", "#9f7aea"]
    for name, (m, _s) in PAPER_ABLATION_MSE.items():
        names.append("paper:\n" + _SHORT.get(name, name))
        vals.append(m)
        colours.append("#bbbbbb")
    x = np.arange(len(vals))
    ax.bar(x, vals, color=colours)
    for xi, v in zip(x, vals):
        ax.text(xi, v, f"{v:.4f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, names, fontsize=7)
    ax.set_ylabel("validation MSE (normalised joints)")
    ax.set_title("Visuomotor MSE: ours, controls, the paper's ablation", fontsize=9)
    ax = axes[1]
    xb = np.arange(len(by_blocks))
    ax.bar(xb - 0.27, by_blocks["mse"], 0.27, color="#2b6cb0", label="ours")
    ax.bar(xb, by_blocks["shuffled_mse"], 0.27, color="#9f7aea", label="shuffled sentences")
    ax.bar(xb + 0.27, by_blocks["constant_mse"], 0.27, color="#e07b39", label="constant")
    ax.set_xticks(xb, [f"{k}\n(n={s})" for k, s in zip(by_blocks["n_blocks"], by_blocks["samples"])], fontsize=7)
    ax.set_xlabel("blocks in the scene (validation samples)")
    ax.set_ylabel("MSE")
    ax.legend(fontsize=7)
    ax.set_title("MSE by number of blocks", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)


def fig_reach(distances_m: np.ndarray, radius_m: float, by_same: Any, path: Path) -> Path:
    """Left: grasp-site distance to the target. Right: success and wrong-object rate by the
    number of blocks of the target's class in the scene."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    ax = axes[0]
    ax.hist(distances_m * 1000, bins=40, color="#2b6cb0")
    ax.axvline(radius_m * 1000, color="#c53030", lw=1.2, label=f"success radius {radius_m * 1000:.0f} mm")
    ax.set_xlabel("grasp site to target centre (mm)")
    ax.set_ylabel("validation samples")
    ax.legend(fontsize=8)
    ax.set_title("Simulated reach (MuJoCo FK of the predicted angles)", fontsize=9)
    ax = axes[1]
    x = np.arange(len(by_same))
    ax.bar(x - 0.2, by_same["success_rate"], 0.4, color="#38a169", label="success")
    ax.bar(x + 0.2, by_same["wrong_object_rate"], 0.4, color="#c53030", label="wrong object")
    ax.set_xticks(x, [f"{k}\n(n={s})" for k, s in zip(by_same["same_class_blocks"], by_same["samples"])], fontsize=7)
    ax.set_xlabel("blocks of the target's class in the scene")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8)
    ax.set_title("Reach by class ambiguity", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)


def fig_examples(examples: Sequence[Mapping[str, Any]], path: Path) -> Path | None:
    """The example validation images with their overlays, two per row."""
    if not examples:
        return None
    plt = pyplot()
    cols = 2
    rows = int(np.ceil(len(examples) / cols))
    h, w = examples[0]["image"].shape[:2]
    fig, axes = plt.subplots(rows, cols, figsize=(11, rows * 11 / cols * h / w + 0.8 * rows), squeeze=False)
    for ax, ex in zip(axes.ravel(), examples):
        ax.imshow(ex["image"])
        verdict = "success" if ex["success"] else ("wrong object" if ex["wrong_object"] else "miss")
        sent = ex["sentence"] if len(ex["sentence"]) < 70 else ex["sentence"][:67] + "..."
        ax.set_title(f'{ex["sample_id"]}: {ex["distance_m"] * 1000:.0f} mm, {verdict}\n"{sent}"', fontsize=7.5)
        ax.axis("off")
    for ax in axes.ravel()[len(examples) :]:
        ax.axis("off")
    fig.tight_layout()
    return save_figure(fig, path)
