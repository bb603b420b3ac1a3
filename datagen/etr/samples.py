"""The sample table: every (layout, background, variant) with its split, target and sentence, in
the one canonical order whose prefixes are the subsets (DESIGN.md "Samples").

Canonical order: sample k = q * (B * V) + p, with p the position in a round over all
(background, variant) pairs and q the round. Within a round, background = p mod B and
variant = (p mod B + p div B) mod V, so every B consecutive samples cover every background (both
splits) and, when B >= V, every variant; the layout is the (q + 7 p)-th of a seeded permutation, so
consecutive samples show different layouts. Each (layout, background, variant) appears once.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from core.errors import InputError
from core.files import PARAMS_FILE
from core.rng import rng_for

VARIANTS = 4  # 0 clean, 1-3 noisy (the paper)
LAYOUT_STRIDE = 7
COLUMNS = ["sample_id", "layout_id", "background_id", "variant", "split", "target_block_id", "sentence"]


def sample_id(layout_id: int, background_id: str, variant: int) -> str:
    return f"L{layout_id:05d}_{background_id}_v{variant}"


def canonical_order(n_layouts: int, n_backgrounds: int, n_variants: int = VARIANTS) -> np.ndarray:
    """(N, 3) indices (layout, background, variant) in canonical order; N = product of the three."""
    k = np.arange(n_layouts * n_backgrounds * n_variants)
    per_round = n_backgrounds * n_variants
    q, p = k // per_round, k % per_round
    background = p % n_backgrounds
    variant = (background + p // n_backgrounds) % n_variants
    layout = (q + LAYOUT_STRIDE * p) % n_layouts
    return np.stack([layout, background, variant], axis=1)


def build_samples(
    commands: pd.DataFrame, background_ids: Sequence[str], val_ids: Sequence[str], seed: int, subset: int = 0
) -> pd.DataFrame:
    """The sample table from the usable commands (columns layout_id, command_id, target_block_id,
    text). Each sample's sentence is one of its layout's commands, drawn from (seed, sample id)."""
    unknown = sorted(set(val_ids) - set(background_ids))
    if unknown:
        raise InputError(PARAMS_FILE, "backgrounds.val", f"names ids not in backgrounds.ids: {unknown}")
    if len(set(background_ids)) != len(background_ids):
        raise InputError(PARAMS_FILE, "backgrounds.ids", "has duplicates")
    if not background_ids:
        raise InputError(PARAMS_FILE, "backgrounds.ids", "is empty")
    by_layout = {lid: g.sort_values("command_id") for lid, g in commands.groupby("layout_id")}
    layout_ids = np.array(sorted(by_layout))
    layout_ids = layout_ids[rng_for(seed, "layout-order").permutation(len(layout_ids))]
    order = canonical_order(len(layout_ids), len(background_ids))
    if subset > len(order):
        raise InputError(
            PARAMS_FILE,
            "subset",
            f"{subset:,} is more than the {len(order):,} samples there are ({len(layout_ids):,} layouts x "
            f"{len(background_ids)} backgrounds x {VARIANTS} variants): set at most {len(order):,}, or 0 for all",
        )
    if subset:
        order = order[:subset]
    val = set(val_ids)
    rows = []
    for li, bi, variant in order:
        lid, bg = int(layout_ids[li]), background_ids[bi]
        sid = sample_id(lid, bg, int(variant))
        cands = by_layout[lid]
        pick = cands.iloc[int(rng_for(seed, "sentence", sid).integers(len(cands)))]
        rows.append(
            (sid, lid, bg, int(variant), "val" if bg in val else "train", int(pick.target_block_id), str(pick.text))
        )
    return pd.DataFrame(rows, columns=COLUMNS)
