"""How far the grounded head's joints MLP gets with perfect grounding: the TRUE target box of
every sample through the head's geometry (camera rays cut with the block levels, or the box alone)
into the head's MLP, trained on the training backgrounds, measured on the validation ones.

    python -m bench.geometry_oracle                 # both inputs, 4000 steps of batch 64
    python -m bench.geometry_oracle --steps 1000 --batch 2

Reads data/shards (metadata columns only: no images). Prints train/val MSE and the ratio to the
constant predictor per input and per validation background; writes the figures as JSON to
reports/learning/geometry_oracle.json. A floor for the end-to-end model: it cannot do better than
its MLP given the true box (unless its attention beats the true box), and the gap to this floor is
what the grounding still costs.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load(shard_dir: Path, split: str, input_size: tuple[int, int]):
    import numpy as np
    import pandas as pd
    import pyarrow.parquet as pq
    import torch

    from core.shards import shard_files, shard_metadata
    from model.data import camera_vector

    md = shard_metadata(shard_dir)
    cams = {bg: camera_vector(c) for bg, c in md["cameras"].items()}
    W, H = md["image_size"]
    df = pd.concat(
        [
            pq.read_table(f, columns=["background_id", "target_box", "joints_norm"]).to_pandas()
            for f in shard_files(shard_dir, split)
        ],
        ignore_index=True,
    )
    scale = torch.tensor([input_size[0] / W, input_size[1] / H] * 2)
    box = torch.tensor(np.stack(df["target_box"].map(np.asarray)), dtype=torch.float32) * scale
    cam = torch.from_numpy(np.stack([cams[b] for b in df["background_id"]]))
    joints = torch.tensor(np.stack(df["joints_norm"].map(np.asarray)), dtype=torch.float32)
    return box, cam, joints, df["background_id"].to_numpy(), (W, H)


def run(
    camera: bool, steps: int, batch: int, lr: float, seed: int, shard_dir: Path, input_size: tuple[int, int]
) -> dict:
    import torch

    from model.grounding import GroundedReachHead

    torch.manual_seed(seed)
    btr, ctr, jtr, _, image_size = load(shard_dir, "train", input_size)
    bva, cva, jva, bgva, _ = load(shard_dir, "val", input_size)
    head = GroundedReachHead(8, 9, 8, input_size, image_size, hidden=(256, 256), camera=camera)
    gtr, gva = head.geometry(btr, ctr).detach(), head.geometry(bva, cva).detach()
    opt = torch.optim.AdamW(head.mlp.parameters(), lr=lr)
    t = time.perf_counter()
    for _ in range(steps):
        idx = torch.randint(0, len(gtr), (batch,))
        loss = ((head.mlp(gtr[idx]) - jtr[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        err_va = ((head.mlp(gva) - jva) ** 2).mean(1)
        err_tr = ((head.mlp(gtr) - jtr) ** 2).mean(1)
    const_va = float(((jtr.mean(0) - jva) ** 2).mean())
    const_tr = float(((jtr.mean(0) - jtr) ** 2).mean())
    return {
        "camera": camera,
        "steps": steps,
        "batch": batch,
        "lr": lr,
        "seconds": time.perf_counter() - t,
        "train_mse": float(err_tr.mean()),
        "train_constant_mse": const_tr,
        "val_mse": float(err_va.mean()),
        "val_constant_mse": const_va,
        "val_ratio": float(err_va.mean()) / const_va,
        "per_background": {bg: float(err_va[bgva == bg].mean()) / const_va for bg in sorted(set(bgva))},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", type=Path, default=ROOT / "data" / "shards")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--input-size", type=int, nargs=2, default=(496, 272))
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "learning" / "geometry_oracle.json")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    rows = [run(cam, a.steps, a.batch, a.lr, a.seed, a.shards, tuple(a.input_size)) for cam in (True, False)]
    for r in rows:
        print(
            f"true target box {'+ camera rays' if r['camera'] else 'alone      '}: val MSE {r['val_mse']:.4f} "
            f"= {r['val_ratio']:.3f} x constant ({r['val_constant_mse']:.4f}); train {r['train_mse']:.4f} "
            f"= {r['train_mse'] / r['train_constant_mse']:.3f} x; per val background "
            + ", ".join(f"{k} {v:.3f}" for k, v in r["per_background"].items())
            + f"; {r['steps']} steps of {r['batch']} in {r['seconds']:.1f} s"
        )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(rows, indent=2) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
