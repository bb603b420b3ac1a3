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
Modules: `studies` (the runs each study queues), `dvc_queue` (dvc queue and wait), `exp_show`
(`dvc exp show --json` read), `tables` (the reports); the command line is `__main__`.
"""

from tools.experiments.dvc_queue import dvc, queue, run_queue, show
from tools.experiments.exp_show import ExpResult, flatten, parse_exp_show
from tools.experiments.studies import (
    ABLATION_ROWS,
    BACKBONES,
    DEFAULT_SEEDS,
    PAPER_PROFILE,
    PROFILES,
    STUDY_PREFIX,
    ExpSpec,
    ablation_specs,
    backbone_specs,
    paper_specs,
    parse_overrides,
)
from tools.experiments.tables import EVAL_METRICS, TRAIN_METRICS, ablation_table, backbone_table, mean_std, report

__all__ = [
    "ABLATION_ROWS",
    "BACKBONES",
    "DEFAULT_SEEDS",
    "EVAL_METRICS",
    "PAPER_PROFILE",
    "PROFILES",
    "STUDY_PREFIX",
    "TRAIN_METRICS",
    "ExpResult",
    "ExpSpec",
    "ablation_specs",
    "ablation_table",
    "backbone_specs",
    "backbone_table",
    "dvc",
    "flatten",
    "mean_std",
    "paper_specs",
    "parse_exp_show",
    "parse_overrides",
    "queue",
    "report",
    "run_queue",
    "show",
]
