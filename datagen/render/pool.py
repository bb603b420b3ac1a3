"""The worker pool: one shared renderer per process, rendering the samples of one background in
order."""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from datagen.render.config import RenderConfig
from datagen.render.inputs import Calibration
from datagen.render.renderer import BlockRenderer
from datagen.render.specs import SampleSpec

_SHARED: BlockRenderer | None = None


def shared_renderer(cfg: RenderConfig, seed: int) -> BlockRenderer:
    """The process's one BlockRenderer (pyrender's EGL platform terminates the display when any
    renderer is deleted, so renderers must not coexist in a process); rebuilt when cfg or seed
    change. Call `set_background` before rendering."""
    global _SHARED
    key = (replace(cfg, workers=0), int(seed))
    if _SHARED is not None and (replace(_SHARED.cfg, workers=0), _SHARED.seed) != key:
        _SHARED.close()
        _SHARED = None
    if _SHARED is None:
        _SHARED = BlockRenderer(cfg, seed)
    return _SHARED


def _init_worker(cfg: RenderConfig, seed: int, photo: np.ndarray, calib: Calibration, lp_threads: str | None) -> None:
    if lp_threads is not None:  # llvmpipe's own raster threads would fight the pool for cores
        os.environ.setdefault("LP_NUM_THREADS", lp_threads)
    shared_renderer(cfg, seed).set_background(photo, calib.K, calib.rvec, calib.tvec)


def _render_row(spec: SampleSpec) -> dict[str, Any]:
    assert _SHARED is not None
    return _SHARED.render(spec).row()


def resolve_workers(workers: int, n_tasks: int) -> int:
    """`render.workers` (0 = all cores), never more than there are samples, at least 1."""
    w = (os.cpu_count() or 1) if workers <= 0 else workers
    return max(1, min(w, n_tasks))


def render_samples(
    cfg: RenderConfig,
    seed: int,
    photo: np.ndarray,
    calib: Calibration,
    specs: Sequence[SampleSpec],
    workers: int | None = None,
    progress: str | None = None,
) -> Iterator[dict[str, Any]]:
    """Rows of all `specs` on one background, in order; a pool of `workers` processes (each
    with its own EGL context) when more than one. Rows depend on (seed, sample id) and inputs
    only, so the number of workers and the set of samples do not change any row."""
    from tqdm import tqdm

    n = resolve_workers(cfg.workers if workers is None else workers, len(specs))
    bar = tqdm(total=len(specs), desc=progress, unit="img", disable=progress is None or not specs, mininterval=2.0)
    try:
        if n == 1:
            r = shared_renderer(cfg, seed)
            r.set_background(photo, calib.K, calib.rvec, calib.tvec)
            for spec in specs:
                yield r.render(spec).row()
                bar.update()
            return
        import multiprocessing as mp

        # spawn: a forked child must not inherit a parent's EGL state
        ctx = mp.get_context("spawn")
        with ctx.Pool(n, initializer=_init_worker, initargs=(cfg, seed, photo, calib, "1")) as pool:
            for row in pool.imap(_render_row, specs, chunksize=4):
                yield row
                bar.update()
    finally:
        bar.close()
