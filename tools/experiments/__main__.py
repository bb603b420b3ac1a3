"""The command line of tools.experiments: queue a study, run the queue, write the reports."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from core.errors import InputError
from core.log import Stopwatch, get_logger
from tools import experiments
from tools.experiments.dvc_queue import queue, run_queue, show
from tools.experiments.studies import (
    DEFAULT_SEEDS,
    PROFILES,
    STAGE,
    STUDY_PREFIX,
    ablation_specs,
    backbone_specs,
    paper_specs,
)
from tools.experiments.tables import report


def main(argv: Sequence[str] | None = None) -> None:
    description = (experiments.__doc__ or "").split("\n")[0]
    ap = argparse.ArgumentParser(prog="python -m tools.experiments", description=description)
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
