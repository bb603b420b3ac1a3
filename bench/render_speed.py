"""Speed of the render stage: per-sample cost vs a bare pyrender colour render of the same scene
at the same resolution (measured in the same run, interleaved), and the projected wall time of
all 37,500 samples with the worker pool.

    python -m bench.render_speed [--samples 150] [--pool-samples 240] [--workers 2] [--json PATH]

Uses data/etr + data/calibration when present (the first background with a calibration), else
the test fixtures (a made-up camera and drawn checkerboard, random layouts). Writes the figures as
JSON to reports/bench/render_speed.json (`--json PATH` elsewhere).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import cast

import numpy as np

from bench.figures import write_figures
from core.blocks import COLOUR_RGB
from datagen import render as ar_render
from pipeline.params.all_sections import load_all_params

REPO = Path(__file__).resolve().parents[1]

FULL_SET = 37_500
BACKGROUNDS = 15


def load_inputs(cfg: ar_render.RenderConfig, seed: int, n: int):
    """(photo, calibration, specs, where) from the pipeline's data or from test fixtures."""
    import cv2
    import pandas as pd

    etr, cal = REPO / "data/etr", REPO / "data/calibration"
    jsons = sorted(cal.glob("*.json")) if cal.exists() else []
    if (etr / "samples.parquet").exists() and jsons:
        bg = jsons[0].stem
        photo = cast(np.ndarray, cv2.imread(str(cal / f"{bg}.png")))  # cv2 stubs: imread may give None
        calib = ar_render.photo_calibration(jsons[0], photo.shape)
        samples = pd.read_parquet(etr / "samples.parquet")
        blocks = ar_render.layout_blocks(pd.read_parquet(etr / "layouts.parquet"), cfg.board)
        specs = ar_render.sample_specs(samples[samples.background_id == bg].iloc[:n], blocks)
        return photo, calib, specs, f"data/etr + data/calibration/{bg}"
    from tests.fixtures.render import fixture_camera, fixture_photo

    K, rvec, tvec = fixture_camera(cfg.board)
    photo = fixture_photo(cfg.board, K, rvec, tvec)
    rng = np.random.default_rng(seed)
    specs = []
    for i in range(n):
        k = int(np.clip(rng.poisson(4.5), 2, 12))
        cells = rng.choice(64, size=k, replace=False)
        sample_blocks = tuple(
            ar_render.BlockSpec(
                j,
                ["cube", "prism"][int(rng.random() < 0.1)],
                list(COLOUR_RGB)[rng.integers(8)],
                int(c % 8),
                int(c // 8),
                0,
            )
            for j, c in enumerate(cells)
        )
        specs.append(ar_render.SampleSpec(f"B{i:05d}_fx_v{i % 4}", i % 4, 0, sample_blocks))
    return photo, ar_render.Calibration(K, rvec, tvec, (1920, 1080)), specs, "test fixtures"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--samples", type=int, default=150, help="samples timed in-process")
    ap.add_argument("--pool-samples", type=int, default=240, help="samples through the pool")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="PATH",
        help="where to write the figures (default reports/bench/render_speed.json)",
    )
    args = ap.parse_args()
    params = load_all_params(REPO / "params.yaml")
    cfg = ar_render.RenderConfig.from_params(params)
    seed = int(params["seed"])
    photo, calib, specs, where = load_inputs(cfg, seed, max(args.samples, args.pool_samples))
    mean_blocks, load = np.mean([len(s.blocks) for s in specs]), os.getloadavg()[0]
    print(
        f"inputs: {where}; {len(specs)} samples, mean {mean_blocks:.2f} "
        f"blocks; output {cfg.output_size[0]} x {cfg.output_size[1]}; cpu_count {os.cpu_count()}, "
        f"load average {load:.1f} (the machine is shared: absolute times vary)"
    )

    r = ar_render.shared_renderer(cfg, seed)
    r.set_background(photo, calib.K, calib.rvec, calib.tvec)
    for s in specs[:5]:  # warm-up: shader compilation, mesh uploads
        r.render(s)
        r.renderer.render(r.scene)
    full_s: list[float] = []
    whole_s: list[float] = []
    bare_s: list[float] = []
    same = True
    for s in specs[: args.samples]:
        t0 = time.perf_counter()
        row = r.render(s).row()  # whole sample: scene, render, labels, boxes, shadows, composite, JPEG
        t1 = time.perf_counter()
        r.renderer.render(r.scene)  # bare colour render of the same scene (still set up)
        t2 = time.perf_counter()
        r.full_frame = True  # the same sample through pyrender's whole-frame read-back
        same &= r.render(s).row() == row
        r.full_frame = False
        t3 = time.perf_counter()
        full_s.append(t1 - t0)
        bare_s.append(t2 - t1)
        whole_s.append(t3 - t2)
    full, whole, bare = (np.array(v) * 1e3 for v in (full_s, whole_s, bare_s))
    print(f"per sample, in one process ({len(full)} samples, interleaved):")
    print(f"  bare pyrender colour render      : mean {bare.mean():6.2f} ms  median {np.median(bare):6.2f} ms")
    print(
        f"  full sample (render stage)       : mean {full.mean():6.2f} ms  median {np.median(full):6.2f} ms"
        f"   ratio {full.mean() / bare.mean():.2f}   (goal <= 2.0)"
    )
    print(
        f"  full sample, whole-frame readback: mean {whole.mean():6.2f} ms  median {np.median(whole):6.2f} ms"
        f"   ratio {whole.mean() / bare.mean():.2f}   (identical rows: {same})"
    )
    figures = {
        "inputs": where,
        "samples": len(specs),
        "mean_blocks": mean_blocks,
        "output_size": list(cfg.output_size),
        "cpu_count": os.cpu_count(),
        "load_average": load,
        "per_sample_ms": {
            "samples": len(full),
            "bare_pyrender": {"mean": bare.mean(), "median": np.median(bare)},
            "full_sample": {
                "mean": full.mean(),
                "median": np.median(full),
                "ratio": full.mean() / bare.mean(),
                "goal_ratio": 2.0,
                "goal_met": bool(full.mean() / bare.mean() <= 2.0),
            },
            "full_sample_whole_frame": {
                "mean": whole.mean(),
                "median": np.median(whole),
                "ratio": whole.mean() / bare.mean(),
                "identical_rows": bool(same),
            },
        },
    }

    n = min(args.pool_samples, len(specs))
    t0 = time.perf_counter()
    it = ar_render.render_samples(cfg, seed, photo, calib, specs[:n], workers=args.workers)
    next(it)
    t_first = time.perf_counter() - t0
    t1 = time.perf_counter()
    rest = sum(1 for _ in it)
    steady = (time.perf_counter() - t1) / max(rest, 1)
    projected = FULL_SET * steady + BACKGROUNDS * t_first
    print(
        f"pool of {args.workers} workers ({n} samples): start-up + first sample {t_first:.2f} s, "
        f"then {steady * 1e3:.2f} ms/sample wall ({1 / steady:.1f} samples/s)"
    )
    print(
        f"projected wall time for {FULL_SET} samples ({BACKGROUNDS} backgrounds, one pool each): "
        f"{projected / 60:.1f} min   (goal <= 15 min)"
    )
    figures["pool"] = {
        "workers": args.workers,
        "samples": n,
        "first_sample_s": t_first,
        "ms_per_sample": steady * 1e3,
        "samples_per_s": 1 / steady,
        "projected_full_set_min": projected / 60,
        "full_set": FULL_SET,
        "backgrounds": BACKGROUNDS,
        "goal_min": 15,
        "goal_met": projected / 60 <= 15,
    }
    path = write_figures("render_speed", figures, args.json)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
