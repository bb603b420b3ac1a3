"""How much of the cell head's miss is its MLP's training: a trained model's own joints MLP fed the
TRUE target box, as trained and after refitting the MLP alone on the training rows' true boxes.

    python -m bench.cell_refit --checkpoint data/learning/<recipe>/models
    python -m bench.cell_refit --checkpoint models --steps 2000 --batch 64 --lr 1e-3 --max-samples 1500

The model learns its cell MLP inside the whole network's training: from attention-weighted boxes,
teacher-forced true boxes and replayed rows, at the network's learning rate, under its global
gradient clip. `bench.geometry_oracle` trains the same MLP alone on the true boxes. This bench
takes the checkpoint's MLP (and the width of its rays' prior), measures it on the validation rows'
true boxes (level and square accuracy, as the oracle reports them), refits it for --steps batches of
training rows' true boxes (metadata only, no images; the oracle's loss: the expected joints' MSE plus
the cells' cross-entropy; everything else frozen), and measures it again. Then it runs the evaluate
stage's code (`pipeline.evaluate.run`) on the checkpoint and on a copy with the refitted MLP: MSE,
both controls, mAP, reach and wrong object, per validation background too. The detector and the
attention are unchanged, so mAP must be too (a check that only the MLP changed). The train stage
makes the same refit after its last step (`train.refit`; both call `model.training.refit`): run on a
model trained with `train.refit.steps: 0` this bench shows what the phase adds, on one trained with
it what a further refit would.

Writes reports/bench/cell_refit.json (`--json PATH` elsewhere); `--save DIR` keeps the refitted
model folder. Validation rows are only measured, never fitted.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench.decoding import evaluate_checkpoint, print_figures
from bench.figures import run_cli, write_figures
from model.training.refit import refit_cell_mlp, restrict_to_support

ROOT = Path(__file__).resolve().parents[1]


def true_box_figures(head, geometry, cells, cell_xyz, lower, upper, board) -> dict[str, float]:
    """bench.geometry_oracle's level figures of `head` on true-box geometry rows."""
    import torch

    from bench.geometry_oracle import level_figures

    with torch.no_grad():
        logits = head.cell_logits(geometry)
    figures = level_figures(logits, cells, head, cell_xyz, lower, upper, board)
    return {k: v for k, v in figures.items() if not k.startswith("val_reach")}


def refit(
    checkpoint: Path, out: Path, steps: int, batch: int, lr: float, seed: int, support: bool = False
) -> dict[str, Any]:
    """Refit the checkpoint's cell MLP on the training rows' true boxes (then, with `support`,
    restrict it to the cells of training targets) into the model folder `out`; the validation
    rows' true-box figures before and after."""
    import torch

    from bench.geometry_oracle import load
    from core.board import Board
    from core.shards import joint_limits
    from core.workspace import stage_paths
    from model.checkpoint import MODEL_FILE, read_record, save_record
    from model.checkpoint import load as load_model
    from model.grounding import GroundedReachHead
    from model.training.batches import cell_index
    from pipeline.params.all_sections import load_all_params

    torch.manual_seed(seed)
    torch.set_num_threads(1)
    src = checkpoint / MODEL_FILE if checkpoint.is_dir() else checkpoint
    model = load_model(src)
    head, cfg = model.visuomotor, model.config
    if not isinstance(head, GroundedReachHead) or cfg.visuomotor.reach != "cell":
        raise SystemExit(
            f"{src}: not a grounded cell head (fusion {cfg.visuomotor.fusion!r}, reach "
            f"{cfg.visuomotor.reach!r}): only the cell head has a cell MLP to refit"
        )
    shards = stage_paths("evaluate")["shards"]
    board = Board.from_params(load_all_params()["backgrounds"]["board"])  # the board the shards were made with
    size, region = tuple(cfg.input_size), cfg.board_region()
    grid = (board.squares, board.levels)
    _, lower, upper = joint_limits(shards)
    rows = {}
    for split in ("train", "val"):
        box, cam, joints, _, _, xyz = load(shards, split, size, region)
        with torch.no_grad():
            geometry = head.geometry(box, cam)
        rows[split] = (geometry, joints, cell_index(torch.from_numpy(xyz), grid), xyz)
    g_va, _, c_va, xyz_va = rows["val"]
    before = true_box_figures(head, g_va, c_va, xyz_va, lower, upper, board)
    g_tr, j_tr, c_tr, _ = rows["train"]
    refit_cell_mlp(head, g_tr, j_tr, c_tr, steps, batch, lr, seed)
    kept = restrict_to_support(head, c_tr, cfg.num_cells) if support else None
    after = true_box_figures(head, g_va, c_va, xyz_va, lower, upper, board)
    record = read_record(src)
    out.mkdir(parents=True, exist_ok=True)
    save_record(out / MODEL_FILE, {**record, "model": model.state_dict()})
    return {
        "train_rows": len(g_tr),
        "val_rows": len(g_va),
        "support_cells": kept,
        "true_box_as_trained": before,
        "true_box_refit": after,
    }


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.cell_refit", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=ROOT / "models")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-samples", type=int, help="validation samples (default: params.yaml's evaluate.max_samples)")
    ap.add_argument("--support", action="store_true", help="then no probability for cells no training target is in")
    ap.add_argument("--save", type=Path, help="keep the refitted model folder here")
    ap.add_argument("--json", type=Path, help="where to write the figures (default reports/bench/cell_refit.json)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = a.save or Path(tmp) / "models"
        fit = refit(a.checkpoint, out, a.steps, a.batch, a.lr, a.seed, a.support)
        print(
            f"{a.checkpoint}: the cell MLP given the true box ({fit['val_rows']} validation rows), "
            f"refit on {fit['train_rows']} training rows for {a.steps} steps of {a.batch} at lr {a.lr}"
            + (f", then restricted to the {fit['support_cells']} cells of training targets" if a.support else "")
        )
        for key in fit["true_box_as_trained"]:
            print(f"  {key:40} {fit['true_box_as_trained'][key]:.4f} -> {fit['true_box_refit'][key]:.4f}")
        results = {
            "as trained": evaluate_checkpoint(a.checkpoint, a.max_samples),
            "refit": evaluate_checkpoint(out, a.max_samples),
        }
    print(f"end to end, {results['refit']['val']['samples']} validation samples:")
    print_figures(results, "model")
    settings = {"steps": a.steps, "batch": a.batch, "lr": a.lr, "seed": a.seed, "support": a.support}
    path = write_figures(
        "cell_refit", {"checkpoint": str(a.checkpoint), **settings, **fit, "evaluate": results}, a.json
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(run_cli(main))
