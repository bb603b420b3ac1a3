"""Where the grounded head's reaches go wrong: the block it attends to, then the cell it picks.

    python -m bench.grounding_errors                      # models/, the first 600 validation samples
    python -m bench.grounding_errors --checkpoint data/learning/<recipe>/models --max-samples 1500
    python -m bench.grounding_errors --max-samples 1500 --without-level-head --json /tmp/no-level.json
    python -m bench.grounding_errors --max-samples 1500 --without-sentence-levels --json /tmp/no-sentence.json
    python -m bench.grounding_errors --max-samples 1500 --outline --json /tmp/outline.json
    python -m bench.grounding_errors --max-samples 1500 --without-on-board --json /tmp/every-anchor.json

For each validation sample (the shards' seeded order, as evaluate takes them) the model runs with
its sentence; the grounded head's attention logits and cell logits are read at its output. The
attended box is the top anchor's (what `decode: mode` uses), decoded by the box regression. Each
sample falls in one class:

- `right block, right cell`: the attended box overlaps the target's box by IoU >= 0.5 and the
  argmax cell is the target's;
- `right block, wrong level` / `right block, wrong x-y` / `right block, wrong x-y and level`: the
  box is the target's, the cell is not (its level only / its square only / both);
- `other block`: the attended box overlaps another block of the scene better than the target;
- `no block`: it overlaps no block by IoU >= 0.5.

Prints the share of each class, per validation background too, and by the target's level (the
cell right; the square right but the level too low or too high), and, for every camera of the
shards, how far a block one level up moves in the model's frame against the block's height there
(`level_cue`: the image evidence of a block's level that its box carries), and writes them to
reports/bench/grounding_errors.json (`--json PATH` elsewhere). Tells a grounding error (which block)
from a geometry error (which cell of the right block), the two causes of a missed reach.
`--without-level-head` reads the cells without the level head's logits (level_features), the box's
geometry alone: what the image's level evidence adds; `--without-sentence-levels` without the
sentence's per-level logits (sentence_levels): what the sentence's word on the level adds.
`--outline` shows a model trained on whole crops its crops grey outside the board region's outline
(train.crop_outline) at inference: how much of its grounding errors the off-board pixels cause.
`--on-board` / `--without-on-board` attend at inference only to the anchors over the board
(visuomotor.on_board) / to every anchor, whatever the model was trained with: what the distractors
beside the board take of the reaches.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter, defaultdict
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.figures import run_cli, write_figures

ROOT = Path(__file__).resolve().parents[1]
CLASSES = (
    "right block, right cell",
    "right block, wrong level",
    "right block, wrong x-y",
    "right block, wrong x-y and level",
    "other block",
    "no block",
)
MATCH_IOU = 0.5


def classify(attended: np.ndarray, target: np.ndarray, others: np.ndarray, cell: tuple, true_cell: tuple) -> str:
    """One sample's class (CLASSES) from the attended box, the target's box, the other blocks'
    boxes [K, 4] and the argmax / true cells (x, y, z)."""
    from model.metrics import box_iou

    on_target = float(box_iou(attended, target)[0, 0])
    on_other = float(box_iou(attended, others).max()) if len(others) else 0.0
    if on_target >= MATCH_IOU and on_target >= on_other:
        if tuple(cell) == tuple(true_cell):
            return CLASSES[0]
        if tuple(cell[:2]) == tuple(true_cell[:2]):
            return CLASSES[1]
        return CLASSES[2] if cell[2] == true_cell[2] else CLASSES[3]
    return CLASSES[-2] if on_other >= MATCH_IOU else CLASSES[-1]  # other block / no block


def attended_and_cells(
    checkpoint: Path,
    max_samples: int,
    batch_size: int = 4,
    level_head: bool = True,
    sentence_levels: bool = True,
    outline: bool = False,
    on_board: bool | None = None,
) -> tuple[list[dict[str, Any]], dict[str, dict[str, Any]], Any, bool]:
    """Per validation sample: background, attended box, target box, the other blocks' boxes,
    argmax and true cell; with every background's camera in the model's frame, the board and
    whether the attention was over the board's anchors alone (on_board).
    `level_head` / `sentence_levels` False: the cells without the level head's / the sentence's
    per-level logits (ablations at inference); `outline` True: the crops grey outside the region's
    outline whether or not the model was trained so; `on_board` True / False: the attention over the
    anchors over the board / over every anchor (None: as the model's config has it)."""
    import torch
    from torch.utils.data import DataLoader

    from core.crop import Crop
    from core.workspace import stage_paths
    from model.batch import collate
    from model.checkpoint import load
    from model.data import ShardDataset
    from model.grounding import GroundedReachHead

    model = load(checkpoint)
    if not isinstance(model.visuomotor, GroundedReachHead):
        raise SystemExit(
            f"{checkpoint}: fusion {model.config.visuomotor.fusion!r}: only the grounded head attends to a block"
        )
    if not level_head:
        if model.visuomotor.level is None:
            raise SystemExit(f"{checkpoint}: --without-level-head: this model has no level head (level_features)")
        model.visuomotor.level = None
    if not sentence_levels:
        if model.visuomotor.sentence_level is None:
            raise SystemExit(f"{checkpoint}: --without-sentence-levels: this model has none (sentence_levels)")
        model.visuomotor.sentence_level = None
    if on_board is not None:
        if on_board and not model.visuomotor.camera:
            raise SystemExit(f"{checkpoint}: --on-board: this model takes no camera to cast the anchors' rays")
        model.visuomotor.on_board = on_board
    cfg = model.config
    region = cfg.board_region()
    if outline:
        if region is None:
            raise SystemExit(f"{checkpoint}: --outline: this model sees whole images, not board crops")
        region = replace(region, outline=True)
    shards = ROOT / stage_paths("evaluate", ROOT / "dvc.yaml")["shards"]  # the workspace's, as evaluate reads them
    dataset = ShardDataset(
        shards,
        "val",
        input_size=cfg.input_size,
        tokenizer=model.tokenizer,
        shuffle=False,
        rows=range(max_samples),
        crop=region,
    )
    captured: list[tuple[Any, ...]] = []

    def keep(module: Any, args: tuple[Any, ...], output: tuple[Any, ...]) -> None:
        boxes, logits, cells = args[3], output[1], output[2]  # the head returns (joints, grounding logits, cells, ...)
        top = logits.argmax(1)
        captured.append((boxes[torch.arange(len(boxes)), top].numpy(), cells.argmax(1).numpy()))

    hook = model.visuomotor.register_forward_hook(keep)
    levels, squares = cfg.board.levels, cfg.board.squares
    rows: list[dict[str, Any]] = []
    with torch.inference_mode():
        for batch in DataLoader(dataset, batch_size=batch_size, collate_fn=collate):
            captured.clear()
            camera = batch["camera"] if "camera" in batch else None
            model(list(batch["image"]), batch["tokens"], batch["token_mask"], camera=camera)
            (boxes, cells) = captured[0]
            for k in range(len(boxes)):
                target = batch["target_box"][k].numpy().reshape(1, 4)
                blocks = batch["boxes"][k].numpy().reshape(-1, 4)
                others = blocks[[not np.allclose(b, target[0], atol=1e-3) for b in blocks]]
                c = int(cells[k])
                rows.append(
                    {
                        "background": batch["sample_id"][k].split("_")[1],
                        "attended": boxes[k].reshape(1, 4),
                        "target": target,
                        "others": others,
                        "cell": (c // (squares * levels), (c // levels) % squares, c % levels),
                        "true_cell": tuple(int(v) for v in batch["target_cell"][k]),
                    }
                )
    hook.remove()
    (iw, ih), (w, h) = dataset.image_size, dataset.input_size
    whole = Crop(0.0, 0.0, w / iw, h / ih, (w, h))  # the whole image, resized (frame: image)
    cameras = {bg: dataset.crops.get(bg, whole).camera(c) for bg, c in dataset.meta["cameras"].items()}
    return rows, cameras, cfg.board, bool(model.visuomotor.on_board)


def level_cue(cameras: dict[str, dict[str, Any]], board: Any) -> dict[str, dict[str, float]]:
    """Per camera {K, R, t} of the model's frame: medians over the board's cells of the vertical
    image shift of a block one level up (px), the block's projected height (px), and their ratio.
    A small ratio (a camera looking steeply down) leaves the level to cues other than the box."""
    from core.camera import project

    s, b, n, levels = board.square_size, board.block_size, board.squares, board.levels
    corners = np.array([[dx, dy, dz] for dx in (-1, 1) for dy in (-1, 1) for dz in (-1, 1)], float) * b / 2
    x, y, z = np.meshgrid(np.arange(n), np.arange(n), np.arange(levels), indexing="ij")
    centres = np.stack([(x + 0.5) * s, (y + 0.5) * s, (z + 0.5) * b], -1)  # [n, n, levels, 3]
    out = {}
    for bg, cam in sorted(cameras.items()):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = np.asarray(cam["R"], float), np.asarray(cam["t"], float).ravel()
        v = project(np.asarray(cam["K"], float), T, centres[..., None, :] + corners)[..., 1]  # [n, n, levels, 8]
        top, bottom = v.min(-1), v.max(-1)
        shift = float(np.median(top[..., :-1] - top[..., 1:]))
        height = float(np.median(bottom - top))
        out[bg] = {"shift_px": round(shift, 2), "height_px": round(height, 2), "ratio": round(shift / height, 3)}
    return out


def shares(classes: Sequence[str]) -> dict[str, float]:
    counts = Counter(classes)
    return {c: counts[c] / max(1, len(classes)) for c in CLASSES}


def box_error(rows: list[dict[str, Any]]) -> dict[str, list[float]]:
    """The attended box minus the target's box per edge (x1, y1, x2, y2): mean, std, median |.|."""
    d = np.array([np.ravel(r["attended"]) - np.ravel(r["target"]) for r in rows])
    stats = {"mean": d.mean(0), "std": d.std(0), "median_abs": np.median(np.abs(d), 0)}
    return {k: [round(float(v), 2) for v in values] for k, values in stats.items()}


def by_target_level(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The argmax cell against the target's level (z): per target level, the samples, the share
    whose cell is right, and, where the square is right and the level is not, how often the level
    is too low or too high (an underestimated stack reads as `too_low`)."""
    out: dict[str, Any] = {}
    for z in sorted({int(r["true_cell"][2]) for r in rows}):
        at = [r for r in rows if int(r["true_cell"][2]) == z]
        square = [r for r in at if tuple(r["cell"][:2]) == tuple(r["true_cell"][:2])]
        out[str(z)] = {
            "samples": len(at),
            "cell_right": sum(tuple(r["cell"]) == tuple(r["true_cell"]) for r in at) / len(at),
            "square_right_level_too_low": sum(r["cell"][2] < z for r in square) / len(at),
            "square_right_level_too_high": sum(r["cell"][2] > z for r in square) / len(at),
        }
    return out


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.grounding_errors", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=ROOT / "models")
    ap.add_argument("--max-samples", type=int, default=600)
    ap.add_argument(
        "--json", type=Path, help="where to write the figures (default reports/bench/grounding_errors.json)"
    )
    ap.add_argument(
        "--without-level-head", action="store_true", help="the cells without the level head's logits (an ablation)"
    )
    ap.add_argument(
        "--without-sentence-levels", action="store_true", help="the cells without the sentence's level logits"
    )
    ap.add_argument("--outline", action="store_true", help="the crops grey outside the board region's outline")
    board = ap.add_mutually_exclusive_group()
    board.add_argument(
        "--on-board", dest="on_board", action="store_const", const=True, help="attend to the anchors over the board"
    )
    board.add_argument(
        "--without-on-board", dest="on_board", action="store_const", const=False, help="attend to every anchor"
    )
    a = ap.parse_args(argv)
    rows, cameras, board, attended_on_board = attended_and_cells(
        a.checkpoint,
        a.max_samples,
        level_head=not a.without_level_head,
        sentence_levels=not a.without_sentence_levels,
        outline=a.outline,
        on_board=a.on_board,
    )
    per_bg: dict[str, list[str]] = defaultdict(list)
    every = []
    for r in rows:
        c = classify(r["attended"], r["target"], r["others"], r["cell"], r["true_cell"])
        per_bg[r["background"]].append(c)
        every.append(c)
    overall = shares(every)
    per_background = {bg: {"samples": len(v), **shares(v)} for bg, v in sorted(per_bg.items())}
    figures = {
        "samples": len(rows),
        "level_head": not a.without_level_head,
        "sentence_levels": not a.without_sentence_levels,
        "outline_forced": a.outline,  # the model's own crop_outline holds in its config
        "on_board": attended_on_board,  # the model's visuomotor.on_board, or as --on-board / --without-on-board set it
        "all": overall,
        "per_background": per_background,
    }
    on_target = [r for r, c in zip(rows, every) if c.startswith("right block")]
    if on_target:
        error = box_error(on_target)
        figures["right_block_box_error_px"] = error
        print(
            "attended box - target box on the right-block samples (input px, x1 y1 x2 y2): "
            f"mean {error['mean']}, std {error['std']}, median |error| {error['median_abs']}"
        )
    print(
        f"{a.checkpoint}: {len(rows)} validation samples; attended = the top anchor's box, IoU >= {MATCH_IOU}; "
        + ("the anchors over the board alone (on_board)" if attended_on_board else "every anchor")
    )
    print(f"{'':32} {'all':>6} " + " ".join(f"{bg:>6}" for bg in per_background))
    for c in CLASSES:
        cols = " ".join(f"{v[c]:6.3f}" for v in per_background.values())
        print(f"{c:32} {overall[c]:6.3f} {cols}")
    levels = by_target_level(rows)
    figures["by_target_level"] = levels
    print("by the target's level (z): samples, cell right, square right but level too low / too high")
    for z, v in levels.items():
        print(
            f"  z {z}: {v['samples']:5d}  {v['cell_right']:.3f}  "
            f"{v['square_right_level_too_low']:.3f} / {v['square_right_level_too_high']:.3f}"
        )
    cue = level_cue(cameras, board)
    figures["level_cue"] = cue
    print("per camera, in the model's frame: a block one level up moves (px) / the block's height (px) = ratio")
    for bg, v in cue.items():
        print(f"  {bg}: {v['shift_px']:5.1f} / {v['height_px']:5.1f} = {v['ratio']:.2f}")
    path = write_figures("grounding_errors", figures, a.json)
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(run_cli(main))
