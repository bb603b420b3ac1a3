"""The evaluation report: CSV tables, PNG figures (matplotlib) and one self-contained HTML page
(reports/index.html, every image inlined as base64) with the paper's figures beside ours.

The paper's numbers (specs/paper.md, from Kerzel et al. 2020, Tables II-III and Fig. 9) are
copied here as constants; its heat-map figures are not available as data, so their reported
values (Pearson r, the lowest cell) stand beside our heat maps.
"""
from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from pipeline.common import atomic_path, write_bytes, write_text

# --- the paper (Kerzel, Abawi, Eppe, Wermter, IEEE TCDS 2020) ------------------------------------
# Table III: validation instances and mAP per class, ResNet-152 RetinaNet (best trial).
PAPER_CLASS_AP: dict[str, tuple[int, float]] = {
    "cube_magenta": (297, 0.8664), "cube_green": (5355, 0.9143), "cube_white": (2001, 0.8884),
    "cube_red": (6132, 0.9091), "cube_yellow": (4128, 0.9277), "cube_gray": (5718, 0.8928),
    "cube_cyan": (1125, 0.9514), "cube_blue": (3783, 0.9367),
    "pyramid_magenta": (255, 0.9545), "pyramid_green": (342, 0.9547), "pyramid_white": (69, 0.5431),
    "pyramid_red": (534, 0.9627), "pyramid_yellow": (342, 0.9611), "pyramid_gray": (423, 0.8782),
    "pyramid_cyan": (381, 0.9585), "pyramid_blue": (276, 0.7556),
}
PAPER_MAP = 0.9130
# Table II: mAP by backbone (three trials).
PAPER_BACKBONE_MAP = {"Mobilenet128": 0.124, "Mobilenet160": 0.583, "Mobilenet224": 0.668, "Densenet121": 0.757,
                      "Resnet50": 0.872, "Resnet101": 0.891, "Resnet152": 0.893}
# Fig. 9: validation MSE (mean, std over three runs) of the visuomotor ablation, ResNet-152.
PAPER_ABLATION_MSE = {"classification only": (0.0347, 889e-6), "no auxiliary task": (0.0348, 150e-6),
                      "classification + regression": (0.0353, 326e-6), "regression only": (0.0364, 60e-6)}
PAPER_PEARSON_R = -0.3263
PAPER_PEARSON_P_BELOW = 0.008
PAPER_LOWEST_CELL = (4, 3)    # 1-based, the paper's coordinates (our (3, 2))
PAPER_DENSEST_CELL = (4, 4)   # 1-based
PAPER_WRONG_OBJECT_SHARE = 0.20  # earlier robot study: share of failed grasps that went to a wrong object

FIGURES = "evaluate/figures"
_SHORT = {"classification only": "cls only", "no auxiliary task": "no aux.", "classification + regression": "cls + reg",
          "regression only": "reg only"}
TABLES = "evaluate"


# ----------------------------------------------------------------------------- figures


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: Path) -> Path:
    """PNG, atomically; no timestamp metadata (the same data gives the same file)."""
    plt = _plt()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    write_bytes(path, buf.getvalue())
    return path


def fig_per_class(per_class: Any, path: Path) -> Path:
    """Horizontal bars: our AP per class beside the paper's, instance counts in the labels."""
    plt = _plt()
    names = list(per_class["class"])
    ours = [np.nan if v is None or v != v else v for v in per_class["ap"]]
    paper = [PAPER_CLASS_AP.get(n, (0, np.nan))[1] for n in names]
    y = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(7.5, 0.36 * len(names) + 1.2))
    ax.barh(y - 0.2, paper, 0.4, color="#bbbbbb", label=f"paper (ResNet-152, mAP {PAPER_MAP:.3f})")
    ax.barh(y + 0.2, np.nan_to_num(ours), 0.4, color="#2b6cb0", label="ours")
    for yi, v in zip(y, ours):
        ax.text((0 if np.isnan(v) else v) + 0.01, yi + 0.2, "n/a" if np.isnan(v) else f"{v:.3f}", va="center", fontsize=7)
    ax.set_yticks(y, [f"{n}  (ours {i}, paper {PAPER_CLASS_AP.get(n, ('?',))[0]})"
                      for n, i in zip(names, per_class["instances"])], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 1.08)
    ax.set_xlabel("average precision (VOC, IoU >= 0.5); labels: validation instances")
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=2, fontsize=8, frameon=False)
    ax.set_title("Detection AP per class", pad=24)
    return save_figure(fig, path)


