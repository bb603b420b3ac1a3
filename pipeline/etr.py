"""Stage `etr`: read an ETR treebank (or generate one) and write the layout, scene, command and
sample tables to data/etr/.

    python -m pipeline.etr
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd

from pipeline.common import stage_main, InputError, Stopwatch, get_logger, write_parquet, write_text
from pipeline.etr_format import Treebank, discard_summary, moved_block, moved_to, read_treebank
from pipeline.etr_generator import GeneratorParams, generate, write_treebank
from pipeline.samples import build_samples
from pipeline.params import etr as etr_params, backgrounds as backgrounds_params, load_params

OUT = Path("data/etr")
log = get_logger("etr")


def treebank_tables(tb: Treebank) -> dict[str, pd.DataFrame]:
    """The accepted treebank as the tables of DESIGN.md (plus scenes and commands). `layouts` holds
    every layout of a kept scene, before and after; commands (and so samples) only before ones."""
    layouts = pd.DataFrame(
        [(lay.id, i, b.shape, b.color, b.x, b.y, b.z)
         for lay in sorted(tb.layouts.values(), key=lambda l: l.id) for i, b in enumerate(lay.blocks)],
        columns=["layout_id", "block_id", "shape", "color", "x", "y", "z"])
    scene_rows = []
    for s in sorted(tb.scenes.values(), key=lambda s: s.id):
        before, after = tb.layouts[s.before], tb.layouts[s.after]
        target, _ = moved_block(before, after)
        dest = moved_to(before, after)
        scene_rows.append((s.id, s.before, s.after, target, dest.x, dest.y, dest.z))
    scenes = pd.DataFrame(scene_rows, columns=["scene_id", "before_layout_id", "after_layout_id",
                                               "target_block_id", "to_x", "to_y", "to_z"])
    by_scene = scenes.set_index("scene_id")
    commands = pd.DataFrame(
        [(c.id, c.scene_id, int(by_scene.at[c.scene_id, "before_layout_id"]),
          int(by_scene.at[c.scene_id, "target_block_id"]), c.text)
         for c in sorted(tb.commands.values(), key=lambda c: c.id)],
        columns=["command_id", "scene_id", "layout_id", "target_block_id", "text"])
    discarded = pd.DataFrame([vars(d) for d in tb.discarded], columns=["kind", "id", "file", "reason"])
    return {"layouts": layouts, "scenes": scenes, "commands": commands, "discarded": discarded}


def run(params: dict[str, Any], out: Path = OUT) -> dict[str, pd.DataFrame]:
    """Produce every data/etr/ table from params; returns them."""
    etr = params["etr"]
    source = etr["source"]
    if source == "synthetic":
        gp = GeneratorParams.from_params(etr["generator"])
        layouts, scenes, commands, comments = generate(gp, int(params["seed"]))
        source = out / "treebank"
        write_treebank(source, layouts, scenes, commands, comments)
        log.info("generated an ETR treebank: %d layouts, %d scenes, %d commands, %d annotated -> %s",
                 len(layouts), len(scenes), len(commands), len(comments), source)
    tb = read_treebank(source, discard_commented=bool(etr["discard_commented"]),
                       max_words=int(etr["max_words"]) or None)
    tables = treebank_tables(tb)
    if tables["commands"].empty:
        write_text(out / "discarded.csv", tables["discarded"].to_csv(index=False))
        raise InputError(source, "commands", "no usable command left after discarding: "
                         f"{discard_summary(tb)} (each item with its reason: {out / 'discarded.csv'})")
    log.info("%s", discard_summary(tb))
    bg = params["backgrounds"]
    tables["samples"] = build_samples(tables["commands"], list(bg["ids"]), list(bg["val"]),
                                      int(params["seed"]), int(params["subset"]))
    for name in ("layouts", "scenes", "commands", "samples"):
        write_parquet(out / f"{name}.parquet", tables[name])
    write_text(out / "discarded.csv", tables["discarded"].to_csv(index=False))
    return tables


def main() -> None:
    clock = Stopwatch()
    params = load_params(etr_params.SECTION, backgrounds_params.SECTION)
    tables = run(params)
    d = tables["discarded"]
    log.info("read %s: kept %d layouts (%d start a scene), %d scenes, %d commands; discarded %d layouts, "
             "%d scenes, %d commands (reasons in %s)", params["etr"]["source"],
             tables["layouts"].layout_id.nunique(), tables["scenes"].before_layout_id.nunique(),
             len(tables["scenes"]), len(tables["commands"]), (d.kind == "layout").sum(),
             (d.kind == "scene").sum(), (d.kind == "command").sum(), OUT / "discarded.csv")
    s = tables["samples"]
    log.info("wrote %d samples (%s) to %s in %.1f s", len(s),
             ", ".join(f"{k} {v}" for k, v in s.split.value_counts().sort_index().items()),
             OUT / "samples.parquet", clock.seconds)


if __name__ == "__main__":
    stage_main("etr", main)
