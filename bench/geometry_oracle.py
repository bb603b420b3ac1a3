"""How far the grounded head's joints MLP gets with perfect grounding: the TRUE target box of
every sample through the head's geometry (camera rays cut with the block levels, or the box alone)
into the head's MLP, trained on the training backgrounds, measured on the validation ones.

    python -m bench.geometry_oracle                 # both inputs, 4000 steps of batch 64
    python -m bench.geometry_oracle --steps 1000 --batch 2
    python -m bench.geometry_oracle --frame board --input-size 384 224 --heads regress cell

--heads: `regress` (the MLP regresses the joints) and/or `cell` (the cell head: grid-cell logits
from the geometry and the rays' prior, the IK table's joints under them; camera rays only). The
cell head's misses are split into level and square, and its reach is also given with the target's
level known (the best cell of the true level): one box cannot tell a block on a block from one a
cell further back, which `visuomotor.level_features` reads from the image instead.
--frame board: boxes and cameras in each background's board crop (core.crop), as the model sees
them with train.frame: board. Reach success: the grasp site (forward kinematics of the predicted
joints) within 13 mm (half a block edge) of the target's centre, per validation background too.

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


def load(shard_dir: Path, split: str, input_size: tuple[int, int], region=None):
    """(target boxes, cameras, normalised joints, background ids, the cameras' image size, target
    cells) of a split's rows in the model's frame: ShardDataset.target_rows, the train stage's reader."""
    import numpy as np

    from model.data import ShardDataset

    data = ShardDataset(shard_dir, split, input_size=input_size, crop=region)
    rows = data.target_rows()
    image_size = data.input_size if region is not None else data.image_size
    background = np.asarray(rows["background_id"])
    return rows["target_box"], rows["camera"], rows["joints"], background, image_size, rows["target_cell"].numpy()


def reach(joints_norm, cells, lower, upper, board):
    """Per row: distance (m) of the grasp site (FK of the denormalised joints) to the target's centre."""
    import numpy as np

    from core.joints import denormalise
    from datagen.ik import Robot

    robot = Robot(board)
    q = denormalise(np.asarray(joints_norm, float), lower, upper)
    target = board.cell_centre(cells[:, 0], cells[:, 1], cells[:, 2])
    return np.array([np.linalg.norm(robot.fk_board(qi) - t) for qi, t in zip(q, target)])


