"""Stage `etr`: read an ETR treebank (or generate one) and write the layout, scene, command and
sample tables to its output folder.

    python -m pipeline.etr --out ETR
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from core.cli import stage_main
from core.errors import InputError
from core.files import write_parquet, write_text
from core.log import Stopwatch, get_logger
from datagen.etr.discards import discard_summary
from datagen.etr.generator import GeneratorParams, generate, write_treebank
from datagen.etr.samples import build_samples
from datagen.etr.tables import treebank_tables
from datagen.etr.treebank import read_treebank
from pipeline.params import backgrounds as backgrounds_params
from pipeline.params import etr as etr_params
from pipeline.params import load_params

log = get_logger("etr")


def run(params: dict[str, Any], out: Path) -> dict[str, pd.DataFrame]:
    """Produce every table of the etr folder `out` from params; returns them."""
    etr = params["etr"]
    source = etr["source"]
    if source == "synthetic":
        gp = GeneratorParams.from_params(etr["generator"])
        layouts, scenes, commands, comments = generate(gp, int(params["seed"]))
        source = out / "treebank"
        write_treebank(source, layouts, scenes, commands, comments)
        log.info(
            "generated an ETR treebank: %d layouts, %d scenes, %d commands, %d annotated -> %s",
            len(layouts),
            len(scenes),
            len(commands),
            len(comments),
            source,
        )
    tb = read_treebank(
        source, discard_commented=bool(etr["discard_commented"]), max_words=int(etr["max_words"]) or None
    )
    tables = treebank_tables(tb)
    if tables["commands"].empty:
        write_text(out / "discarded.csv", tables["discarded"].to_csv(index=False))
        raise InputError(
            source,
            "commands",
            "no usable command left after discarding: "
            f"{discard_summary(tb)} (each item with its reason: {out / 'discarded.csv'})",
        )
    log.info("%s", discard_summary(tb))
    bg = params["backgrounds"]
    tables["samples"] = build_samples(
        tables["commands"], list(bg["ids"]), list(bg["val"]), int(params["seed"]), int(params["subset"])
    )
    for name in ("layouts", "scenes", "commands", "samples"):
        write_parquet(out / f"{name}.parquet", tables[name])
    write_text(out / "discarded.csv", tables["discarded"].to_csv(index=False))
    return tables


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="the etr folder")
    out = ap.parse_args(argv).out
    clock = Stopwatch()
    params = load_params(etr_params.SECTION, backgrounds_params.SECTION)
    tables = run(params, out)
    discarded = tables["discarded"]
    log.info(
        "read %s: kept %d layouts (%d start a scene), %d scenes, %d commands; discarded %d layouts, "
        "%d scenes, %d commands (reasons in %s)",
        params["etr"]["source"],
        tables["layouts"].layout_id.nunique(),
        tables["scenes"].before_layout_id.nunique(),
        len(tables["scenes"]),
        len(tables["commands"]),
        (discarded.kind == "layout").sum(),
        (discarded.kind == "scene").sum(),
        (discarded.kind == "command").sum(),
        out / "discarded.csv",
    )
    s = tables["samples"]
    log.info(
        "wrote %d samples (%s) to %s in %.1f s",
        len(s),
        ", ".join(f"{k} {v}" for k, v in s.split.value_counts().sort_index().items()),
        out / "samples.parquet",
        clock.seconds,
    )


if __name__ == "__main__":
    stage_main("etr", main)
