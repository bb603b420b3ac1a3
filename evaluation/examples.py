"""Example pictures: predictions drawn onto validation images."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from core.crop import Crop
from evaluation.inference import Inference
from evaluation.results import Results


def example_rows(count: int, samples: int, rng: np.random.Generator) -> set[int]:
    """The rows (sorted, at most `count` of `samples`) whose images become example pictures."""
    if not count:
        return set()
    return set(np.sort(rng.choice(samples, min(count, samples), replace=False)).tolist())


def example_pictures(
    res: Results,
    inf: Inference,
    meta: pd.DataFrame,
    calib_dir: Path,
    input_size: Sequence[int],
    example_score: float,
    crops: Mapping[str, Crop] | None = None,
    image_size: Sequence[int] | None = None,
) -> list[dict[str, Any]]:
    """The example images with ground truth, detections, the predicted grasp point and the true
    target centre drawn (points projected with the sample's background calibration; for a model
    that sees board crops, `crops` per background and the stored `image_size` they were cut from)."""
    import cv2

    from core.camera import read_calibration
    from model.predict import draw, project_board_points

    out = []
    calibs: dict[str, dict[str, Any] | None] = {}
    for ex in res.examples:
        i = ex["index"]
        row = meta.iloc[i]
        bg = str(row["background_id"])
        if bg not in calibs:
            path = calib_dir / f"{bg}.json"
            calibs[bg] = read_calibration(path) if path.exists() else None
        c = calibs[bg]
        grasp_px = target_px = None
        if c is not None:
            crop = (crops or {}).get(bg)
            if crop is not None and image_size is not None:
                grasp_px = crop.points_to_crop(project_board_points(c, ex["grasp_board"], image_size))
                target_px = crop.points_to_crop(project_board_points(c, ex["target_board"], image_size))
            else:
                grasp_px = project_board_points(c, ex["grasp_board"], input_size)
                target_px = project_board_points(c, ex["target_board"], input_size)
        d = inf.detections[i]
        gt = inf.ground_truth[i]["boxes"]
        # detections are score-sorted: the best ones above the threshold, at most 2 per block + 2
        keep = np.flatnonzero(d["scores"] >= example_score)[: 2 * len(gt) + 2]
        p = res.tables["predictions"].iloc[i]
        # small input sizes are drawn enlarged (to the paper's 990 px width) so that labels stay legible
        img = inf.images[i]
        f = max(1.0, 990.0 / img.shape[1])
        if f > 1:
            img = cv2.resize(img, (round(img.shape[1] * f), round(img.shape[0] * f)), interpolation=cv2.INTER_LINEAR)
        px = lambda v, f=f: None if v is None else (np.asarray(v) + 0.5) * f - 0.5  # cv2.resize's pixel mapping
        img = draw(
            img,
            d["boxes"][keep] * f,
            d["labels"][keep],
            d["scores"][keep],
            res.class_names,
            gt_boxes=gt * f,
            grasp_px=px(grasp_px),
            target_px=px(target_px),
        )
        out.append(
            {
                "image": img,
                "sample_id": str(row["sample_id"]),
                "sentence": str(row["sentence"]),
                "distance_m": float(p["distance_m"]),
                "success": bool(p["success"]),
                "wrong_object": bool(p["wrong_object"]),
                "calibrated": c is not None,
                "detections_shown": int(len(keep)),
            }
        )
    return out
