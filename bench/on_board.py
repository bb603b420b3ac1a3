"""The grounded head's attention over every anchor and over the board's anchors alone
(`visuomotor.on_board`), side by side on one trained model: the same checkpoint, the same
validation samples, evaluated once each way.

    python -m bench.on_board                        # models/
    python -m bench.on_board --checkpoint data/learning/<recipe>/models --max-samples 1500

`on_board` acts at inference only: an anchor whose box centre's ray meets no block level's plane
over the board's squares gets the lowest attention logit, so a distractor beside the board cannot
be the block the arm reaches for; training is the same either way. So one checkpoint trained
with or without it tells what it does. Runs the evaluate stage's own code on copies of the model
file whose config sets it on and off (`bench.decoding`'s evaluation); prints MSE, both controls,
mAP, reach success and wrong object each way and per validation background, and writes them to
reports/bench/on_board.json (`--json PATH` elsewhere). The detector is the same both ways, so mAP
is too (a check that only the attention changed). Draws, for each validation background and each
training background with distractors, one crop as the model sees it with the pixels where no
admitted box centre can lie darkened: reports/bench/on_board.png (`--sheet PATH`; `--sheet-only`
draws it and evaluates nothing).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench.decoding import compare
from bench.figures import run_cli

ROOT = Path(__file__).resolve().parents[1]
WAYS = {"every": False, "on_board": True}  # the anchors attended: every one, or those over the board


def admitted(head: Any, camera: Any, size: tuple[int, int]) -> Any:
    """[h, w] bool: whether a box centred on each pixel of the model's frame (w, h) is over the board."""
    import torch

    w, h = size
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    boxes = torch.stack([u, v, u, v], -1).reshape(1, -1, 4).double()
    return head.double().over_board(boxes, camera[None].double())[0].view(h, w).numpy()


def draw_sheet(checkpoint: Path, path: Path) -> Path:
    """One crop per validation background and per training background with distractors, the pixels
    no admitted box centre can lie on darkened; titled with the share of the frame admitted."""
    import numpy as np

    from core.workspace import stage_paths
    from evaluation.figures import pyplot, save_figure
    from model.checkpoint import load
    from model.data import ShardDataset
    from pipeline.params import backgrounds, load_params

    model = load(checkpoint)
    if not getattr(model.visuomotor, "camera", False):
        raise SystemExit(f"{checkpoint}: not a grounded head with the camera: no anchor's ray to cast")
    cfg, shards = model.config, ROOT / stage_paths("evaluate")["shards"]
    bg_params = load_params(backgrounds.SECTION)["backgrounds"]
    val = set(bg_params["val"])
    wanted = {"val": val, "train": set(bg_params["distractors"]) - val}
    panels: list[tuple[str, Any, Any]] = []
    for split, only in wanted.items():
        rows = ShardDataset(
            shards, split, input_size=cfg.input_size, tokenizer=model.tokenizer, shuffle=False,
            rows=range(400), crop=cfg.board_region(),
        )  # fmt: skip
        seen: set[str] = set()
        for sample in rows:
            bg = sample["sample_id"].split("_")[1]
            if bg in seen or bg not in only:
                continue
            seen.add(bg)
            image = sample["image"].permute(1, 2, 0).numpy()
            panels.append((f"{bg} ({split})", image, admitted(model.visuomotor, sample["camera"], cfg.input_size)))
            if seen == only:  # one sample of each is enough: decode no more
                break
    plt = pyplot()
    cols = 3
    fig, axes = plt.subplots((len(panels) + cols - 1) // cols, cols, figsize=(4.2 * cols, 2.8 * len(panels) / cols))
    for ax in np.ravel(axes):
        ax.axis("off")
    for ax, (title, image, ok) in zip(np.ravel(axes), sorted(panels)):
        ax.imshow(np.clip(image, 0, 1) * np.where(ok, 1.0, 0.35)[..., None])
        ax.set_title(f"{title}: {ok.mean():.0%} admitted", fontsize=9)
    fig.suptitle("visuomotor.on_board: where an attended box centre may lie (the rest darkened)", fontsize=10)
    return save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.on_board", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=ROOT / "models")
    ap.add_argument("--json", type=Path, help="where to write the figures (default reports/bench/on_board.json)")
    ap.add_argument("--max-samples", type=int, help="validation samples (default: params.yaml's evaluate.max_samples)")
    ap.add_argument("--sheet", type=Path, default=ROOT / "reports" / "bench" / "on_board.png", help="the PNG")
    ap.add_argument("--sheet-only", action="store_true", help="draw the admitted region only, evaluate nothing")
    a = ap.parse_args(argv)
    print(f"wrote {draw_sheet(a.checkpoint, a.sheet)}")
    if a.sheet_only:
        return
    compare("on_board", a.checkpoint, {way: {"on_board": on} for way, on in WAYS.items()}, a.max_samples, a.json)


if __name__ == "__main__":
    sys.exit(run_cli(main))
