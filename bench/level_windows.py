"""How far the image around a block tells its level: one small CNN, a window per block, no geometry.

    python -m bench.level_windows                                   # 1x and 2x, all training cameras
    python -m bench.level_windows --scales 1 --squash 0.6           # training windows squashed in height
    python -m bench.level_windows --scales 1 --train-backgrounds bg04 bg07 bg09
    python -m bench.level_windows --scales 1 --sentence             # + what the sentence says of the level

Each block's window is a square of twice the larger side of its true box, from half a side above
the box's top, so that the column under the block lies inside; it is cut from the block's board
crop (core.crop, the model's frame) at `scale` times the model's input size, and area-resampled to
48 x 48 px. A small GroupNorm CNN learns every visible block's level (shards' `cells`) from the
windows of the first `--train-rows` training rows, and is read on the first `--val-rows`
validation rows: each target's level, the stacked targets' apart, per background.

This asks whether the pixels the model sees limit the stacked level on the validation cameras (a
2x crop gives the column under a block twice the pixels), and whether a view of other cameras
helps (`--squash`: each training window's height scaled by a factor drawn from [SQUASH, 1] about
the box's top, as a steeper camera shortens a stack; `--train-backgrounds`: some cameras only).
Writes reports/bench/level_windows.json (`--json PATH` elsewhere) and a contact sheet of the
stacked blocks' windows per camera, reports/bench/level_windows.png (`--sheet PATH`; `--sheet-only`
writes it and trains nothing).

`--sentence` asks what the sentence adds: a sentence-level prior (the model's language encoder,
its masked mean, one linear layer to the levels) is trained on the targets of the next
`--sentence-rows` training rows, rows the CNN never saw, added to the CNN's fixed logits there
(so the prior learns what the window misses, as a level head's logits and a prior would add in
the model), and read on the validation targets beside the CNN alone; the sentence alone is
trained and read the same way.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.figures import run_cli, write_figures

ROOT = Path(__file__).resolve().parents[1]
WINDOW = 48  # px of the CNN's input


def window(image: np.ndarray, box: Sequence[float], size: int = WINDOW) -> np.ndarray:
    """The window of a box [x1, y1, x2, y2] (pixels of `image`): a square of side 2 s (s the box's
    larger side) centred on the box in x, from 0.5 s above its top; area-resampled to size x size."""
    import cv2

    x1, y1, x2, y2 = (float(v) for v in box)
    s = max(x2 - x1, y2 - y1, 2.0)
    n = max(4, int(round(2 * s)))
    shift = np.array([[1.0, 0.0, -((x1 + x2) / 2 - s)], [0.0, 1.0, -(y1 - 0.5 * s)]])
    cut = cv2.warpAffine(image, shift, (n, n), flags=cv2.INTER_LINEAR, borderValue=(128, 128, 128))
    return cv2.resize(cut, (size, size), interpolation=cv2.INTER_AREA)


def level_windows(
    shard_dir: Path,
    split: str,
    rows: int,
    scales: Sequence[int],
    input_size: tuple[int, int],
    region: Any,
    skip: int = 0,
    targets_only: bool = False,
) -> dict[str, Any]:
    """Windows of `rows` rows of a split after the first `skip`: {scale: uint8 [N, 3, S, S]}, each
    block's level [N], background [N], whether it is the row's target [N] and the row's sentence
    [N] (the target first, then every visible block, the target one of them too; `targets_only`:
    the targets alone)."""
    import cv2
    import pyarrow.parquet as pq
    import torch

    from core.crop import Crop
    from model.data import ShardDataset, decode_image

    cv2.setNumThreads(1)
    ds = ShardDataset(shard_dir, split, input_size=input_size, crop=region)
    W, H = input_size
    out: dict[int, list[np.ndarray]] = {z: [] for z in scales}
    levels, backgrounds, is_target, sentences = [], [], [], []
    columns = ["image", "boxes", "cells", "present", "background_id", "target_box", "target_cell", "sentence"]
    n = 0
    for path in ds.files:
        table = pq.read_table(path, columns=columns)
        for i in range(table.num_rows):
            if n >= skip + rows:
                break
            n += 1
            if n <= skip:
                continue
            r = {c: table.column(c)[i].as_py() for c in columns if c != "image"}
            image = decode_image(memoryview(table.column("image")[i].as_buffer()), ds.image_size)
            c = ds.crops[r["background_id"]]
            blocks = [(r["target_box"], r["target_cell"][2], True)]
            if not targets_only:
                blocks += [(b, cell[2], False) for b, cell, p in zip(r["boxes"], r["cells"], r["present"]) if p]
            for z in scales:
                cz = Crop(c.x0, c.y0, c.sx * z, c.sy * z, (W * z, H * z))
                im = cz.apply(image)
                out[z] += [window(im, cz.boxes_to_crop(b)[0]) for b, _, _ in blocks]
            for _, z_level, target in blocks:
                levels.append(int(z_level))
                backgrounds.append(r["background_id"])
                is_target.append(target)
                sentences.append(r["sentence"])
        if n >= skip + rows:
            break
    return {
        "windows": {z: torch.from_numpy(np.stack(v)).permute(0, 3, 1, 2).contiguous() for z, v in out.items()},
        "levels": torch.tensor(levels),
        "background": np.array(backgrounds),
        "target": np.array(is_target),
        "sentence": sentences,
    }


def squash(x: Any, low: float, generator: Any) -> Any:
    """Each window's height scaled by a factor from [low, 1] about its box's top (a quarter of the
    window down), the rows below it filled grey: a stack as a steeper camera shortens it."""
    import torch
    from torch.nn import functional as F

    f = low + (1 - low) * torch.rand(len(x), generator=generator)
    top = -0.5  # the box's top in grid coordinates (-1..1): 0.25 of the window down
    theta = torch.zeros(len(x), 2, 3)
    theta[:, 0, 0] = 1.0
    theta[:, 1, 1] = 1.0 / f
    theta[:, 1, 2] = top * (1 - 1.0 / f)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, padding_mode="zeros", align_corners=False)


def level_cnn(levels: int = 8) -> Any:
    """Four 3 x 3 conv + GroupNorm + ReLU layers (32-128 channels), pooled, one linear layer."""
    from torch import nn

    def block(i: int, o: int) -> list[nn.Module]:
        return [nn.Conv2d(i, o, 3, padding=1), nn.GroupNorm(8, o), nn.ReLU()]

    return nn.Sequential(
        *block(3, 32), nn.MaxPool2d(2), *block(32, 64), nn.MaxPool2d(2), *block(64, 128), nn.MaxPool2d(2),
        *block(128, 128), nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(128, levels),
    )  # fmt: skip


def fit(x: Any, y: Any, epochs: int, seed: int, squash_low: float) -> Any:
    """The CNN trained on uint8 windows x [N, 3, S, S] and levels y [N] (AdamW, one-cycle lr,
    batch 128, horizontal flips; `squash_low` < 1 adds the height squash)."""
    import torch
    from torch.nn import functional as F

    torch.manual_seed(seed)
    model = level_cnn()
    opt = torch.optim.AdamW(model.parameters(), 2e-3, weight_decay=1e-4)
    batches = len(x) // 128
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 2e-3, total_steps=epochs * batches)
    draw = torch.Generator().manual_seed(seed)
    model.train()
    for _ in range(epochs):
        perm = torch.randperm(len(x), generator=draw)
        for k in range(batches):
            idx = perm[k * 128 : (k + 1) * 128]
            xb = x[idx].float() / 255 - 0.5
            if squash_low < 1:
                xb = squash(xb, squash_low, draw)
            if float(torch.rand(1, generator=draw)) < 0.5:
                xb = xb.flip(3)
            loss = F.cross_entropy(model(xb), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    return model.eval()


def logits_of(model: Any, x: Any) -> Any:
    """The CNN's level logits [N, levels] of uint8 windows x."""
    import torch

    with torch.no_grad():
        return torch.cat([model(x[i : i + 512].float() / 255 - 0.5) for i in range(0, len(x), 512)])


