"""Stage `check_params`: every key of params.yaml checked, on every `dvc repro` that follows an edit of
the file, also when the edit concerns no stage (an unknown top-level key, a misspelt key beside a
tracked one): the stage depends on the whole file, and no other stage depends on it, so a
passing check reruns nothing else.

    python -m pipeline.check_params --out JSON

Writes JSON: the sections checked and the SHA-256 of the file they came from.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from core.cli import stage_main
from core.files import PARAMS_FILE, file_sha256, write_json
from core.log import Stopwatch, get_logger
from pipeline.params.all_sections import load_all_params

log = get_logger("check_params")


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="the record of the check (JSON)")
    out = ap.parse_args(argv).out
    clock = Stopwatch()
    params = load_all_params(PARAMS_FILE)  # an unknown, missing or bad key: its one line, status 1
    write_json(out, {"file": str(PARAMS_FILE), "sha256": file_sha256(PARAMS_FILE), "keys": sorted(params)})
    sections = ", ".join(sorted(params))
    log.info("checked every key of %s (%s); wrote %s in %.1f s", PARAMS_FILE, sections, out, clock.seconds)


if __name__ == "__main__":
    stage_main("check_params", main)
