"""The sections of the report page (evaluation/report.py's build_html joins them): each returns its
HTML, from metrics.json's content, the report's tables and the written figures (inlined as base64)."""

from __future__ import annotations

import base64
import html
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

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


def inline_figure(path: Path, alt: str) -> str:
    """A PNG file as a <figure> with the image inlined and `alt` as its caption."""
    data = base64.b64encode(path.read_bytes()).decode()
    return (
        f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'
        f"<figcaption>{html.escape(alt)}</figcaption></figure>"
    )


def inline_figures(figures: Mapping[str, Path], captions: Sequence[tuple[str, str]]) -> str:
    """The figures of `captions` (key, caption) that were written, in that order."""
    return "".join(inline_figure(figures[key], alt) for key, alt in captions if key in figures)


def format_number(value: Any, fmt: str = ".4f") -> str:
    """A figure for the page: n/a for None and NaN, integers with thousands separators, else `fmt`."""
    if value is None or (isinstance(value, float) and value != value):
        return "<i>n/a</i>"
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return f"{int(value):,}"
    return format(float(value), fmt)


def html_table(header: Sequence[str], rows: Sequence[Sequence[Any]], css_class: str = "") -> str:
    """A table; the header is escaped, the cells are HTML already."""
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{cell}</td>" for cell in row) + "</tr>" for row in rows)
    return f'<table class="{css_class}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def side_by_side(left: str, right: str) -> str:
    """Two blocks of HTML next to each other."""
    return "<div class='two'><div>" + left + "</div><div>" + right + "</div></div>"


def title_section(metrics: Mapping[str, Any]) -> str:
    """The heading and what was evaluated: samples, model, labels, the paper."""
    context = metrics.get("context", {})
    evaluated = metrics.get("evaluated", {})
    part = (
        f" (the first of the {format_number(evaluated['val_samples_in_split'])} in the shards' seeded order: "
        "evaluate.max_samples)"
        if evaluated.get("val_samples_in_split", 0) > metrics["samples"]
        else ""
    )
    return "<h1>Shared visuomotor model: evaluation on the validation set</h1>" + (
        f"<p class='small'>{format_number(metrics['samples'])} validation samples{part}; model "
        f"{html.escape(str(context.get('backbone', '?')))} at input {context.get('input_size', '?')}, "
        f"fusion {html.escape(str(context.get('fusion', '?')))}, loss weights {context.get('loss_weights', '?')}, "
        f"step {context.get('checkpoint_step', '?')}; labels from ik.target {context.get('ik_target', '?')}. "
        "Paper: Kerzel, Abawi, Eppe, Wermter, IEEE TCDS 2020 (ResNet-152, 7,500 validation samples).</p>"
    )


def summary_section(metrics: Mapping[str, Any]) -> str:
    """The headline figures beside the paper's, then the notes on undefined ones."""
    detection, visuomotor, controls = metrics["detection"], metrics["visuomotor"], metrics["controls"]
    reach, bias = metrics["reach"], metrics["bias"]
    rows = [
        [
            "Detection mAP (VOC, IoU &ge; 0.5)",
            format_number(detection["map50"]),
            f"{PAPER_MAP:.4f} (ResNet-152; Table II: {PAPER_BACKBONE_MAP['Resnet152']})",
        ],
        [
            "Visuomotor MSE (normalised joints)",
            format_number(visuomotor["mse"]),
            "0.0347 &ndash; 0.0364 (ablation, Fig. 9)",
        ],
        ["Control: constant predictor MSE", format_number(controls["constant_mse"]), "&ndash;"],
        ["Control: shuffled sentences MSE", format_number(controls["shuffled_sentence_mse"]), "&ndash;"],
        [
            "Pearson r (cell mAP vs instances)",
            format_number(bias["pearson_r"]),
            f"{PAPER_PEARSON_R} (p &lt; {PAPER_PEARSON_P_BELOW})",
        ],
        ["Pearson p", format_number(bias["pearson_p"], ".3g"), f"&lt; {PAPER_PEARSON_P_BELOW}"],
        [
            "Reach success rate (within half a block edge)",
            format_number(reach["success_rate"]),
            "&ndash; (not in the paper)",
        ],
        [
            "Wrong-object rate",
            format_number(reach["wrong_object_rate"]),
            f"&ndash; (robot study: ~{PAPER_WRONG_OBJECT_SHARE:.0%} of failed grasps)",
        ],
        ["Mean grasp distance to target (m)", format_number(reach["mean_distance_m"]), "&ndash;"],
    ]
    notes = [note for note in (detection.get("note"), bias.get("note")) if note]
    return (
        "<h2>Summary</h2>"
        + html_table(["figure", "ours", "paper"], rows)
        + "".join(f"<p class='note'>{html.escape(note)}</p>" for note in notes)
    )