def predict(model: Any, x: Any) -> Any:
    return logits_of(model, x).argmax(1)


class SentencePrior:
    """Level logits [N, levels] from a sentence: the model's language encoder (params.yaml's
    `train.language`), the masked mean of its token encodings, one linear layer (zero at the start)."""

    def __init__(self, sentences: Sequence[str], language: dict[str, Any], levels: int = 8, seed: int = 0):
        import torch
        from torch import nn

        from model.language import LanguageEncoder
        from model.vocab import Tokenizer

        torch.manual_seed(seed)
        self.tokenizer = Tokenizer.build(sentences)
        self.encoder = LanguageEncoder(len(self.tokenizer), **language)
        self.out = nn.Linear(int(language["d_model"]), levels)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.parts = nn.ModuleList([self.encoder, self.out])

    def ids(self, sentences: Sequence[str]) -> tuple[Any, Any]:
        import torch

        enc = [self.tokenizer.encode(t) for t in sentences]
        width = max(len(e) for e in enc)
        tokens = torch.tensor([e + [0] * (width - len(e)) for e in enc])
        return tokens, tokens > 0

    def __call__(self, tokens: Any, mask: Any) -> Any:
        from model.language import masked_mean

        return self.out(masked_mean(*self.encoder(tokens, mask)))

    def fit(self, sentences: Sequence[str], y: Any, base: Any, epochs: int = 6, seed: int = 0) -> SentencePrior:
        """Cross-entropy of base + prior (base: fixed logits [N, levels], zeros for the sentence
        alone) against the levels y, AdamW at 1e-3, batch 64."""
        import torch
        from torch.nn import functional as F

        tokens, mask = self.ids(sentences)
        opt = torch.optim.AdamW(self.parts.parameters(), 1e-3, weight_decay=1e-4)
        draw = torch.Generator().manual_seed(seed)
        self.parts.train()
        for _ in range(epochs):
            perm = torch.randperm(len(y), generator=draw)
            for k in range(0, len(y) - 63, 64):
                idx = perm[k : k + 64]
                loss = F.cross_entropy(base[idx] + self(tokens[idx], mask[idx]), y[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
        self.parts.eval()
        return self

    def logits(self, sentences: Sequence[str]) -> Any:
        import torch

        tokens, mask = self.ids(sentences)
        with torch.no_grad():
            return torch.cat([self(tokens[i : i + 256], mask[i : i + 256]) for i in range(0, len(tokens), 256)])


def read_out(right: Any, levels: Any, target: np.ndarray, background: np.ndarray) -> dict[str, Any]:
    """Level accuracy of the targets, the stacked (level >= 1) and the table-level ones apart, and
    the stacked targets' per background."""
    import torch

    t = torch.from_numpy(target)
    stacked = t & (levels >= 1)

    def share(mask: Any) -> float | None:
        return float(right[mask].float().mean()) if bool(mask.any()) else None

    out: dict[str, Any] = {
        "targets": int(t.sum()),
        "target_level_accuracy": share(t),
        "stacked_targets": int(stacked.sum()),
        "stacked_target_level_accuracy": share(stacked),
        "table_target_level_accuracy": share(t & (levels == 0)),
        "stacked_by_background": {},
    }
    for bg in sorted(set(background[target])):
        out["stacked_by_background"][bg] = share(stacked & torch.from_numpy(background == bg))
    return out


def contact_sheet(
    train: dict[str, Any], val: dict[str, Any], scale: int, path: Path, per_camera: int = 4, zoom: int = 2
) -> Path:
    """A PNG of windows: per validation background one row of its first stacked targets, then one
    row per training background of its first stacked blocks; each labelled camera and level."""
    import cv2

    def row(data: dict[str, Any], bg: str, targets_only: bool) -> np.ndarray | None:
        pick = (data["background"] == bg) & (data["levels"].numpy() >= 1)
        if targets_only:
            pick &= data["target"]
        idx = np.where(pick)[0][:per_camera]
        if not len(idx):
            return None
        tiles = []
        for i in idx:
            w = data["windows"][scale][i].permute(1, 2, 0).numpy()
            w = cv2.resize(w, (WINDOW * zoom, WINDOW * zoom), interpolation=cv2.INTER_NEAREST)
            label = f"{bg} z{int(data['levels'][i])}"
            cv2.putText(w, label, (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
            tiles.append(w)
        tiles += [np.zeros_like(tiles[0])] * (per_camera - len(tiles))
        return np.hstack(tiles)

    rows = [row(val, bg, True) for bg in sorted(set(val["background"]))]
    rows += [row(train, bg, False) for bg in sorted(set(train["background"]))]
    sheet = np.vstack([r for r in rows if r is not None])
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise SystemExit(f"{path}: could not write the contact sheet")
    return path


def sentence_priors(
    a: argparse.Namespace, model: Any, val: dict[str, Any], section: dict[str, Any], size: tuple[int, int], region: Any
) -> list[dict[str, Any]]:
    """The validation targets' level from the CNN and a sentence prior fitted on held-out targets,
    and from the sentence alone (first scale)."""
    import torch

    z = a.scales[0]
    watch = time.perf_counter()
    held = level_windows(a.shards, "train", a.sentence_rows, [z], size, region, skip=a.train_rows, targets_only=True)
    base = logits_of(model, held["windows"][z])
    t = np.where(val["target"])[0]
    val_cnn = logits_of(model, val["windows"][z][torch.from_numpy(t)])
    val_sentences = [val["sentence"][i] for i in t]
    language = dict(section["language"])
    out = []
    for name, fixed, at_val in (
        ("cnn + sentence prior", base, val_cnn),
        ("sentence alone", torch.zeros_like(base), torch.zeros_like(val_cnn)),
    ):
        prior = SentencePrior(held["sentence"], language, seed=a.seed).fit(held["sentence"], held["levels"], fixed)
        right = predict_all(val, t, (at_val + prior.logits(val_sentences)).argmax(1))
        row = {
            "read": name,
            "prior_rows": len(held["levels"]),
            **read_out(right, val["levels"], val["target"], val["background"]),
        }
        out.append(row)
        print(
            f"{name} (scale {z}x, prior fitted on {row['prior_rows']} held-out targets): validation targets "
            f"{row['target_level_accuracy']:.3f}: stacked {row['stacked_target_level_accuracy']:.3f}, on the table "
            f"{row['table_target_level_accuracy']:.3f} ({time.perf_counter() - watch:.0f} s)"
        )
    right = predict_all(val, t, val_cnn.argmax(1))
    out.append({"read": "cnn alone", **read_out(right, val["levels"], val["target"], val["background"])})
    return out


def predict_all(val: dict[str, Any], targets: np.ndarray, levels: Any) -> Any:
    """Right or wrong [N] over every validation window: the targets' from `levels`, False elsewhere
    (read_out reads the targets only)."""
    import torch

    right = torch.zeros(len(val["levels"]), dtype=torch.bool)
    right[torch.from_numpy(targets)] = levels == val["levels"][torch.from_numpy(targets)]
    return right


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.level_windows", description=__doc__.split("\n\n")[0])
    ap.add_argument("--shards", type=Path, default=ROOT / "data" / "shards")
    ap.add_argument("--train-rows", type=int, default=6000)
    ap.add_argument("--val-rows", type=int, default=1500)
    ap.add_argument("--scales", type=int, nargs="+", default=[1, 2], help="crop sizes, times the model's input")
    ap.add_argument("--train-backgrounds", nargs="*", help="train on these backgrounds' rows only")
    ap.add_argument("--squash", type=float, default=1.0, help="lowest height factor of the training windows (1: off)")
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="where to write the figures (default reports/bench/level_windows.json)")
    ap.add_argument(
        "--sheet", type=Path, default=ROOT / "reports" / "bench" / "level_windows.png", help="the contact sheet (PNG)"
    )
    ap.add_argument("--sheet-only", action="store_true", help="write the contact sheet of the windows, train no CNN")
    ap.add_argument("--sentence", action="store_true", help="also a sentence-level prior on the CNN (first scale)")
    ap.add_argument("--sentence-rows", type=int, default=6000, help="training rows after the CNN's, for the prior")
    a = ap.parse_args(argv)
    if not 0 < a.squash <= 1:
        raise SystemExit(f"--squash {a.squash}: a height factor in (0, 1]")
    import torch

    from core.crop import BoardRegion
    from pipeline.params import backgrounds as backgrounds_params
    from pipeline.params import load_params
    from pipeline.params import train as train_params

    torch.set_num_threads(2)
    params = load_params(backgrounds_params.SECTION, train_params.SECTION)
    section = params["train"]
    region = BoardRegion.from_board(params["backgrounds"]["board"], float(section["crop_margin"]))
    size = (int(section["input_size"][0]), int(section["input_size"][1]))
    watch = time.perf_counter()
    train = level_windows(a.shards, "train", a.train_rows, a.scales, size, region)
    val = level_windows(a.shards, "val", a.val_rows, a.scales, size, region)
    keep = np.ones(len(train["levels"]), bool)
    if a.train_backgrounds:
        unknown = sorted(set(a.train_backgrounds) - set(train["background"]))
        if unknown:
            raise SystemExit(f"--train-backgrounds {unknown}: not among the first {a.train_rows} training rows")
        keep = np.isin(train["background"], a.train_backgrounds)
    print(
        f"windows of {a.train_rows} training rows ({int(keep.sum())} blocks kept) and {a.val_rows} validation rows "
        f"({len(val['levels'])} blocks) in {time.perf_counter() - watch:.0f} s"
    )
    print(f"wrote {contact_sheet(train, val, a.scales[0], a.sheet)} (windows at {a.scales[0]} x)")
    if a.sheet_only:
        return
    rows = []
    models = {}
    for z in a.scales:
        watch = time.perf_counter()
        x, y = train["windows"][z][torch.from_numpy(keep)], train["levels"][torch.from_numpy(keep)]
        model = models[z] = fit(x, y, a.epochs, a.seed, a.squash)
        head = min(5000, len(x))
        seen = predict(model, x[:head]) == y[:head]  # blocks the CNN trained on
        right = predict(model, val["windows"][z]) == val["levels"]
        row = {
            "scale": z,
            "training_blocks": len(x),
            "training_level_accuracy": float(seen.float().mean()),
            "training_stacked_level_accuracy": float(seen[y[:head] >= 1].float().mean()),
            **read_out(right, val["levels"], val["target"], val["background"]),
            "seconds": time.perf_counter() - watch,
        }
        rows.append(row)
        per_bg = ", ".join(f"{bg} {v:.3f}" for bg, v in row["stacked_by_background"].items() if v is not None)
        print(
            f"scale {z}x: training blocks {row['training_level_accuracy']:.3f} (stacked "
            f"{row['training_stacked_level_accuracy']:.3f}) | validation targets "
            f"{row['target_level_accuracy']:.3f}: stacked {row['stacked_target_level_accuracy']:.3f} "
            f"(n {row['stacked_targets']}; {per_bg}), on the table {row['table_target_level_accuracy']:.3f} "
            f"({row['seconds']:.0f} s)"
        )
    sentence_rows = []
    if a.sentence:
        sentence_rows = sentence_priors(a, models[a.scales[0]], val, section, size, region)
    figures = {
        "train_rows": a.train_rows,
        "val_rows": a.val_rows,
        "train_backgrounds": a.train_backgrounds or "all",
        "squash": a.squash,
        "epochs": a.epochs,
        "seed": a.seed,
        "window_px": WINDOW,
        "rows": rows,
        "sentence_rows": sentence_rows,
    }
    print(f"wrote {write_figures('level_windows', figures, a.json)}")


if __name__ == "__main__":
    sys.exit(run_cli(main))