def fig_pr_curves(detection: Any, class_names: Sequence[str], path: Path) -> Path:
    """Precision-recall curve of every class (4 x 4 small multiples)."""
    plt = _plt()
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


def _heatmap(ax: Any, grid: np.ndarray, labels: np.ndarray, title: str, cmap: str, vmin: float | None = None,
             vmax: float | None = None) -> Any:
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
    plt = _plt()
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
    lab_r = np.array([[f"{inst[y, x]}\n({'-' if np.isnan(mp[y, x]) else f'{mp[y, x]:.2f}'})" for x in range(n)]
                      for y in range(n)])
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
    plt = _plt()
    d = per_cell[[m is not None and m == m for m in per_cell["map"]]]
    fig, ax = plt.subplots(figsize=(6.5, 4))
    ax.plot(d["instances"], d["map"].astype(float), "+", color="#2b6cb0", ms=8, label="cells")
    if len(d) >= 3 and d["instances"].nunique() >= 3:
        c = np.polyfit(d["instances"].astype(float), d["map"].astype(float), 2)
        xs = np.linspace(d["instances"].min(), d["instances"].max(), 100)
        ax.plot(xs, np.polyval(c, xs), color="#2b6cb0", lw=1, label="quadratic fit")
    r = bias.get("pearson_r")
    ours = "undefined" if r is None else f"r = {r:.3f}, p = {bias['pearson_p']:.3g}"
    ax.set_title(f"mAP vs instances per cell: ours {ours}\npaper r(64) = {PAPER_PEARSON_R}, p < {PAPER_PEARSON_P_BELOW}",
                 fontsize=9)
    ax.set_xlabel("validation instances in the cell")
    ax.set_ylabel("mAP of the cell")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def fig_joint_errors(errors_deg: np.ndarray, joint_names: Sequence[str], path: Path) -> Path:
    """Histograms of the absolute error of each joint, degrees."""
    plt = _plt()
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
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    names = ["ours", "constant\n(mean train\njoints)", "ours,\nshuffled\nsentences"]
    vals = [metrics["visuomotor"]["mse"], metrics["controls"]["constant_mse"], metrics["controls"]["shuffled_sentence_mse"]]
    colours = ["#2b6cb0", "#e07b39", "#9f7aea"]
    for name, (m, s) in PAPER_ABLATION_MSE.items():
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
    plt = _plt()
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
    plt = _plt()
    cols = 2
    rows = int(np.ceil(len(examples) / cols))
    h, w = examples[0]["image"].shape[:2]
    fig, axes = plt.subplots(rows, cols, figsize=(11, rows * 11 / cols * h / w + 0.8 * rows), squeeze=False)
    for ax, ex in zip(axes.ravel(), examples):
        ax.imshow(ex["image"])
        verdict = "success" if ex["success"] else ("wrong object" if ex["wrong_object"] else "miss")
        sent = ex["sentence"] if len(ex["sentence"]) < 70 else ex["sentence"][:67] + "..."
        ax.set_title(f"{ex['sample_id']}: {ex['distance_m'] * 1000:.0f} mm, {verdict}\n\"{sent}\"", fontsize=7.5)
        ax.axis("off")
    for ax in axes.ravel()[len(examples):]:
        ax.axis("off")
    fig.tight_layout()
    return save_figure(fig, path)


# ----------------------------------------------------------------------------- HTML


