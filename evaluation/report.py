"""The evaluation report: CSV tables, PNG figures (matplotlib) and one self-contained HTML page
(reports/index.html, every image inlined as base64) with the paper's figures beside ours.

The paper's numbers (specs/paper.md, from Kerzel et al. 2020, Tables II-III and Fig. 9) are
copied here as constants; its heat-map figures are not available as data, so their reported
values (Pearson r, the lowest cell) stand beside our heat maps.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from core.files import atomic_path, write_text
from evaluation.figures import (
    FIGURES,
    fig_bias_scatter,
    fig_examples,
    fig_heatmaps,
    fig_joint_errors,
    fig_mse,
    fig_per_class,
    fig_pr_curves,
    fig_reach,
)
from evaluation.paper import (
    PAPER_ABLATION_MSE,
    PAPER_BACKBONE_MAP,
    PAPER_CLASS_AP,
    PAPER_DENSEST_CELL,
    PAPER_LOWEST_CELL,
    PAPER_MAP,
    PAPER_PEARSON_P_BELOW,
    PAPER_PEARSON_R,
    PAPER_WRONG_OBJECT_SHARE,
)

TABLES = "evaluate"


def _img(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return (
        f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'
        f"<figcaption>{html.escape(alt)}</figcaption></figure>"
    )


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
    parts = [
        f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>NICO visuomotor evaluation</title>"
        f"<style>{CSS}</style></head><body>"
    ]
    parts.append("<h1>Shared visuomotor model: evaluation on the validation set</h1>")
    ev = m.get("evaluated", {})
    part = (
        f" (the first of the {_num(ev['val_samples_in_split'])} in the shards' seeded order: evaluate.max_samples)"
        if ev.get("val_samples_in_split", 0) > m["samples"]
        else ""
    )
    parts.append(
        f"<p class='small'>{_num(m['samples'])} validation samples{part}; model "
        f"{html.escape(str(ctx.get('backbone', '?')))} at input {ctx.get('input_size', '?')}, "
        f"fusion {html.escape(str(ctx.get('fusion', '?')))}, loss weights {ctx.get('loss_weights', '?')}, "
        f"step {ctx.get('checkpoint_step', '?')}; labels from ik.target {ctx.get('ik_target', '?')}. "
        "Paper: Kerzel, Abawi, Eppe, Wermter, IEEE TCDS 2020 (ResNet-152, 7,500 validation samples).</p>"
    )
    summary = [
        [
            "Detection mAP (VOC, IoU &ge; 0.5)",
            _num(det["map50"]),
            f"{PAPER_MAP:.4f} (ResNet-152; Table II: {PAPER_BACKBONE_MAP['Resnet152']})",
        ],
        ["Visuomotor MSE (normalised joints)", _num(vm["mse"]), "0.0347 &ndash; 0.0364 (ablation, Fig. 9)"],
        ["Control: constant predictor MSE", _num(ctl["constant_mse"]), "&ndash;"],
        ["Control: shuffled sentences MSE", _num(ctl["shuffled_sentence_mse"]), "&ndash;"],
        [
            "Pearson r (cell mAP vs instances)",
            _num(bias["pearson_r"]),
            f"{PAPER_PEARSON_R} (p &lt; {PAPER_PEARSON_P_BELOW})",
        ],
        ["Pearson p", _num(bias["pearson_p"], ".3g"), f"&lt; {PAPER_PEARSON_P_BELOW}"],
        ["Reach success rate (within half a block edge)", _num(reach["success_rate"]), "&ndash; (not in the paper)"],
        [
            "Wrong-object rate",
            _num(reach["wrong_object_rate"]),
            f"&ndash; (robot study: ~{PAPER_WRONG_OBJECT_SHARE:.0%} of failed grasps)",
        ],
        ["Mean grasp distance to target (m)", _num(reach["mean_distance_m"]), "&ndash;"],
    ]
    parts.append("<h2>Summary</h2>" + _table(["figure", "ours", "paper"], summary))
    notes = [v for v in (det.get("note"), bias.get("note")) if v]
    for note in notes:
        parts.append(f"<p class='note'>{html.escape(note)}</p>")

    parts.append("<h2>Detection</h2>")
    parts.append(
        "<p>PASCAL VOC protocol: per class, detections in decreasing score order match the unmatched "
        "ground-truth box of the same class with the largest IoU; IoU &ge; "
        f"{det['iou_threshold']} is a hit, a duplicate or a wrong class a false positive; AP is the area "
        "under the all-point interpolated precision-recall curve; mAP the mean over the classes with "
        f"ground truth. {_num(det['detections'])} detections on {_num(det['instances'])} visible blocks; "
        f"{_num(det['unattributed_detections'])} false positives overlap no block at all.</p>"
    )
    pc = tables["per_class"]
    rows = [
        [
            html.escape(r["class"]),
            _num(int(r["instances"])),
            _num(r["ap"]),
            _num(None if r["paper_instances"] is None else int(r["paper_instances"])),
            _num(r["paper_ap"]),
        ]
        for r in pc.to_dict("records")
    ]
    rows.append(
        [
            "<b>mean average precision</b>",
            _num(det["instances"]),
            f"<b>{_num(det['map50'])}</b>",
            _num(sum(v[0] for v in PAPER_CLASS_AP.values())),
            f"<b>{PAPER_MAP:.4f}</b>",
        ]
    )
    parts.append(
        "<div class='two'><div>"
        + _table(["class", "instances", "AP (ours)", "instances (paper)", "AP (paper)"], rows)
        + "</div><div>"
        + _table(["backbone (paper, Table II)", "mAP"], [[k, f"{v:.3f}"] for k, v in PAPER_BACKBONE_MAP.items()])
        + "</div></div>"
    )
    for key, alt in (
        ("per_class", "AP per class, ours beside the paper's Table III"),
        ("pr_curves", "Precision-recall curves per class"),
    ):
        if key in figures:
            parts.append(_img(figures[key], alt))

    parts.append("<h2>Location bias</h2>")
    low = bias.get("lowest_map_cell")
    low_txt = "n/a" if low is None else f"({low[0] + 1},{low[1] + 1}) with mAP {_num(bias.get('lowest_map'))}"
    parts.append(
        f"<p>mAP per grid cell (a detection belongs to the cell of the block it matches, or, when it "
        f"matches none, of the block it overlaps most) against the number of validation instances in the "
        f"cell, over the {bias['cells']} cells with instances. Ours: r = {_num(bias['pearson_r'])}, "
        f"p = {_num(bias['pearson_p'], '.3g')}; lowest cell {low_txt}. Paper: r(64) = {PAPER_PEARSON_R}, "
        f"p &lt; {PAPER_PEARSON_P_BELOW}; lowest mAP at ({PAPER_LOWEST_CELL[0]},{PAPER_LOWEST_CELL[1]}) "
        f"(occlusion), most blocks at ({PAPER_DENSEST_CELL[0]},{PAPER_DENSEST_CELL[1]}). Cells are named "
        "1-based as in the paper; (8,8) is the nearest leftmost from the robot.</p>"
    )
    for key, alt in (
        ("heatmaps", "Block distribution and mAP per grid cell"),
        ("bias", "mAP against instances per cell"),
    ):
        if key in figures:
            parts.append(_img(figures[key], alt))

    parts.append("<h2>Visuomotor</h2>")
    parts.append(
        f"<p>MSE on the joints normalised to [0, 1] by the training split's min/max (the original "
        f"code's normalisation, so comparable with the paper's figures): "
        f"<b>{_num(vm['mse'])}</b>; mean absolute error {_num(vm['mae_deg_mean'], '.2f')} deg.</p>"
    )
    abl = [[k, f"{v[0]:.4f} &plusmn; {v[1]:.4f}"] for k, v in PAPER_ABLATION_MSE.items()]
    pj = tables["per_joint"]
    jrows = [
        [
            html.escape(r["joint"]),
            _num(r["mse_norm"]),
            _num(r["mae_deg"], ".2f"),
            _num(r["rmse_deg"], ".2f"),
            _num(r["p95_deg"], ".2f"),
        ]
        for r in pj.to_dict("records")
    ]
    parts.append(
        "<div class='two'><div>"
        + _table(["joint", "MSE (norm.)", "mean |err| deg", "RMS deg", "95th pct deg"], jrows)
        + "</div><div>"
        + _table(["paper's ablation (ResNet-152, 3 runs)", "validation MSE"], abl)
        + "</div></div>"
    )
    bb = tables["mse_by_blocks"]
    parts.append(
        _table(
            ["blocks in scene", "samples", "MSE", "MSE shuffled sentences", "MSE constant"],
            [
                [
                    int(r["n_blocks"]),
                    _num(int(r["samples"])),
                    _num(r["mse"]),
                    _num(r["shuffled_mse"]),
                    _num(r["constant_mse"]),
                ]
                for r in bb.to_dict("records")
            ],
        )
    )
    if vm.get("mse_by_variant"):
        parts.append(
            _table(
                ["variant (0 clean, 1-3 noisy)", "samples", "MSE"],
                [[k, _num(v["samples"]), _num(v["mse"])] for k, v in vm["mse_by_variant"].items()],
            )
        )
    for key, alt in (
        ("mse", "MSE: ours, the controls and the paper's ablation; by number of blocks"),
        ("joint_errors", "Absolute error per joint (degrees)"),
    ):
        if key in figures:
            parts.append(_img(figures[key], alt))

    parts.append("<h2>Controls</h2>")
    parts.append(
        _table(
            ["predictor", "MSE", "what it tells"],
            [
                ["the model", _num(ctl["model_mse"]), "&ndash;"],
                [
                    "constant: mean training joints",
                    _num(ctl["constant_mse"]),
                    "the model learned something iff it is below this",
                ],
                [
                    "the model, each sentence replaced by another validation sample's",
                    _num(ctl["shuffled_sentence_mse"]),
                    "the model uses the sentence iff this is above the model's MSE",
                ],
            ],
        )
    )
    parts.append(
        f"<p class='small'>The shuffle is a seeded derangement (params seed); "
        f"{_num(100 * ctl['shuffled_identical_fraction'], '.1f')}% of the samples received an identical "
        "sentence text by chance.</p>"
    )

    pb = tables.get("per_background")
    if pb is not None and len(pb):
        ev = m.get("evaluated", {})
        parts.append("<h2>Fitting and generalising, per background</h2>")
        parts.append(
            f"<p>Validation: {_num(ev.get('val_samples'))} of the {_num(ev.get('val_samples_in_split'))} "
            "validation samples (the first of the shards' seeded order; `evaluate.max_samples`), on the three "
            "held-out backgrounds, whose camera poses the model never saw. Training: the first "
            f"{_num(ev.get('train_samples'))} training samples (`evaluate.train_samples`). A model that fits "
            "but does not generalise is good on the training rows only.</p>"
        )
        parts.append(
            _table(
                [
                    "split",
                    "background",
                    "samples",
                    "MSE",
                    "MSE / constant",
                    "shuffled / model",
                    "mAP@0.5",
                    "reach success",
                    "wrong object",
                ],
                [
                    [
                        r["split"],
                        html.escape(str(r["background_id"])),
                        _num(int(r["samples"])),
                        _num(r["mse"]),
                        _num(r["mse"] / r["constant_mse"] if r["constant_mse"] else None, ".2f"),
                        _num(r["shuffled_mse"] / r["mse"] if r["mse"] else None, ".2f"),
                        _num(None if r["map50"] != r["map50"] else r["map50"], ".3f"),
                        _num(r["reach_success"], ".3f"),
                        _num(r["wrong_object"], ".3f"),
                    ]
                    for r in pb.to_dict("records")
                ],
            )
        )

    parts.append("<h2>Simulated reach</h2>")
    parts.append(
        f"<p>The predicted angles through MuJoCo forward kinematics of NICO's left arm; success = grasp site "
        f"within {_num(1000 * reach['radius_m'], '.1f')} mm (half a block edge) of the target block's centre; "
        "wrong object = the block nearest the grasp site is not the target. "
        f"Success {_num(reach['success_rate'])}, wrong object {_num(reach['wrong_object_rate'])}, mean distance "
        f"{_num(1000 * reach['mean_distance_m'], '.1f')} mm "
        f"(median {_num(1000 * reach['median_distance_m'], '.1f')} mm). "
        f"Check of the geometry: the ground-truth angles reach {_num(reach['oracle_success_rate'])} "
        f"(mean distance {_num(1000 * reach['oracle_mean_distance_m'], '.2f')} mm).</p>"
    )
    rb = tables["reach_by_same_class"]
    parts.append(
        _table(
            ["blocks of the target's class", "samples", "success", "wrong object", "mean distance (mm)"],
            [
                [
                    int(r["same_class_blocks"]),
                    _num(int(r["samples"])),
                    _num(r["success_rate"]),
                    _num(r["wrong_object_rate"]),
                    _num(1000 * r["mean_distance_m"], ".1f"),
                ]
                for r in rb.to_dict("records")
            ],
        )
    )
    if "reach" in figures:
        parts.append(_img(figures["reach"], "Reach distances and rates by class ambiguity"))
    if "examples" in figures:
        parts.append(
            "<h2>Examples</h2><p class='small'>Green boxes: ground truth; orange: detections (class, score); "
            "yellow cross: the predicted grasp point; green circle: the target's centre (both projected "
            "with the background's calibration).</p>"
        )
        parts.append(_img(figures["examples"], "Validation examples"))
    parts.append(
        "<h2>Files</h2><p class='small'>reports/metrics.json (every figure above), "
        "reports/evaluate/*.csv (tables, per-sample predictions), reports/evaluate/figures/*.png.</p>"
    )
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
        "heatmaps": fig_heatmaps(
            res.tables["per_cell"], int(np.sqrt(len(res.tables["per_cell"]))), fig_dir / "cell_heatmaps.png"
        ),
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
