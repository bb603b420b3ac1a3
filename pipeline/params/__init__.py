"""params.yaml, read through one strict reader: `load_params(*sections)` checks the top-level keys
and the sections a stage reads (each section's schema is the module of its name here) and returns
them; any bad key stops the stage with a `ParamsError` naming it, before any work is done."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from core.files import PARAMS_FILE
from core.params import Int, ParamsError, Spec, check_params, read_yaml, unknown_top_keys

TOP: dict[str, Spec] = {
    "seed": Int(lo=0),  # all randomness flows from it and the sample ids
    "subset": Int(lo=0),  # the first N samples of the canonical order; 0 = all
}
SECTION_NAMES = ("etr", "backgrounds", "calibrate", "render", "ik", "shards", "train", "evaluate")


def load_params(*sections: Mapping[str, Spec], path: str | os.PathLike = PARAMS_FILE) -> dict[str, Any]:
    """`seed`, `subset` and the given sections (each a module's SECTION) of params.yaml, checked;
    an unknown top-level key is an error too."""
    doc = read_yaml(path)
    unknown_top_keys(doc, [*TOP, *SECTION_NAMES], path)
    merged: dict[str, Spec] = {}
    for section in sections:
        merged.update(section)
    return check_params(doc, merged, TOP, path)


__all__ = ["load_params", "ParamsError", "TOP", "SECTION_NAMES"]