def _img(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{data}"><figcaption>{html.escape(alt)}</figcaption></figure>'


def _num(v: Any, fmt: str = ".4f") -> str:
    if v is None or (isinstance(v, float) and v != v):
        return "<i>n/a</i>"
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return f"{int(v):,}"
    return format(float(v), fmt)


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]], cls: str = "") -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:0 auto;max-width:1180px;
padding:18px 28px;color:#1a202c;line-height:1.4}
h1{font-size:1.6em;margin-bottom:0.2em} h2{border-bottom:2px solid #2b6cb0;padding-bottom:3px;margin-top:1.8em}
table{border-collapse:collapse;margin:0.6em 0;font-size:0.86em} th,td{border:1px solid #cbd5e0;padding:3px 8px;text-align:right}
th{background:#edf2f7} td:first-child,th:first-child{text-align:left}
figure{margin:0.8em 0} img{max-width:100%;border:1px solid #e2e8f0} figcaption{font-size:0.82em;color:#4a5568}
.note{background:#fffbea;border-left:4px solid #d69e2e;padding:6px 10px;font-size:0.9em}
.small{font-size:0.85em;color:#4a5568} .two{display:flex;gap:24px;flex-wrap:wrap}
"""

# After load: counts the images that failed to decode (the browser test reads these attributes).
IMAGE_CHECK = """<script>
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var bad = imgs.filter(function (i) { return !i.complete || i.naturalWidth === 0; }).length;
  document.body.setAttribute('data-images', String(imgs.length));
  document.body.setAttribute('data-broken-images', String(bad));
});
</script>"""


def build_html(metrics: Mapping[str, Any], tables: Mapping[str, Any], figures: Mapping[str, Path]) -> str:
    """The report page (figures inlined)."""
    m = metrics
    det, vm, ctl, reach, bias = m["detection"], m["visuomotor"], m["controls"], m["reach"], m["bias"]
    ctx = m.get("context", {})
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>NICO visuomotor evaluation</title>"
             f"<style>{CSS}</style></head><body>"]
    parts.append("<h1>Shared visuomotor model: evaluation on the validation set</h1>")
    ev = m.get("evaluated", {})
    part = (f" (the first of the {_num(ev['val_samples_in_split'])} in the shards' seeded order: evaluate.max_samples)"
            if ev.get("val_samples_in_split", 0) > m["samples"] else "")
    parts.append(f"<p class='small'>{_num(m['samples'])} validation samples{part}; model "
                 f"{html.escape(str(ctx.get('backbone', '?')))} at input {ctx.get('input_size', '?')}, "
                 f"fusion {html.escape(str(ctx.get('fusion', '?')))}, loss weights {ctx.get('loss_weights', '?')}, "
                 f"step {ctx.get('checkpoint_step', '?')}; labels from ik.target {ctx.get('ik_target', '?')}. "
                 "Paper: Kerzel, Abawi, Eppe, Wermter, IEEE TCDS 2020 (ResNet-152, 7,500 validation samples).</p>")
    summary = [
        ["Detection mAP (VOC, IoU &ge; 0.5)", _num(det["map50"]), f"{PAPER_MAP:.4f} (ResNet-152; Table II: {PAPER_BACKBONE_MAP['Resnet152']})"],
        ["Visuomotor MSE (normalised joints)", _num(vm["mse"]), "0.0347 &ndash; 0.0364 (ablation, Fig. 9)"],
        ["Control: constant predictor MSE", _num(ctl["constant_mse"]), "&ndash;"],
        ["Control: shuffled sentences MSE", _num(ctl["shuffled_sentence_mse"]), "&ndash;"],
        ["Pearson r (cell mAP vs instances)", _num(bias["pearson_r"]), f"{PAPER_PEARSON_R} (p &lt; {PAPER_PEARSON_P_BELOW})"],
        ["Pearson p", _num(bias["pearson_p"], ".3g"), f"&lt; {PAPER_PEARSON_P_BELOW}"],
        ["Reach success rate (within half a block edge)", _num(reach["success_rate"]), "&ndash; (not in the paper)"],
        ["Wrong-object rate", _num(reach["wrong_object_rate"]), f"&ndash; (robot study: ~{PAPER_WRONG_OBJECT_SHARE:.0%} of failed grasps)"],
        ["Mean grasp distance to target (m)", _num(reach["mean_distance_m"]), "&ndash;"],
    ]
    parts.append("<h2>Summary</h2>" + _table(["figure", "ours", "paper"], summary))
    notes = [v for v in (det.get("note"), bias.get("note")) if v]
    for note in notes:
        parts.append(f"<p class='note'>{html.escape(note)}</p>")

    parts.append("<h2>Detection</h2>")
    parts.append("<p>PASCAL VOC protocol: per class, detections in decreasing score order match the unmatched "
                 "ground-truth box of the same class with the largest IoU; IoU &ge; "
                 f"{det['iou_threshold']} is a hit, a duplicate or a wrong class a false positive; AP is the area "
                 "under the all-point interpolated precision-recall curve; mAP the mean over the classes with "
                 f"ground truth. {_num(det['detections'])} detections on {_num(det['instances'])} visible blocks; "
                 f"{_num(det['unattributed_detections'])} false positives overlap no block at all.</p>")
    pc = tables["per_class"]
    rows = [[html.escape(r["class"]), _num(int(r["instances"])), _num(r["ap"]),
             _num(None if r["paper_instances"] is None else int(r["paper_instances"])), _num(r["paper_ap"])]
            for r in pc.to_dict("records")]
    rows.append(["<b>mean average precision</b>", _num(det["instances"]), f"<b>{_num(det['map50'])}</b>",
                 _num(sum(v[0] for v in PAPER_CLASS_AP.values())), f"<b>{PAPER_MAP:.4f}</b>"])
    parts.append("<div class='two'><div>" + _table(["class", "instances", "AP (ours)", "instances (paper)", "AP (paper)"], rows)
                 + "</div><div>" + _table(["backbone (paper, Table II)", "mAP"],
                                          [[k, f"{v:.3f}"] for k, v in PAPER_BACKBONE_MAP.items()]) + "</div></div>")
    for key, alt in (("per_class", "AP per class, ours beside the paper's Table III"),
                     ("pr_curves", "Precision-recall curves per class")):
        if key in figures:
            parts.append(_img(figures[key], alt))

    parts.append("<h2>Location bias</h2>")
    low = bias.get("lowest_map_cell")
    low_txt = "n/a" if low is None else f"({low[0] + 1},{low[1] + 1}) with mAP {_num(bias.get('lowest_map'))}"
    parts.append(f"<p>mAP per grid cell (a detection belongs to the cell of the block it matches, or, when it "
                 f"matches none, of the block it overlaps most) against the number of validation instances in the "
                 f"cell, over the {bias['cells']} cells with instances. Ours: r = {_num(bias['pearson_r'])}, "
                 f"p = {_num(bias['pearson_p'], '.3g')}; lowest cell {low_txt}. Paper: r(64) = {PAPER_PEARSON_R}, "
                 f"p &lt; {PAPER_PEARSON_P_BELOW}; lowest mAP at ({PAPER_LOWEST_CELL[0]},{PAPER_LOWEST_CELL[1]}) "
                 f"(occlusion), most blocks at ({PAPER_DENSEST_CELL[0]},{PAPER_DENSEST_CELL[1]}). Cells are named "
                 "1-based as in the paper; (8,8) is the nearest leftmost from the robot.</p>")
    for key, alt in (("heatmaps", "Block distribution and mAP per grid cell"),
                     ("bias", "mAP against instances per cell")):
        if key in figures:
            parts.append(_img(figures[key], alt))

    parts.append("<h2>Visuomotor</h2>")
    parts.append(f"<p>MSE on the joints normalised to [0, 1] by the training split's min/max (the original "
                 f"code's normalisation, so comparable with the paper's figures): "
                 f"<b>{_num(vm['mse'])}</b>; mean absolute error {_num(vm['mae_deg_mean'], '.2f')} deg.</p>")
    abl = [[k, f"{v[0]:.4f} &plusmn; {v[1]:.4f}"] for k, v in PAPER_ABLATION_MSE.items()]
    pj = tables["per_joint"]
    jrows = [[html.escape(r["joint"]), _num(r["mse_norm"]), _num(r["mae_deg"], ".2f"), _num(r["rmse_deg"], ".2f"),
              _num(r["p95_deg"], ".2f")] for r in pj.to_dict("records")]
    parts.append("<div class='two'><div>" + _table(["joint", "MSE (norm.)", "mean |err| deg", "RMS deg", "95th pct deg"], jrows)
                 + "</div><div>" + _table(["paper's ablation (ResNet-152, 3 runs)", "validation MSE"], abl) + "</div></div>")
    bb = tables["mse_by_blocks"]
    parts.append(_table(["blocks in scene", "samples", "MSE", "MSE shuffled sentences", "MSE constant"],
                        [[int(r["n_blocks"]), _num(int(r["samples"])), _num(r["mse"]), _num(r["shuffled_mse"]),
                          _num(r["constant_mse"])] for r in bb.to_dict("records")]))
    if vm.get("mse_by_variant"):
        parts.append(_table(["variant (0 clean, 1-3 noisy)", "samples", "MSE"],
                            [[k, _num(v["samples"]), _num(v["mse"])] for k, v in vm["mse_by_variant"].items()]))
    for key, alt in (("mse", "MSE: ours, the controls and the paper's ablation; by number of blocks"),
                     ("joint_errors", "Absolute error per joint (degrees)")):
        if key in figures:
            parts.append(_img(figures[key], alt))

    parts.append("<h2>Controls</h2>")
    parts.append(_table(["predictor", "MSE", "what it tells"], [
        ["the model", _num(ctl["model_mse"]), "&ndash;"],
        ["constant: mean training joints", _num(ctl["constant_mse"]), "the model learned something iff it is below this"],
        ["the model, each sentence replaced by another validation sample's", _num(ctl["shuffled_sentence_mse"]),
         "the model uses the sentence iff this is above the model's MSE"],
    ]))
    parts.append(f"<p class='small'>The shuffle is a seeded derangement (params seed); "
                 f"{_num(100 * ctl['shuffled_identical_fraction'], '.1f')}% of the samples received an identical "
                 "sentence text by chance.</p>")

    pb = tables.get("per_background")
    if pb is not None and len(pb):
        ev = m.get("evaluated", {})
        parts.append("<h2>Fitting and generalising, per background</h2>")
        parts.append(f"<p>Validation: {_num(ev.get('val_samples'))} of the {_num(ev.get('val_samples_in_split'))} "
                     "validation samples (the first of the shards' seeded order; `evaluate.max_samples`), on the three "
                     "held-out backgrounds, whose camera poses the model never saw. Training: the first "
                     f"{_num(ev.get('train_samples'))} training samples (`evaluate.train_samples`). A model that fits "
                     "but does not generalise is good on the training rows only.</p>")
        parts.append(_table(["split", "background", "samples", "MSE", "MSE / constant", "shuffled / model", "mAP@0.5",
                             "reach success", "wrong object"],
                            [[r["split"], html.escape(str(r["background_id"])), _num(int(r["samples"])), _num(r["mse"]),
                              _num(r["mse"] / r["constant_mse"] if r["constant_mse"] else None, ".2f"),
                              _num(r["shuffled_mse"] / r["mse"] if r["mse"] else None, ".2f"),
                              _num(None if r["map50"] != r["map50"] else r["map50"], ".3f"), _num(r["reach_success"], ".3f"),
                              _num(r["wrong_object"], ".3f")] for r in pb.to_dict("records")]))

    parts.append("<h2>Simulated reach</h2>")
    parts.append(f"<p>The predicted angles through MuJoCo forward kinematics of NICO's left arm; success = grasp site "
                 f"within {_num(1000 * reach['radius_m'], '.1f')} mm (half a block edge) of the target block's centre; "
                 "wrong object = the block nearest the grasp site is not the target. "
                 f"Success {_num(reach['success_rate'])}, wrong object {_num(reach['wrong_object_rate'])}, mean distance "
                 f"{_num(1000 * reach['mean_distance_m'], '.1f')} mm (median {_num(1000 * reach['median_distance_m'], '.1f')} mm). "
                 f"Check of the geometry: the ground-truth angles reach {_num(reach['oracle_success_rate'])} "
                 f"(mean distance {_num(1000 * reach['oracle_mean_distance_m'], '.2f')} mm).</p>")
    rb = tables["reach_by_same_class"]
    parts.append(_table(["blocks of the target's class", "samples", "success", "wrong object", "mean distance (mm)"],
                        [[int(r["same_class_blocks"]), _num(int(r["samples"])), _num(r["success_rate"]),
                          _num(r["wrong_object_rate"]), _num(1000 * r["mean_distance_m"], ".1f")]
                         for r in rb.to_dict("records")]))
    if "reach" in figures:
        parts.append(_img(figures["reach"], "Reach distances and rates by class ambiguity"))
    if "examples" in figures:
        parts.append("<h2>Examples</h2><p class='small'>Green boxes: ground truth; orange: detections (class, score); "
                     "yellow cross: the predicted grasp point; green circle: the target's centre (both projected "
                     "with the background's calibration).</p>")
        parts.append(_img(figures["examples"], "Validation examples"))
    parts.append("<h2>Files</h2><p class='small'>reports/metrics.json (every figure above), "
                 "reports/evaluate/*.csv (tables, per-sample predictions), reports/evaluate/figures/*.png.</p>")
    parts.append(IMAGE_CHECK + "</body></html>\n")
    return "".join(parts)


def write_report(reports_dir: Path, res: Any, metrics: Mapping[str, Any]) -> list[Path]:
    """CSV tables, PNG figures and index.html under reports_dir; returns the files written."""
    reports_dir = Path(reports_dir)
    fig_dir = reports_dir / FIGURES
    written: list[Path] = []
    for name, df in res.tables.items():
        p = reports_dir / TABLES / f"{name}.csv"
        with atomic_path(p) as tmp:
            df.to_csv(tmp, index=False, float_format="%.6g")
        written.append(p)
    figures: dict[str, Path] = {
        "per_class": fig_per_class(res.tables["per_class"], fig_dir / "per_class_ap.png"),
        "pr_curves": fig_pr_curves(res.detection, res.class_names, fig_dir / "pr_curves.png"),
        "heatmaps": fig_heatmaps(res.tables["per_cell"], int(np.sqrt(len(res.tables["per_cell"]))), fig_dir / "cell_heatmaps.png"),
        "bias": fig_bias_scatter(res.tables["per_cell"], metrics["bias"], fig_dir / "bias_scatter.png"),
        "mse": fig_mse(metrics, res.tables["mse_by_blocks"], fig_dir / "mse.png"),
        "joint_errors": fig_joint_errors(res.errors_deg, res.joint_names, fig_dir / "joint_errors.png"),
        "reach": fig_reach(res.distances_m, res.radius_m, res.tables["reach_by_same_class"], fig_dir / "reach.png"),
    }
    ex = fig_examples(res.examples, fig_dir / "examples.png")
    if ex is not None:
        figures["examples"] = ex
    else:
        stale = fig_dir / "examples.png"
        stale.unlink(missing_ok=True)  # evaluate.examples: 0 must not leave an old picture behind
    written += list(figures.values())
    page = reports_dir / "index.html"
    write_text(page, build_html(metrics, res.tables, figures))
    written.append(page)
    return written