def detection_section(metrics: Mapping[str, Any], tables: Mapping[str, Any], figures: Mapping[str, Path]) -> str:
    """The VOC protocol, AP per class beside the paper's Table III and the backbones of Table II."""
    detection = metrics["detection"]
    text = (
        "<h2>Detection</h2>"
        "<p>PASCAL VOC protocol: per class, detections in decreasing score order match the unmatched "
        "ground-truth box of the same class with the largest IoU; IoU &ge; "
        f"{detection['iou_threshold']} is a hit, a duplicate or a wrong class a false positive; AP is the area "
        "under the all-point interpolated precision-recall curve; mAP the mean over the classes with "
        f"ground truth. {format_number(detection['detections'])} detections on "
        f"{format_number(detection['instances'])} visible blocks; "
        f"{format_number(detection['unattributed_detections'])} false positives overlap no block at all.</p>"
    )
    rows = [
        [
            html.escape(row["class"]),
            format_number(int(row["instances"])),
            format_number(row["ap"]),
            format_number(None if row["paper_instances"] is None else int(row["paper_instances"])),
            format_number(row["paper_ap"]),
        ]
        for row in tables["per_class"].to_dict("records")
    ]
    rows.append(
        [
            "<b>mean average precision</b>",
            format_number(detection["instances"]),
            f"<b>{format_number(detection['map50'])}</b>",
            format_number(sum(v[0] for v in PAPER_CLASS_AP.values())),
            f"<b>{PAPER_MAP:.4f}</b>",
        ]
    )
    per_class = html_table(["class", "instances", "AP (ours)", "instances (paper)", "AP (paper)"], rows)
    backbones = html_table(
        ["backbone (paper, Table II)", "mAP"], [[name, f"{v:.3f}"] for name, v in PAPER_BACKBONE_MAP.items()]
    )
    captions = (
        ("per_class", "AP per class, ours beside the paper's Table III"),
        ("pr_curves", "Precision-recall curves per class"),
    )
    return text + side_by_side(per_class, backbones) + inline_figures(figures, captions)


def bias_section(metrics: Mapping[str, Any], figures: Mapping[str, Path]) -> str:
    """mAP per grid cell against the instances there (Pearson r), beside the paper's."""
    bias = metrics["bias"]
    low = bias.get("lowest_map_cell")
    low_txt = "n/a" if low is None else f"({low[0] + 1},{low[1] + 1}) with mAP {format_number(bias.get('lowest_map'))}"
    text = (
        "<h2>Location bias</h2>"
        f"<p>mAP per grid cell (a detection belongs to the cell of the block it matches, or, when it "
        f"matches none, of the block it overlaps most) against the number of validation instances in the "
        f"cell, over the {bias['cells']} cells with instances. Ours: r = {format_number(bias['pearson_r'])}, "
        f"p = {format_number(bias['pearson_p'], '.3g')}; lowest cell {low_txt}. Paper: r(64) = {PAPER_PEARSON_R}, "
        f"p &lt; {PAPER_PEARSON_P_BELOW}; lowest mAP at ({PAPER_LOWEST_CELL[0]},{PAPER_LOWEST_CELL[1]}) "
        f"(occlusion), most blocks at ({PAPER_DENSEST_CELL[0]},{PAPER_DENSEST_CELL[1]}). Cells are named "
        "1-based as in the paper; (8,8) is the nearest leftmost from the robot.</p>"
    )
    captions = (
        ("heatmaps", "Block distribution and mAP per grid cell"),
        ("bias", "mAP against instances per cell"),
    )
    return text + inline_figures(figures, captions)


