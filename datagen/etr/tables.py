"""The accepted treebank as the etr stage's tables: layouts (DESIGN.md's contract), scenes and
commands."""

from __future__ import annotations

import pandas as pd

from core.tables import LAYOUT_COLUMNS
from datagen.etr.treebank import Treebank, moved_block, moved_to


def treebank_tables(tb: Treebank) -> dict[str, pd.DataFrame]:
    """The accepted treebank as the tables of DESIGN.md (plus scenes and commands). `layouts` holds
    every layout of a kept scene, before and after; commands (and so samples) only before ones."""
    layouts = pd.DataFrame(
        [
            (lay.id, i, b.shape, b.color, b.x, b.y, b.z)
            for lay in sorted(tb.layouts.values(), key=lambda l: l.id)
            for i, b in enumerate(lay.blocks)
        ],
        columns=list(LAYOUT_COLUMNS),
    )
    scene_rows = []
    for s in sorted(tb.scenes.values(), key=lambda s: s.id):
        before, after = tb.layouts[s.before], tb.layouts[s.after]
        target, _ = moved_block(before, after)
        dest = moved_to(before, after)
        scene_rows.append((s.id, s.before, s.after, target, dest.x, dest.y, dest.z))
    scenes = pd.DataFrame(
        scene_rows,
        columns=["scene_id", "before_layout_id", "after_layout_id", "target_block_id", "to_x", "to_y", "to_z"],
    )
    by_scene = scenes.set_index("scene_id")
    commands = pd.DataFrame(
        [
            (
                c.id,
                c.scene_id,
                int(by_scene.at[c.scene_id, "before_layout_id"]),
                int(by_scene.at[c.scene_id, "target_block_id"]),
                c.text,
            )
            for c in sorted(tb.commands.values(), key=lambda c: c.id)
        ],
        columns=["command_id", "scene_id", "layout_id", "target_block_id", "text"],
    )
    discarded = pd.DataFrame([vars(d) for d in tb.discarded], columns=["kind", "id", "file", "reason"])
    return {"layouts": layouts, "scenes": scenes, "commands": commands, "discarded": discarded}
