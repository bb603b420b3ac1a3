"""The shards stage's inputs read and checked: samples, layouts, IK labels and the rows of the renders."""

from __future__ import annotations

import dataclasses
import io
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from core import blocks, joints, nico_arm
from core.errors import InputError
from core.noise import NoiseRanges
from core.tables import read_layouts, read_samples, read_table, require_columns


def load_samples(path: Path) -> pd.DataFrame:
    """samples.parquet, checked (core.tables.read_samples)."""
    return read_samples(path)


def load_layout_blocks(path: Path) -> dict[int, dict[int, tuple[str, tuple[int, int, int]]]]:
    """layouts.parquet as {layout_id: {block_id: (class name, (x, y, z))}} (core.tables.read_layouts)."""
    return {lid: {b.block_id: (b.class_name, b.cell) for b in blocks} for lid, blocks in read_layouts(path).items()}


def final_step(steps: pd.Series, path: Path) -> Any:
    """The grasp sequence's last step (D): 'D' when steps are letters, else the largest number."""
    values = steps.dropna().unique()
    if len(values) == 0:
        raise InputError(path, "step", "no steps")
    if all(isinstance(v, str) for v in values):
        if "D" not in values:
            raise InputError(path, "step", f"letter steps without the final 'D': {sorted(values)}")
        return "D"
    return max(values)


def _check_joint_row(path: Path, where: str, q: np.ndarray, qn: np.ndarray) -> None:
    lo, hi = np.asarray(nico_arm.JOINT_LOWER), np.asarray(nico_arm.JOINT_UPPER)
    if q.shape != (6,) or qn.shape != (6,) or not (np.isfinite(q).all() and np.isfinite(qn).all()):
        raise InputError(path, where, f"q and q_norm must be 6 finite numbers, got {q!r}, {qn!r}")
    if (q < lo - 1e-6).any() or (q > hi + 1e-6).any():
        raise InputError(path, where, f"q {np.round(q, 4).tolist()} outside the joint limits")
    if np.abs(joints.normalise(q, lo, hi) - qn).max() > 1e-4:
        raise InputError(path, where, "q_norm does not equal (q - lower) / (upper - lower)")


def load_grid_labels(path: Path) -> dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, float, bool]]:
    """grid.parquet at the final step as {(x, y, z): (q, q_norm, error_m, reachable)}."""
    df = read_table(path)
    require_columns(df, path, ("x", "y", "z", "step", "q", "q_norm", "error_m", "reachable"))
    df = df[df["step"] == final_step(df["step"], path)]
    out = {}
    for r in df.itertuples(index=False):
        key = (int(r.x), int(r.y), int(r.z))
        where = f"cell {key} final step"
        if key in out:
            raise InputError(path, where, "duplicated")
        q, qn = np.asarray(r.q, float), np.asarray(r.q_norm, float)
        _check_joint_row(path, where, q, qn)
        out[key] = (q, qn, float(r.error_m), bool(r.reachable))
    return out