def visuomotor_section(metrics: Mapping[str, Any], tables: Mapping[str, Any], figures: Mapping[str, Path]) -> str:
    """MSE on the normalised joints, per joint beside the paper's ablation, by blocks and variant."""
    visuomotor = metrics["visuomotor"]
    text = (
        "<h2>Visuomotor</h2>"
        f"<p>MSE on the joints normalised to [0, 1] by the training split's min/max (the original "
        f"code's normalisation, so comparable with the paper's figures): "
        f"<b>{format_number(visuomotor['mse'])}</b>; mean absolute error "
        f"{format_number(visuomotor['mae_deg_mean'], '.2f')} deg.</p>"
    )
    ablation = [[name, f"{v[0]:.4f} &plusmn; {v[1]:.4f}"] for name, v in PAPER_ABLATION_MSE.items()]
    joint_rows = [
        [
            html.escape(row["joint"]),
            format_number(row["mse_norm"]),
            format_number(row["mae_deg"], ".2f"),
            format_number(row["rmse_deg"], ".2f"),
            format_number(row["p95_deg"], ".2f"),
        ]
        for row in tables["per_joint"].to_dict("records")
    ]
    per_joint = html_table(["joint", "MSE (norm.)", "mean |err| deg", "RMS deg", "95th pct deg"], joint_rows)
    paper = html_table(["paper's ablation (ResNet-152, 3 runs)", "validation MSE"], ablation)
    by_blocks = html_table(
        ["blocks in scene", "samples", "MSE", "MSE shuffled sentences", "MSE constant"],
        [
            [
                int(row["n_blocks"]),
                format_number(int(row["samples"])),
                format_number(row["mse"]),
                format_number(row["shuffled_mse"]),
                format_number(row["constant_mse"]),
            ]
            for row in tables["mse_by_blocks"].to_dict("records")
        ],
    )
    by_variant = ""
    if visuomotor.get("mse_by_variant"):
        by_variant = html_table(
            ["variant (0 clean, 1-3 noisy)", "samples", "MSE"],
            [
                [k, format_number(v["samples"]), format_number(v["mse"])]
                for k, v in visuomotor["mse_by_variant"].items()
            ],
        )
    captions = (
        ("mse", "MSE: ours, the controls and the paper's ablation; by number of blocks"),
        ("joint_errors", "Absolute error per joint (degrees)"),
    )
    return text + side_by_side(per_joint, paper) + by_blocks + by_variant + inline_figures(figures, captions)


def controls_section(metrics: Mapping[str, Any]) -> str:
    """The model against the constant predictor and against itself with shuffled sentences."""
    controls = metrics["controls"]
    rows = [
        ["the model", format_number(controls["model_mse"]), "&ndash;"],
        [
            "constant: mean training joints",
            format_number(controls["constant_mse"]),
            "the model learned something iff it is below this",
        ],
        [
            "the model, each sentence replaced by another validation sample's",
            format_number(controls["shuffled_sentence_mse"]),
            "the model uses the sentence iff this is above the model's MSE",
        ],
    ]
    return (
        "<h2>Controls</h2>"
        + html_table(["predictor", "MSE", "what it tells"], rows)
        + f"<p class='small'>The shuffle is a seeded derangement (params seed); "
        f"{format_number(100 * controls['shuffled_identical_fraction'], '.1f')}% of the samples received an "
        "identical sentence text by chance.</p>"
    )


