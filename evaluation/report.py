"""The evaluation report: CSV tables, PNG figures (matplotlib) and one self-contained HTML page
(reports/index.html, every image inlined as base64) with the paper's figures beside ours.

The paper's numbers (specs/paper.md, from Kerzel et al. 2020, Tables II-III and Fig. 9) are
constants in evaluation/paper.py; its heat-map figures are not available as data, so their
reported values (Pearson r, the lowest cell) stand beside our heat maps. The page's sections are
evaluation/report_sections.py's.
"""

from __future__ import annotations

from collections.abc import Mapping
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
from evaluation.report_sections import (
    bias_section,
    controls_section,
    detection_section,
    examples_section,
    files_section,
    per_background_section,
    reach_section,
    summary_section,
    title_section,
    visuomotor_section,
)

TABLES = "evaluate"
METRICS_NAME = "metrics.json"  # in the reports folder, beside index.html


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
    """The report page (figures inlined): its sections (evaluation/report_sections.py) in order."""
    sections = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>NICO visuomotor evaluation</title>"
        f"<style>{CSS}</style></head><body>",
        title_section(metrics),
        summary_section(metrics),
        detection_section(metrics, tables, figures),
        bias_section(metrics, figures),
        visuomotor_section(metrics, tables, figures),
        controls_section(metrics),
        per_background_section(metrics, tables),
        reach_section(metrics, tables, figures),
        examples_section(figures),
        files_section(),
        IMAGE_CHECK + "</body></html>\n",
    ]
    return "".join(sections)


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