def cell_joints(path: Path, squares: int, levels: int, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The IK table's final-step joints per grid cell (x, y, z order), normalised as the shards'
    (float32, cells x joints)."""
    labels = load_grid_labels(path)
    cells = [(x, y, z) for x in range(squares) for y in range(squares) for z in range(levels)]
    missing = [c for c in cells if c not in labels]
    if missing:
        raise InputError(path, f"cell {missing[0]}", f"missing ({len(missing)} of {len(cells)} cells)")
    q = np.stack([labels[c][0] for c in cells])
    return joints.normalise(q, lower, upper).astype(np.float32)


def load_actual_labels(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, float, bool]]:
    """actual.parquet at the final step as {sample_id: (q, q_norm, error_m, reachable)}."""
    df = read_table(path)
    require_columns(df, path, ("sample_id", "step", "q", "q_norm", "error_m", "reachable"))
    df = df[df["step"] == final_step(df["step"], path)]
    out = {}
    for r in df.itertuples(index=False):
        where = f"sample {r.sample_id!r} final step"
        if r.sample_id in out:
            raise InputError(path, where, "duplicated")
        q, qn = np.asarray(r.q, float), np.asarray(r.q_norm, float)
        _check_joint_row(path, where, q, qn)
        out[r.sample_id] = (q, qn, float(r.error_m), bool(r.reachable))
    return out


def check_actual_noise(summary_path: Path, render_noise: Mapping[str, Any]) -> None:
    """Per-sample labels must have been solved for the noise the renders were drawn with: `ik`
    does not declare render.noise (so that grid mode ignores it), so a noise change in actual
    mode must be caught here instead of passing stale labels on."""
    try:
        solved = json.loads(summary_path.read_text())["actual"]["noise"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(
            summary_path,
            "actual.noise",
            f"no record of the noise the per-sample labels were solved for ({e}); rerun `dvc repro -f ik`",
        ) from e
    wanted = dataclasses.asdict(NoiseRanges.from_params(render_noise))
    if {k: float(v) for k, v in solved.items()} != wanted:
        raise InputError(
            summary_path,
            "actual.noise",
            f"labels were solved for noise {solved} but render.noise is {wanted}: run `dvc repro -f ik`",
        )


def _as_list(v: Any) -> list | None:
    if v is None:
        return None
    if isinstance(v, float) and math.isnan(v):
        return None
    return list(v)


def normalise_render_row(path: Path, row: Mapping[str, Any], image_size: tuple[int, int]) -> dict[str, Any]:
    """One render row's block lists, checked, with hidden blocks as box None / present False.

    The renderer flags a fully occluded or out-of-image block either with a null box or with a
    `present` list (or both, which must agree). A block that has a box but a zero visible
    fraction and no flag is an error: its box would be invented.
    """
    sid = row["sample_id"]
    where = f"sample {sid!r}"
    boxes, classes = _as_list(row["boxes"]), _as_list(row["classes"])
    block_ids, visible = _as_list(row["block_ids"]), _as_list(row["visible"])
    present = _as_list(row.get("present"))
    if boxes is None or classes is None or block_ids is None or visible is None:
        raise InputError(path, where, "boxes, classes, block_ids and visible must be lists")
    n = len(block_ids)
    lengths = {"boxes": len(boxes), "classes": len(classes), "visible": len(visible)}
    if present is not None:
        lengths["present"] = len(present)
    if any(v != n for v in lengths.values()):
        raise InputError(path, where, f"list lengths differ: block_ids {n}, {lengths}")
    W, H = image_size
    out_boxes: list[list[float] | None] = []
    out_present: list[bool] = []
    for k in range(n):
        b = _as_list(boxes[k])
        v = float(visible[k])
        flag = None if present is None else bool(present[k])
        bw = f"{where} block {block_ids[k]}"
        if not (0.0 <= v <= 1.0):
            raise InputError(path, bw, f"visible fraction {v} outside [0, 1]")
        if flag is False or (b is None and flag is None):  # hidden: any box it carries is not its own
            out_boxes.append(None)
            out_present.append(False)
            continue
        if b is None:
            raise InputError(path, bw, "flagged present but has no box")
        if v <= 0.0:
            raise InputError(path, bw, "has a box but visible fraction 0" + ("" if flag else " and no `present` flag"))
        if len(b) != 4 or not np.isfinite(np.asarray(b, float)).all():
            raise InputError(path, bw, f"box {b} is not 4 finite numbers")
        x1, y1, x2, y2 = (float(c) for c in b)
        if not (x1 < x2 and y1 < y2) or x1 < -0.5 or y1 < -0.5 or x2 > W + 0.5 or y2 > H + 0.5:
            raise InputError(path, bw, f"box {[x1, y1, x2, y2]} empty or outside the {W} x {H} image")
        out_boxes.append([x1, y1, x2, y2])
        out_present.append(True)
    bad = [c for c in classes if c not in blocks.CLASS_INDEX]
    if bad:
        raise InputError(path, where, f"unknown class names {bad}")
    return dict(
        boxes=out_boxes,
        classes=list(classes),
        block_ids=[int(b) for b in block_ids],
        visible=[float(v) for v in visible],
        present=out_present,
        target_block_id=int(row["target_block_id"]),
    )


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG's header (PIL reads the header only)."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        if im.format != "JPEG":
            raise ValueError(f"not a JPEG but {im.format}")
        return im.size