def per_background_section(metrics: Mapping[str, Any], tables: Mapping[str, Any]) -> str:
    """Validation and training rows per background (fitting against generalising); empty without them."""
    table = tables.get("per_background")
    if table is None or not len(table):
        return ""
    evaluated = metrics.get("evaluated", {})
    text = (
        "<h2>Fitting and generalising, per background</h2>"
        f"<p>Validation: {format_number(evaluated.get('val_samples'))} of the "
        f"{format_number(evaluated.get('val_samples_in_split'))} validation samples (the first of the shards' "
        "seeded order; `evaluate.max_samples`), on the three held-out backgrounds, whose camera poses the model "
        f"never saw. Training: the first {format_number(evaluated.get('train_samples'))} training samples "
        "(`evaluate.train_samples`). A model that fits but does not generalise is good on the training rows "
        "only.</p>"
    )
    header = [
        "split",
        "background",
        "samples",
        "MSE",
        "MSE / constant",
        "shuffled / model",
        "mAP@0.5",
        "reach success",
        "wrong object",
    ]
    rows = [
        [
            row["split"],
            html.escape(str(row["background_id"])),
            format_number(int(row["samples"])),
            format_number(row["mse"]),
            format_number(row["mse"] / row["constant_mse"] if row["constant_mse"] else None, ".2f"),
            format_number(row["shuffled_mse"] / row["mse"] if row["mse"] else None, ".2f"),
            format_number(None if row["map50"] != row["map50"] else row["map50"], ".3f"),
            format_number(row["reach_success"], ".3f"),
            format_number(row["wrong_object"], ".3f"),
        ]
        for row in table.to_dict("records")
    ]
    return text + html_table(header, rows)


def reach_section(metrics: Mapping[str, Any], tables: Mapping[str, Any], figures: Mapping[str, Path]) -> str:
    """The predicted angles through the robot's forward kinematics: success, wrong object, distances."""
    reach = metrics["reach"]
    text = (
        "<h2>Simulated reach</h2>"
        f"<p>The predicted angles through MuJoCo forward kinematics of NICO's left arm; success = grasp site "
        f"within {format_number(1000 * reach['radius_m'], '.1f')} mm (half a block edge) of the target block's "
        "centre; wrong object = the block nearest the grasp site is not the target. "
        f"Success {format_number(reach['success_rate'])}, wrong object {format_number(reach['wrong_object_rate'])}, "
        f"mean distance {format_number(1000 * reach['mean_distance_m'], '.1f')} mm "
        f"(median {format_number(1000 * reach['median_distance_m'], '.1f')} mm). "
        f"Check of the geometry: the ground-truth angles reach {format_number(reach['oracle_success_rate'])} "
        f"(mean distance {format_number(1000 * reach['oracle_mean_distance_m'], '.2f')} mm).</p>"
    )
    kinds = reach.get("wrong_object_kinds")
    if kinds:
        text += (
            "<p>Where the arm went instead (shares of all samples): "
            f"a block on the target's own square, above or below it (the level is wrong) "
            f"{format_number(kinds['same_stack'])}; a block elsewhere of the target's class (the sentence's "
            f"relation is misread) {format_number(kinds['same_class'])}; a block elsewhere of another class "
            f"{format_number(kinds['other_class'])}.</p>"
        )
    by_class = html_table(
        ["blocks of the target's class", "samples", "success", "wrong object", "mean distance (mm)"],
        [
            [
                int(row["same_class_blocks"]),
                format_number(int(row["samples"])),
                format_number(row["success_rate"]),
                format_number(row["wrong_object_rate"]),
                format_number(1000 * row["mean_distance_m"], ".1f"),
            ]
            for row in tables["reach_by_same_class"].to_dict("records")
        ],
    )
    return text + by_class + inline_figures(figures, (("reach", "Reach distances and rates by class ambiguity"),))


def examples_section(figures: Mapping[str, Path]) -> str:
    """The example pictures and their legend; empty without them."""
    if "examples" not in figures:
        return ""
    return (
        "<h2>Examples</h2><p class='small'>Green boxes: ground truth; orange: detections (class, score); "
        "yellow cross: the predicted grasp point; green circle: the target's centre (both projected "
        "with the background's calibration).</p>" + inline_figure(figures["examples"], "Validation examples")
    )


def files_section() -> str:
    """Where the figures of the page lie as files."""
    return (
        "<h2>Files</h2><p class='small'>reports/metrics.json (every figure above), "
        "reports/evaluate/*.csv (tables, per-sample predictions), reports/evaluate/figures/*.png.</p>"
    )
