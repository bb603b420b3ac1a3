"""Tool: the learning study, one row per training recipe -> reports/learning.md.

    python -m tools.learning list                    # the recipes and what each changes
    python -m tools.learning run RECIPE [RECIPE ...] # train + evaluate each on the workspace's data/shards
    python -m tools.learning record NAME             # record the workspace's `dvc repro` run
                                                     # (models/, metrics/train, reports/)
    python -m tools.learning report                  # reports/learning.md + reports/learning/curves.png

A recipe is params.yaml with a few overrides (`RECIPES`). `run` trains into data/learning/<name>/
(models, resume state: not tracked) and evaluates with the params' `evaluate` section (validation
backgrounds, and the first `evaluate.train_samples` training rows beside them); what a row needs
goes to reports/learning/<name>/: summary.json (recipe, wall times, the figures and the controls),
per_background.csv and the loss curves (dvclive TSVs). `report` tabulates every recorded run.
Runs are sequential: one heavy job at a time.
Modules: `recipes` (the recipes, apply_overrides), `runs` (run or record one), `report` (the
report and its curves); the command line is `__main__`.
"""

from tools.learning.recipes import CPU_V1, PRE_PRIOR, RECIPES, SHORT_EVAL, apply_overrides
from tools.learning.report import plot_curves, write_report
from tools.learning.runs import OUT, WORK, cpu_name, headline, record, run_recipe

__all__ = [
    "CPU_V1",
    "OUT",
    "PRE_PRIOR",
    "RECIPES",
    "SHORT_EVAL",
    "WORK",
    "apply_overrides",
    "cpu_name",
    "headline",
    "plot_curves",
    "record",
    "run_recipe",
    "write_report",
]