def run(
    camera: bool,
    steps: int,
    batch: int,
    lr: float,
    seed: int,
    shard_dir: Path,
    input_size: tuple[int, int],
    head_kind: str = "regress",
    region=None,
    board=None,
    ik_grid: Path = ROOT / "data" / "ik" / "grid.parquet",
    val_noise: float = 0.0,
    train_noise: float = 0.0,
) -> dict:
    import numpy as np
    import torch
    from torch.nn import functional as F

    from core.shards import joint_limits
    from model.grounding import GroundedReachHead
    from model.training.batches import cell_index

    torch.manual_seed(seed)
    btr, ctr, jtr, _, image_size, celltr = load(shard_dir, "train", input_size, region)
    bva, cva, jva, bgva, _, cellva = load(shard_dir, "val", input_size, region)
    _, lower, upper = joint_limits(shard_dir)
    head = GroundedReachHead(
        8, 9, 8, input_size, image_size, hidden=(256, 256), camera=camera, reach=head_kind, levels=board.levels
    )
    if head_kind == "cell":
        from datagen.shards.inputs import cell_joints

        head.set_cell_joints(torch.from_numpy(cell_joints(ik_grid, board.squares, board.levels, lower, upper)))
    grid = (board.squares, board.levels)
    ctr_idx = cell_index(torch.from_numpy(celltr), grid)
    # box noise (input pixels, per edge): the validation boxes once, from their own seeded stream
    bva = bva + val_noise * torch.randn(bva.shape, generator=torch.Generator().manual_seed(seed + 1))
    gtr, gva = head.geometry(btr, ctr).detach(), head.geometry(bva, cva).detach()
    opt = torch.optim.AdamW(head.parameters(), lr=lr)
    t = time.perf_counter()
    for _ in range(steps):
        idx = torch.randint(0, len(gtr), (batch,))
        if train_noise:
            feats = head.geometry(btr[idx] + train_noise * torch.randn(batch, 4), ctr[idx]).detach()
        else:
            feats = gtr[idx]
        pred, logits = head.outputs(feats)
        loss = ((pred - jtr[idx]) ** 2).mean()
        if logits is not None:
            loss = loss + F.cross_entropy(logits, ctr_idx[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pva, pva_cells = head.outputs(gva)
        err_va = ((pva - jva) ** 2).mean(1)
        err_tr = ((head.outputs(gtr)[0] - jtr) ** 2).mean(1)
    dist = reach(pva.numpy(), cellva, lower, upper, board)
    ok = dist <= board.block_size / 2
    const_va = float(((jtr.mean(0) - jva) ** 2).mean())
    const_tr = float(((jtr.mean(0) - jtr) ** 2).mean())
    out = {
        "head": head_kind,
        "camera": camera,
        "frame": "board" if region is not None else "image",
        "input_size": list(input_size),
        "steps": steps,
        "batch": batch,
        "lr": lr,
        "val_box_noise_px": val_noise,
        "train_box_noise_px": train_noise,
        "seconds": time.perf_counter() - t,
        "train_mse": float(err_tr.mean()),
        "train_constant_mse": const_tr,
        "val_mse": float(err_va.mean()),
        "val_constant_mse": const_va,
        "val_ratio": float(err_va.mean()) / const_va,
        "val_reach_success": float(ok.mean()),
        "val_mean_distance_mm": float(dist.mean() * 1000),
        "val_median_distance_mm": float(np.median(dist) * 1000),
        "per_background": {bg: float(err_va[bgva == bg].mean()) / const_va for bg in sorted(set(bgva))},
        "per_background_reach_success": {bg: float(ok[bgva == bg].mean()) for bg in sorted(set(bgva))},
    }
    if pva_cells is not None:
        true_cells = cell_index(torch.from_numpy(cellva), grid)
        out.update(level_figures(pva_cells, true_cells, head, cellva, lower, upper, board))
    return out


def level_figures(cell_logits, true_cells, head, cells, lower, upper, board) -> dict:
    """The cell head's accuracy, split into its level and its square, its reach with mode
    decoding (the argmax cell's joints: `decode: mode`) and its reach where the level is given
    (the argmax over the true level's cells): what a head that knows how high the target stands
    could reach from the same box."""
    import torch

    levels = board.levels
    pred = cell_logits.argmax(1)
    right_level = pred % levels == true_cells % levels
    right_square = pred // levels == true_cells // levels
    on_level = (torch.arange(cell_logits.shape[1])[None] % levels) == (true_cells[:, None] % levels)
    given = cell_logits.masked_fill(~on_level, float("-inf")).argmax(1)

    def success(pick) -> float:
        return float((reach(head.cell_joints[pick].numpy(), cells, lower, upper, board) <= board.block_size / 2).mean())

    return {
        "val_cell_accuracy": float((pred == true_cells).float().mean()),
        "val_level_accuracy": float(right_level.float().mean()),
        "val_square_accuracy_at_right_level": float(right_square[right_level].float().mean()),
        "val_cell_accuracy_level_given": float((given == true_cells).float().mean()),
        "val_reach_success_mode": success(pred),
        "val_reach_success_level_given": success(given),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", type=Path, default=ROOT / "data" / "shards")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--input-size", type=int, nargs=2, default=(496, 272))
    ap.add_argument("--heads", nargs="+", default=["regress"], choices=["regress", "cell"])
    ap.add_argument("--frame", default="image", choices=["image", "board"])
    ap.add_argument("--ik-grid", type=Path, default=ROOT / "data" / "ik" / "grid.parquet")
    ap.add_argument("--val-box-noise", type=float, default=0.0, help="std (input px) added to each validation box edge")
    ap.add_argument("--train-box-noise", type=float, default=0.0, help="the same, drawn anew for every training batch")
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "learning" / "geometry_oracle.json")
    a = ap.parse_args()
    import torch

    from core.board import Board
    from core.crop import BoardRegion
    from pipeline.params.all_sections import load_all_params

    torch.set_num_threads(1)
    params = load_all_params()
    board = Board.from_params(params["backgrounds"]["board"])
    region = None
    if a.frame == "board":
        region = BoardRegion.from_board(params["backgrounds"]["board"], params["train"]["crop_margin"])
    size = (a.input_size[0], a.input_size[1])
    noise = (a.val_box_noise, a.train_box_noise)
    variants = [(h, cam) for h in a.heads for cam in ((True, False) if h == "regress" else (True,))]
    rows = [
        run(cam, a.steps, a.batch, a.lr, a.seed, a.shards, size, h, region, board, a.ik_grid, *noise)
        for h, cam in variants
    ]
    for r in rows:
        print(
            f"{r['head']:<8} true target box {'+ camera rays' if r['camera'] else 'alone      '} ({r['frame']}): "
            f"val MSE {r['val_mse']:.4f} = {r['val_ratio']:.3f} x constant ({r['val_constant_mse']:.4f}); "
            f"train {r['train_mse'] / r['train_constant_mse']:.3f} x; reach success {r['val_reach_success']:.3f} "
            f"(median {r['val_median_distance_mm']:.1f} mm)"
            + (
                f", cell accuracy {r['val_cell_accuracy']:.3f} (level {r['val_level_accuracy']:.3f}, square at the "
                f"right level {r['val_square_accuracy_at_right_level']:.4f}); level given: cell accuracy "
                f"{r['val_cell_accuracy_level_given']:.3f}, reach {r['val_reach_success_level_given']:.3f} (mode "
                f"decoding without it {r['val_reach_success_mode']:.3f})"
                if "val_cell_accuracy" in r
                else ""
            )
            + "; per val background reach "
            + ", ".join(f"{k} {v:.2f}" for k, v in r["per_background_reach_success"].items())
            + f"; {r['steps']} steps of {r['batch']} in {r['seconds']:.1f} s"
        )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(rows, indent=2) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
