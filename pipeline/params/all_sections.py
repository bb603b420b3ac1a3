"""Every section of params.yaml at once: for tools and tests that read the whole file (a stage
reads only its own sections, so that a schema edit reruns only the stages it concerns)."""

from __future__ import annotations

import os
from typing import Any

from core.files import PARAMS_FILE
from pipeline.params import backgrounds, calibrate, etr, evaluate, ik, load_params, render, shards, train

SECTIONS = (
    etr.SECTION,
    backgrounds.SECTION,
    calibrate.SECTION,
    render.SECTION,
    ik.SECTION,
    shards.SECTION,
    train.SECTION,
    evaluate.SECTION,
)


def load_all_params(path: str | os.PathLike = PARAMS_FILE) -> dict[str, Any]:
    """The whole params.yaml, every section checked."""
    return load_params(*SECTIONS, path=path)
