"""Loader throughput and shard size on disk (prints measured figures; not a test).

    python -m bench.loader_speed                 # data/shards when it exists, else synthetic shards
    python -m bench.loader_speed --shards DIR --n 600 --workers 2

Figures: images/s of ShardDataset + DataLoader (batch 1, `--workers` workers, JPEG decoding and
float conversion included) at the stored 990 x 540 and at the quick-run input size 248 x 136; the
baseline is bare cv2.imdecode of the same JPEG bytes in this one process, measured in the same
run; and MB on disk per 1,000 samples (from the manifest's file sizes). Writes the figures as JSON
to reports/bench/loader_speed.json (`--json PATH` elsewhere).

Without data/shards the bench builds shards with the `shards` stage itself from synthetic inputs:
photo-like 990 x 540 JPEGs (a textured table, a checkerboard, grainy coloured blocks, sensor
noise) at params render.jpeg_quality, so that decode cost and file size are realistic.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from bench.figures import write_figures
from core import blocks, nico_arm
from core.rng import rng_for
from core.shards import read_manifest, shard_files
from datagen.shards.build import build_shards
from model import data
from model.batch import collate
from pipeline.params.all_sections import load_all_params

W, H = 990, 540


def synthetic_image(rng: np.random.Generator, boxes: list[list[float]], colours: list[str]) -> np.ndarray:
    """A photo-like BGR frame: wood-ish table, an 8 x 8 checkerboard, grainy blocks, noise."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    grain = cv2.resize(rng.normal(0, 1, (H // 6, W // 6)).astype(np.float32), (W, H))
    wood = 120 + 25 * np.sin(xx / 23.0 + 3 * grain) + 10 * grain
    img = np.stack([wood * 0.7, wood * 0.85, wood], -1)
    x0, y0, s = 300 + rng.integers(-40, 40), 120 + rng.integers(-20, 20), 48
    for i in range(8):
        for j in range(8):
            v = 30 if (i + j) % 2 == 0 else 225
            img[y0 + i * s : y0 + (i + 1) * s, x0 + j * s : x0 + (j + 1) * s] = v
    for b, c in zip(boxes, colours):
        x1, y1, x2, y2 = (int(v) for v in b)
        rgb = np.array(blocks.COLOUR_RGB[c][::-1]) * 255
        shade = 0.75 + 0.25 * (yy[y1:y2, x1:x2, None] - y1) / max(1, y2 - y1)
        img[y1:y2, x1:x2] = rgb * shade + rng.normal(0, 12, (y2 - y1, x2 - x1, 1))
    img = cv2.GaussianBlur(img, (0, 0), 0.7) + rng.normal(0, 3, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def build_synthetic(root: Path, n: int, quality: int, seed: int) -> Path:
    """Inputs in the stage's contracts (etr, renders, ik) for n samples, then the stage itself."""
    bgs = ["bg00", "bg01", "bg02"]
    lay_rows, samples = [], []
    renders: dict[str, list[dict[str, Any]]] = {b: [] for b in bgs}
    for k in range(n):
        rng = rng_for(seed, "bench", k)
        nb = int(rng.integers(2, 7))
        cells = rng.choice(64, nb, replace=False)
        sid, bg = f"L{k:05d}_{bgs[k % 3]}_v0", bgs[k % 3]
        boxes, classes, colours = [], [], []
        for bid, c in enumerate(cells):
            shape, colour = blocks.SHAPES[rng.integers(2)], blocks.COLOURS[rng.integers(8)]
            x, y = int(c % 8), int(c // 8)
            lay_rows.append(dict(layout_id=k, block_id=bid, shape=shape, color=colour, x=x, y=y, z=0))
            x1, y1 = 305 + 48 * x + int(rng.integers(0, 8)), 125 + 48 * y + int(rng.integers(0, 8))
            boxes.append([float(x1), float(y1), float(x1 + 36), float(y1 + 40)])
            classes.append(blocks.class_name(shape, colour))
            colours.append(colour)
        ok, buf = cv2.imencode(".jpg", synthetic_image(rng, boxes, colours), [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert ok
        tgt = int(rng.integers(nb))
        samples.append(
            dict(
                sample_id=sid,
                layout_id=k,
                background_id=bg,
                variant=0,
                split="val" if bg == "bg02" else "train",
                target_block_id=tgt,
                sentence=f"pick the {colours[tgt]} block",
            )
        )
        renders[bg].append(
            dict(
                sample_id=sid,
                image=buf.tobytes(),
                boxes=boxes,
                classes=classes,
                block_ids=list(range(nb)),
                visible=[1.0] * nb,
                present=[True] * nb,
                target_block_id=tgt,
            )
        )
    for d in ("etr", "renders", "ik", "calibration"):
        (root / d).mkdir(parents=True)
    for bg in bgs:  # a camera 0.6 m above the board looking straight down (only read into the metadata)
        (root / "calibration" / f"{bg}.json").write_text(
            json.dumps(
                {
                    "K": [[1385.0, 0.0, 964.3], [0.0, 1382.5, 536.8], [0.0, 0.0, 1.0]],
                    "dist": [0.0] * 5,
                    "rvec": [3.14159265, 0.0, 0.0],
                    "tvec": [-0.12, 0.12, 0.6],
                    "image_size": [1920, 1080],
                }
            )
        )
    pd.DataFrame(lay_rows).to_parquet(root / "etr" / "layouts.parquet", index=False)
    pd.DataFrame(samples).to_parquet(root / "etr" / "samples.parquet", index=False)
    for bg, rows in renders.items():
        pq.write_table(pa.Table.from_pylist(rows), root / "renders" / f"{bg}.parquet")
    lo, hi = np.array(nico_arm.JOINT_LOWER), np.array(nico_arm.JOINT_UPPER)
    grid = [
        dict(
            x=x, y=y, z=z, step="D", q=(lo + 0.5 * (hi - lo)).tolist(), q_norm=[0.5] * 6, error_m=0.0002, reachable=True
        )
        for x in range(8)
        for y in range(8)
        for z in range(8)
    ]
    pd.DataFrame(grid).to_parquet(root / "ik" / "grid.parquet", index=False)
    params = load_all_params()
    params = {**params, "backgrounds": {**params["backgrounds"], "ids": bgs}, "ik": {"target": "grid"}}
    build_shards(
        params,
        etr_dir=root / "etr",
        renders_dir=root / "renders",
        ik_dir=root / "ik",
        out_dir=root / "shards",
        calib_dir=root / "calibration",
    )
    return root / "shards"


def loader_rate(shard_dir: Path, split: str, size: tuple[int, int] | None, workers: int, n: int) -> float:
    """images/s through DataLoader(batch 1) over at most n items, after a warm-up of 2 * workers."""
    from torch.utils.data import DataLoader

    ds = data.ShardDataset(shard_dir, split, input_size=size, shuffle=True, seed=0)
    loader = DataLoader(
        ds, batch_size=1, num_workers=workers, collate_fn=collate, prefetch_factor=4 if workers else None
    )
    warm, count, t0 = 2 * max(1, workers), 0, None
    for i, _batch in enumerate(loader):
        if i == warm:
            t0 = time.perf_counter()
        elif i > warm:
            count += 1
        if count >= n:
            break
    if t0 is None or count == 0:
        raise SystemExit(f"{shard_dir}/{split}: too few samples for the bench")
    return count / (time.perf_counter() - t0)


def bare_decode_rate(shard_dir: Path, split: str, n: int) -> float:
    """Baseline: cv2.imdecode (colour, full size) of the same bytes, one process."""
    f = shard_files(shard_dir, split)[0]
    imgs = pq.read_table(f, columns=["image"]).column(0).to_pylist()[:n]
    t0 = time.perf_counter()
    for b in imgs:
        cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
    return len(imgs) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shards", type=Path, default=Path("data/shards"))
    ap.add_argument("--split", default="train")
    ap.add_argument("--n", type=int, default=400, help="images timed per configuration")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--synthetic", type=int, default=600, help="samples of the synthetic shards")
    ap.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="PATH",
        help="where to write the figures (default reports/bench/loader_speed.json)",
    )
    args = ap.parse_args()
    tmp = None
    if (args.shards / "manifest.json").exists():
        shard_dir, source = args.shards, f"{args.shards} (pipeline output)"
    else:
        tmp = tempfile.TemporaryDirectory(prefix="loader_bench_")
        quality = int(load_all_params().get("render", {}).get("jpeg_quality", 90))
        print(
            f"{args.shards} not built: making {args.synthetic} synthetic samples (JPEG quality {quality}) ...",
            flush=True,
        )
        shard_dir = build_synthetic(Path(tmp.name), args.synthetic, quality, seed=0)
        source = f"synthetic, {args.synthetic} samples, JPEG quality {quality}"
    man = read_manifest(shard_dir)
    n_rows = sum(e["rows"] for v in man["files"].values() for e in v)
    n_bytes = sum(e["bytes"] for v in man["files"].values() for e in v)
    base = bare_decode_rate(shard_dir, args.split, min(args.n, 200))
    print(f"shards: {source}; {n_rows} samples")
    print(
        f"size on disk: {n_bytes / 1e6:.1f} MB, {n_bytes / 1e6 / n_rows * 1000:.1f} MB per 1,000 samples "
        f"(full set of 37,500: {n_bytes / n_rows * 37500 / 1e9:.2f} GB)"
    )
    print(f"baseline, bare cv2.imdecode 990 x 540, 1 process: {base:.0f} images/s")
    figures = {
        "source": source,
        "split": args.split,
        "samples": n_rows,
        "size_on_disk": {
            "MB": n_bytes / 1e6,
            "MB_per_1000_samples": n_bytes / 1e6 / n_rows * 1000,
            "full_set_samples": 37500,
            "full_set_GB": n_bytes / n_rows * 37500 / 1e9,
        },
        "baseline_bare_imdecode_images_per_s": base,
        "loader": [],
    }
    for size in (None, (248, 136)):
        label = "990 x 540" if size is None else f"{size[0]} x {size[1]}"
        for workers in sorted({0, args.workers}):
            r = loader_rate(shard_dir, args.split, size, workers, args.n)
            goal = workers == args.workers and size is None
            print(
                f"loader {label}, {workers} workers: {r:.0f} images/s ({r / base:.2f} x baseline)"
                + ("   goal >= 300" if goal else ""),
                flush=True,
            )
            figures["loader"].append(
                {
                    "input_size": label,
                    "workers": workers,
                    "images_per_s": r,
                    "x_baseline": r / base,
                    **({"goal_images_per_s": 300, "goal_met": r >= 300} if goal else {}),
                }
            )
    path = write_figures("loader_speed", figures, args.json)
    print(f"wrote {path}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
