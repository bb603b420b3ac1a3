"""The command line of tools.learning: list the recipes, run or record runs, write the report."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from core.errors import InputError
from core.log import get_logger
from pipeline.params.all_sections import load_all_params
from tools import learning
from tools.learning.recipes import RECIPES
from tools.learning.report import write_report
from tools.learning.runs import TOOL, record, run_recipe


def main(argv: list[str] | None = None) -> int:
    description = (learning.__doc__ or "").splitlines()[0]
    ap = argparse.ArgumentParser(prog="python -m tools.learning", description=description)
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list")
    r = sub.add_parser("run")
    r.add_argument("recipes", nargs="+")
    r.add_argument("--resume-from", help="start from this recorded run's resume state (one recipe only)")
    rec = sub.add_parser("record")
    rec.add_argument("name")
    rec.add_argument("--what", default="params.yaml as it is, through `dvc repro` (the README's first command)")
    rec.add_argument("--train-seconds", type=float, default=None)
    sub.add_parser("report")
    a = ap.parse_args(argv)
    if a.cmd == "record" and a.train_seconds is not None and not a.train_seconds > 0:
        ap.error(f"--train-seconds: {a.train_seconds}: expected the train stage's seconds, > 0")
    log = get_logger(TOOL)
    try:
        if a.cmd == "list":
            for k, (what, ov) in RECIPES.items():
                print(f"{k}: {what}\n    {json.dumps(ov)}")
        elif a.cmd == "run":
            base = load_all_params()
            if a.resume_from and len(a.recipes) != 1:
                ap.error("--resume-from takes one recipe")
            for name in a.recipes:
                log.info("wrote %s", run_recipe(name, base, a.resume_from))
            log.info("wrote %s", write_report())
        elif a.cmd == "record":
            log.info(
                "wrote %s",
                record(
                    a.name,
                    a.what,
                    {},
                    load_all_params(),
                    Path("models"),
                    Path("metrics/train"),
                    Path("reports"),
                    a.train_seconds,
                    None,
                ),
            )
            log.info("wrote %s", write_report())
        else:
            log.info("wrote %s", write_report())
    except InputError as e:
        log.error(str(e))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
