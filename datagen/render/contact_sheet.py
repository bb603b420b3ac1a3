"""The contact sheet for people (reports/renders.png): annotated and zoomed renders, a few per
background."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any, cast

import cv2
import numpy as np

from core.blocks import COLOUR_RGB
from datagen.render.config import OUTPUT_SIZE


def draw_annotations(img: np.ndarray, row: Mapping[str, Any]) -> np.ndarray:
    """Boxes (class colour), class names and visible fractions drawn on a decoded render; the
    target's box thick with a 'TARGET' tag; hidden blocks listed in the corner."""
    out = img.copy()
    hidden = []
    for box, cls, bid, vis, pres in zip(row["boxes"], row["classes"], row["block_ids"], row["visible"], row["present"]):
        if not pres or box is None:
            hidden.append(f"{bid}:{cls}")
            continue
        colour = COLOUR_RGB[cls.split("_", 1)[1]]
        bgr = tuple(int(255 * c) for c in colour[::-1])
        x1, y1, x2, y2 = (int(round(v)) for v in box)
        target = bid == row["target_block_id"]
        cv2.rectangle(out, (x1, y1), (x2 - 1, y2 - 1), (0, 0, 0), 4 if target else 3)
        cv2.rectangle(out, (x1, y1), (x2 - 1, y2 - 1), bgr, 2 if target else 1)
        text = f"{'TARGET ' if target else ''}{cls} {vis:.2f}"
        cv2.putText(out, text, (x1, max(10, y1 - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, text, (x1, max(10, y1 - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.38, bgr, 1, cv2.LINE_AA)
    lines = [str(row["sample_id"])] + ([f"hidden: {', '.join(hidden)}"] if hidden else [])
    for k, t in enumerate(lines):
        cv2.putText(out, t, (8, 22 + 20 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(out, t, (8, 22 + 20 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def pick_sheet_samples(
    samples: Any, backgrounds: Sequence[str], n_blocks: Mapping[int, int], n_backgrounds: int = 4
) -> list[tuple[str, list[str]]]:
    """For up to n backgrounds spread over `backgrounds`: a clean sample and a noisy variant of
    one layout (the busiest one not shown yet), else any clean and any noisy sample there."""
    bgs = list(backgrounds)
    if not bgs:
        return []
    picks, used = [], set()
    for bg in dict.fromkeys(bgs[round(i)] for i in np.linspace(0, len(bgs) - 1, min(n_backgrounds, len(bgs)))):
        sel = samples[samples["background_id"] == bg]
        if sel.empty:
            continue
        pairs = []
        for lid, g in sel.groupby("layout_id", sort=True):
            clean, noisy = g[g["variant"] == 0], g[g["variant"] > 0]
            if len(clean) and len(noisy):
                pairs.append(
                    (
                        int(lid) in used,
                        -int(n_blocks.get(int(lid), 0)),
                        int(lid),
                        [clean["sample_id"].iloc[0], noisy["sample_id"].iloc[0]],
                    )
                )
        if pairs:
            _, _, lid, ids = min(pairs, key=lambda p: p[:3])
            used.add(lid)
        else:
            clean, noisy = sel[sel["variant"] == 0], sel[sel["variant"] > 0]
            ids = ([clean["sample_id"].iloc[0]] if len(clean) else []) + (
                [noisy["sample_id"].iloc[0]] if len(noisy) else []
            )
        picks.append((bg, ids))
    return picks


def _zoom(img: np.ndarray, rows: Sequence[Mapping[str, Any]], size: tuple[int, int]) -> np.ndarray:
    """The part of `img` around all visible blocks of `rows`, scaled to fit `size` (w, h)."""
    boxes = [b for r in rows for b, p in zip(r["boxes"], r["present"]) if p]
    if not boxes:
        return cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    b = np.array(boxes)
    cx, cy = (b[:, 0].min() + b[:, 2].max()) / 2, (b[:, 1].min() + b[:, 3].max()) / 2
    half_w = max((b[:, 2].max() - b[:, 0].min()) / 2 + 25, 60)
    half_h = max(half_w * size[1] / size[0], (b[:, 3].max() - b[:, 1].min()) / 2 + 25)
    half_w = half_h * size[0] / size[1]
    x0, x1 = int(max(0, cx - half_w)), int(min(img.shape[1], cx + half_w))
    y0, y1 = int(max(0, cy - half_h)), int(min(img.shape[0], cy + half_h))
    crop = img[y0:y1, x0:x1]
    scale = min(size[0] / crop.shape[1], size[1] / crop.shape[0])
    crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
    out = np.zeros((size[1], size[0], 3), np.uint8)
    out[: crop.shape[0], : crop.shape[1]] = crop
    return out


def write_contact_sheet(tiles: Sequence[Sequence[Mapping[str, Any]]], out_path: os.PathLike | str) -> None:
    """reports/renders.png: per background one row: the clean sample and a noisy variant,
    annotated (boxes, classes, visible fractions, target), then both unannotated and zoomed
    onto the blocks (to judge how they sit on the photo)."""
    from core.files import write_bytes

    rows = []
    w, h = OUTPUT_SIZE
    for group in tiles:
        group = list(group)[:2]
        # the renders' own encoded images: imdecode's None (undecodable bytes) cannot occur
        raw = [cast(np.ndarray, cv2.imdecode(np.frombuffer(r["image"], np.uint8), cv2.IMREAD_COLOR)) for r in group]
        imgs = [draw_annotations(img, r) for img, r in zip(raw, group)]
        while len(imgs) < 2:
            imgs.append(np.zeros((h, w, 3), np.uint8))
        zooms = [_zoom(img, group, (w // 2, h)) for img in raw]
        while len(zooms) < 2:
            zooms.append(np.zeros((h, w // 2, 3), np.uint8))
        rows.append(np.hstack(imgs + zooms))
    if not rows:
        raise ValueError("contact sheet: nothing to draw (no samples)")
    ok, png = cv2.imencode(".png", np.vstack(rows))
    write_bytes(out_path, png.tobytes())
