"""Stage `shards`: join renders, IK labels and samples into train/val Parquet shards + a manifest.

    python -m pipeline.shards

Reads data/etr/{samples,layouts}.parquet, data/renders/<background>.parquet,
data/calibration/<background>.json (each photo's camera, written into the shard metadata) and
data/ik/grid.parquet (or data/ik/actual.parquet when `ik.target: actual`); writes
data/shards/{train,val}/part-NNNNN.parquet and data/shards/manifest.json.

Joints: `joints` in radians and `joints_norm` scaled to [0, 1] by the min/max of the training
split's labels (the original code's normalisation; the min, max and the limits go into the shard
metadata, see `joint_range`).

Two passes keep memory bounded by one part's images: pass 1 reads every column of the renders
except the images, validates them against the samples, layouts and labels, decides what is
excluded (and why) and where each kept sample goes (split, part, row); pass 2 streams the images
through per-part spool files, then writes each part in its planned row order.
"""
from __future__ import annotations

import dataclasses

import hashlib
import io
import json
import math
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.ipc as ipc
import pyarrow.parquet as pq
from tqdm import tqdm

from pipeline import blocks, nico_arm
from pipeline.noise import NoiseRanges
from pipeline.common import stage_main, InputError, remove_stale_temps, temp_dir_for, Stopwatch, file_sha256, get_logger, rng_for, write_json
from pipeline.params.reader import ParamsError
from pipeline.params import backgrounds as backgrounds_params, render as render_params, ik as ik_params, shards as shards_params, load_params

STAGE = "shards"
SPLITS = ("train", "val")
METADATA_KEY = b"nico_shards"
FORMAT_VERSION = 2  # 2: joints_norm by the training split's min/max; cameras in the metadata
JOINT_NORMALISATION = "train_minmax"
# The params sections that determine a shard's content (everything upstream of training).
# The params this stage reads (also its DVC params): their hash goes into the shard metadata.
# Upstream params reach the shards through the upstream outputs, which DVC tracks as deps.
HASHED_PARAMS = ("seed", "subset", "backgrounds.ids", "ik.target", "render.noise", "shards")
RENDER_COLUMNS = ("sample_id", "image", "boxes", "classes", "block_ids", "visible", "target_block_id")
_ETR_SHAPE = {"cube": "cube", "prism": "prism", "pyramid": "prism"}  # layouts may use either name

LIST_F32 = pa.list_(pa.float32())
BOX = pa.list_(pa.float32(), 4)
SCHEMA = pa.schema(
    [
        ("sample_id", pa.string()),
        ("layout_id", pa.int32()),
        ("background_id", pa.string()),
        ("variant", pa.int8()),
        ("sentence", pa.string()),
        ("image", pa.binary()),
        ("boxes", pa.list_(BOX)),          # null entry = block not visible (no invented box)
        ("classes", pa.list_(pa.string())),
        ("block_ids", pa.list_(pa.int32())),
        ("visible", LIST_F32),
        ("present", pa.list_(pa.bool_())),  # normalised visibility flag, whatever the renderer wrote
        ("target_block_id", pa.int32()),
        ("target_class", pa.string()),
        ("target_box", BOX),
        ("target_cell", pa.list_(pa.int32(), 3)),  # (x, y, z) of the target block in its layout
        ("joints", pa.list_(pa.float32(), 6)),     # radians, pipeline.nico_arm.JOINT_NAMES order
        ("joints_norm", pa.list_(pa.float32(), 6)),  # [0, 1] by the training split's min/max (joint_range)
    ]
)


@dataclass(frozen=True)
class ShardParams:
    rows_per_file: int
    row_group_size: int
    shuffle: bool
    min_target_visible: float
    compression: str

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> "ShardParams":
        """The `shards` section of params.yaml, checked."""
        sec = params["shards"]
        p = cls(rows_per_file=int(sec["rows_per_file"]), row_group_size=int(sec["row_group_size"]),
                shuffle=bool(sec["shuffle"]), min_target_visible=float(sec["min_target_visible"]),
                compression=str(sec["compression"]))
        if p.row_group_size > p.rows_per_file:
            raise ParamsError("shards.row_group_size", f"{p.row_group_size}: expected <= shards.rows_per_file "
                              f"({p.rows_per_file})")
        return p


def params_hash(params: Mapping[str, Any]) -> str:
    """SHA-256 (hex, first 16) of the params this stage reads, canonical JSON."""
    sub = {}
    for key in HASHED_PARAMS:
        node: Any = params
        for part in key.split("."):
            node = node.get(part) if isinstance(node, Mapping) else None
        sub[key] = node
    text = json.dumps(sub, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- inputs


def _read_parquet(path: Path, columns: Iterable[str] | None = None) -> pd.DataFrame:
    if not path.exists():
        raise InputError(path, "file", "missing (has its stage run?)")
    try:
        table = pq.read_table(path, columns=list(columns) if columns is not None else None)
    except (pa.ArrowInvalid, pa.ArrowKeyError, KeyError, OSError) as e:
        raise InputError(path, "file", f"cannot read as Parquet: {e}") from e
    return table.to_pandas()


def _require_columns(df: pd.DataFrame, path: Path, cols: Iterable[str]) -> None:
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise InputError(path, "columns", f"missing {missing}; has {list(df.columns)}")


def load_samples(path: Path) -> pd.DataFrame:
    """samples.parquet, checked: unique ids, known splits, non-empty sentences."""
    df = _read_parquet(path)
    _require_columns(df, path, ("sample_id", "layout_id", "background_id", "variant", "split",
                                "target_block_id", "sentence"))
    dup = df["sample_id"][df["sample_id"].duplicated()]
    if len(dup):
        raise InputError(path, f"sample_id {dup.iloc[0]!r}", "duplicated")
    bad = df[~df["split"].isin(SPLITS)]
    if len(bad):
        raise InputError(path, f"sample {bad['sample_id'].iloc[0]!r}", f"split {bad['split'].iloc[0]!r} not in {SPLITS}")
    empty = df[df["sentence"].fillna("").str.strip() == ""]
    if len(empty):
        raise InputError(path, f"sample {empty['sample_id'].iloc[0]!r}", "empty sentence")
    return df.reset_index(drop=True)


def load_layout_blocks(path: Path) -> dict[int, dict[int, tuple[str, tuple[int, int, int]]]]:
    """layouts.parquet as {layout_id: {block_id: (class name, (x, y, z))}}."""
    df = _read_parquet(path)
    _require_columns(df, path, ("layout_id", "block_id", "shape", "color", "x", "y", "z"))
    out: dict[int, dict[int, tuple[str, tuple[int, int, int]]]] = {}
    for r in df.itertuples(index=False):
        where = f"layout {r.layout_id} block {r.block_id}"
        if r.shape not in _ETR_SHAPE:
            raise InputError(path, where, f"unknown shape {r.shape!r}")
        try:
            cls = blocks.class_name(_ETR_SHAPE[r.shape], r.color)
        except ValueError as e:
            raise InputError(path, where, str(e)) from e
        lay = out.setdefault(int(r.layout_id), {})
        if int(r.block_id) in lay:
            raise InputError(path, where, "duplicated")
        lay[int(r.block_id)] = (cls, (int(r.x), int(r.y), int(r.z)))
    return out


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
    if np.abs((q - lo) / (hi - lo) - qn).max() > 1e-4:
        raise InputError(path, where, "q_norm does not equal (q - lower) / (upper - lower)")


def load_grid_labels(path: Path) -> dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, float, bool]]:
    """grid.parquet at the final step as {(x, y, z): (q, q_norm, error_m, reachable)}."""
    df = _read_parquet(path)
    _require_columns(df, path, ("x", "y", "z", "step", "q", "q_norm", "error_m", "reachable"))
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


def load_actual_labels(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, float, bool]]:
    """actual.parquet at the final step as {sample_id: (q, q_norm, error_m, reachable)}."""
    df = _read_parquet(path)
    _require_columns(df, path, ("sample_id", "step", "q", "q_norm", "error_m", "reachable"))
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
        raise InputError(summary_path, "actual.noise", f"no record of the noise the per-sample labels "
                         f"were solved for ({e}); rerun `dvc repro -f ik`") from e
    wanted = dataclasses.asdict(NoiseRanges.from_params(render_noise))
    if {k: float(v) for k, v in solved.items()} != wanted:
        raise InputError(summary_path, "actual.noise", f"labels were solved for noise {solved} but "
                         f"render.noise is {wanted}: run `dvc repro -f ik`")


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
    return dict(boxes=out_boxes, classes=list(classes), block_ids=[int(b) for b in block_ids],
                visible=[float(v) for v in visible], present=out_present,
                target_block_id=int(row["target_block_id"]))


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG's header (PIL reads the header only)."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        if im.format != "JPEG":
            raise ValueError(f"not a JPEG but {im.format}")
        return im.size


# ----------------------------------------------------------------------------- planning


@dataclass
class Plan:
    meta: pd.DataFrame          # kept samples: every output column except image, + split/part/pos
    excluded: list[dict[str, str]]
    image_size: tuple[int, int]
    render_files: list[Path]
    joint_min: np.ndarray | None = None  # set by normalise_plan: the training split's min/max
    joint_max: np.ndarray | None = None
    cameras: dict[str, Any] = dataclasses.field(default_factory=dict)


def normalise_plan(plan: Plan, calib_dir: Path) -> None:
    """The training split's joint min/max into the plan and every row's joints_norm; the cameras
    of the backgrounds in use."""
    plan.joint_min, plan.joint_max = joint_range(plan.meta)
    normalise_joints(plan.meta, plan.joint_min, plan.joint_max)
    bgs = list(dict.fromkeys(plan.meta["background_id"]))
    plan.cameras = read_cameras(calib_dir, bgs, plan.image_size)


def render_path(renders_dir: Path, background_id: str) -> Path:
    return renders_dir / f"{background_id}.parquet"


def plan_shards(samples: pd.DataFrame, layouts: Mapping[int, Mapping[int, tuple[str, tuple[int, int, int]]]],
                renders_dir: Path, background_ids: Iterable[str],
                labels: Mapping[Any, tuple[np.ndarray, np.ndarray, float, bool]], label_key: str,
                labels_path: Path, sp: ShardParams, seed: int) -> Plan:
    """Validate renders against samples, layouts and labels; decide exclusions and row placement.

    `label_key` is 'cell' (labels keyed by the target's (x, y, z)) or 'sample' (by sample id).
    """
    log = get_logger(STAGE)
    by_id = samples.set_index("sample_id")
    used_bgs = list(dict.fromkeys(samples["background_id"]))
    unknown_bgs = sorted(set(used_bgs) - set(background_ids))
    if unknown_bgs:
        raise InputError("data/etr/samples.parquet", "background_id", f"{unknown_bgs} not in params backgrounds.ids")
    rows: list[dict[str, Any]] = []
    excluded: list[dict[str, str]] = []
    seen: set[str] = set()
    files = []
    meta_cols = [c for c in RENDER_COLUMNS if c != "image"]
    image_size: tuple[int, int] | None = None
    for bg in tqdm(used_bgs, desc="shards: read renders", unit="bg"):
        path = render_path(renders_dir, bg)
        schema_names = _schema_names(path)
        missing = [c for c in RENDER_COLUMNS if c not in schema_names]
        if missing:
            raise InputError(path, "columns", f"missing {missing}; has {schema_names}")
        cols = meta_cols + (["present"] if "present" in schema_names else [])
        df = _read_parquet(path, cols)
        files.append(path)
        if image_size is None and len(df):
            image_size = probe_image_size(path)
            log.info("image size %d x %d (from the first image of %s)", *image_size, path)
        for rec in df.to_dict("records"):
            sid = rec["sample_id"]
            if sid in seen:
                raise InputError(path, f"sample {sid!r}", "rendered twice")
            seen.add(sid)
            if sid not in by_id.index:
                raise InputError(path, f"sample {sid!r}", "not in data/etr/samples.parquet (stale renders?)")
            s = by_id.loc[sid]
            if s["background_id"] != bg:
                raise InputError(path, f"sample {sid!r}", f"belongs to background {s['background_id']!r}")
            r = normalise_render_row(path, rec, image_size)
            if r["target_block_id"] != int(s["target_block_id"]):
                raise InputError(path, f"sample {sid!r}", f"target_block_id {r['target_block_id']} != samples' {s['target_block_id']}")
            lay = layouts.get(int(s["layout_id"]))
            if lay is None:
                raise InputError("data/etr/layouts.parquet", f"layout {s['layout_id']}", f"missing (sample {sid!r})")
            if sorted(r["block_ids"]) != sorted(lay):
                raise InputError(path, f"sample {sid!r}", f"block_ids {r['block_ids']} != layout {s['layout_id']}'s {sorted(lay)}")
            for b, c in zip(r["block_ids"], r["classes"]):
                if lay[b][0] != c:
                    raise InputError(path, f"sample {sid!r} block {b}", f"class {c!r} != layout's {lay[b][0]!r}")
            tk = r["block_ids"].index(r["target_block_id"]) if r["target_block_id"] in r["block_ids"] else -1
            if tk < 0:
                raise InputError(path, f"sample {sid!r}", f"target block {r['target_block_id']} not among block_ids")
            tclass, tcell = lay[r["target_block_id"]]
            reason = None
            if not r["present"][tk]:
                reason = f"target block {r['target_block_id']} not visible (fully occluded or outside the image)"
            elif r["visible"][tk] < sp.min_target_visible:
                reason = (f"target block {r['target_block_id']} visible fraction {r['visible'][tk]:.3f} "
                          f"< shards.min_target_visible {sp.min_target_visible}")
            else:
                key = tcell if label_key == "cell" else sid
                lab = labels.get(key)
                if lab is None:
                    raise InputError(labels_path, f"{label_key} {key}", f"no final-step label (sample {sid!r})")
                q, qn, err, ok = lab
                if not ok:
                    what = f"target cell {tcell}" if label_key == "cell" else "target pose"
                    reason = f"{what} unreachable (IK error {err * 1000:.1f} mm)"
            if reason is not None:
                excluded.append({"sample_id": sid, "reason": reason})
                continue
            rows.append(dict(
                sample_id=sid, layout_id=int(s["layout_id"]), background_id=bg, variant=int(s["variant"]),
                sentence=str(s["sentence"]), **{k: r[k] for k in ("boxes", "classes", "block_ids", "visible", "present")},
                target_block_id=r["target_block_id"], target_class=tclass, target_box=r["boxes"][tk],
                target_cell=list(tcell), joints=q.tolist(), joints_norm=qn.tolist(), split=s["split"],
            ))
    not_rendered = [sid for sid in samples["sample_id"] if sid not in seen]
    if not_rendered:
        bg = by_id.loc[not_rendered[0], "background_id"]
        raise InputError(render_path(renders_dir, bg), f"sample {not_rendered[0]!r}",
                         f"not rendered ({len(not_rendered)} samples missing in all)")
    meta = pd.DataFrame(rows, columns=[f.name for f in SCHEMA if f.name != "image"] + ["split"])
    # Canonical order within each split (samples.parquet order), then optionally a seeded permutation.
    order = {sid: i for i, sid in enumerate(samples["sample_id"])}
    meta["canon"] = meta["sample_id"].map(order)
    parts = []
    for split in SPLITS:
        m = meta[meta["split"] == split].sort_values("canon").reset_index(drop=True)
        if sp.shuffle and len(m):
            m = m.iloc[rng_for(seed, STAGE, "order", split).permutation(len(m))].reset_index(drop=True)
        m["part"] = np.arange(len(m)) // sp.rows_per_file
        m["pos"] = np.arange(len(m)) % sp.rows_per_file
        parts.append(m)
    meta = pd.concat(parts, ignore_index=True).drop(columns="canon")
    log.info("planned %d samples (%s), excluded %d", len(meta),
             ", ".join(f"{s} {int((meta['split'] == s).sum())}" for s in SPLITS), len(excluded))
    if image_size is None:
        raise InputError(renders_dir, "renders", "no rendered samples at all")
    return Plan(meta=meta, excluded=excluded, image_size=image_size, render_files=files)


def probe_image_size(path: Path) -> tuple[int, int]:
    """(width, height) of the first image of a render file; pass 2 checks every other against it."""
    batch = next(pq.ParquetFile(path).iter_batches(batch_size=1, columns=["sample_id", "image"]))
    sid, data = batch.column(0)[0].as_py(), batch.column(1)[0].as_py()
    try:
        return jpeg_size(data)
    except Exception as e:  # PIL raises several types on garbage
        raise InputError(path, f"sample {sid!r} image", f"not a readable JPEG: {e}") from e


def _schema_names(path: Path) -> list[str]:
    if not path.exists():
        raise InputError(path, "file", "missing (has the render stage run for this background?)")
    try:
        return pq.read_schema(path).names
    except (pa.ArrowInvalid, OSError) as e:
        raise InputError(path, "file", f"cannot read as Parquet: {e}") from e


# ----------------------------------------------------------------------------- writing


def joint_range(meta: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) per joint, radians, over the training split's labels: the normalisation of
    `joints_norm` (a joint that never moves in the training split keeps a 1 rad range)."""
    train = meta[meta["split"] == "train"]
    if not len(train):
        raise InputError("data/shards", "train split", "no training samples: the joints' min/max "
                         "normalisation needs at least one (raise subset?)")
    q = np.stack(train["joints"].map(np.asarray)).astype(np.float64)
    lo, hi = q.min(0), q.max(0)
    flat = hi - lo < 1e-6
    hi[flat] = lo[flat] + 1.0
    return lo, hi


def normalise_joints(meta: pd.DataFrame, lo: np.ndarray, hi: np.ndarray) -> None:
    """Replace `joints_norm` by (joints - lo) / (hi - lo), in place (validation rows may fall
    slightly outside [0, 1] where they reach beyond the training labels)."""
    q = np.stack(meta["joints"].map(np.asarray)).astype(np.float64)
    meta["joints_norm"] = list(((q - lo) / (hi - lo)).astype(np.float32).tolist())


def read_cameras(calib_dir: Path, background_ids: Iterable[str], image_size: tuple[int, int]) -> dict[str, Any]:
    """Each background's camera for the stored image size: {id: {K, R, t}} (K scaled from the
    calibrated photo to `image_size` as the renderer scales it; R, t: board -> OpenCV camera)."""
    import cv2

    from pipeline.ar_render import scale_intrinsics

    out = {}
    for bg in background_ids:
        path = calib_dir / f"{bg}.json"
        try:
            c = json.loads(path.read_text())
            K = np.asarray(c["K"], float).reshape(3, 3)
            rvec = np.asarray(c["rvec"], float).reshape(3)
            tvec = np.asarray(c["tvec"], float).reshape(3)
            src = tuple(int(v) for v in c["image_size"])
        except FileNotFoundError as e:
            raise InputError(path, "file", "missing (has calibrate run for this background?)") from e
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise InputError(path, "K/rvec/tvec/image_size", f"cannot read: {e}") from e
        if not (np.isfinite(K).all() and np.isfinite(rvec).all() and np.isfinite(tvec).all()):
            raise InputError(path, "K/rvec/tvec", "not finite")
        R = cv2.Rodrigues(rvec.reshape(3, 1))[0]
        out[bg] = {"K": scale_intrinsics(K, src, image_size).tolist(), "R": R.tolist(), "t": tvec.tolist()}
    return out


def shard_metadata(image_size: tuple[int, int], phash: str, split: str, joint_min: Iterable[float],
                   joint_max: Iterable[float], cameras: Mapping[str, Any]) -> dict[str, Any]:
    """What every shard's schema metadata says about its contents."""
    return {
        "format_version": FORMAT_VERSION,
        "split": split,
        "class_names": list(blocks.CLASS_NAMES),
        "joint_names": list(nico_arm.JOINT_NAMES),
        "joint_lower": list(nico_arm.JOINT_LOWER),
        "joint_upper": list(nico_arm.JOINT_UPPER),
        "joint_normalisation": JOINT_NORMALISATION,
        "joint_min": [float(v) for v in joint_min],
        "joint_max": [float(v) for v in joint_max],
        "cameras": dict(cameras),
        "image_size": list(image_size),
        "params_hash": phash,
    }


def _part_table(meta_part: pd.DataFrame, images: list[bytes], md: dict[str, Any]) -> pa.Table:
    cols = {f.name: (images if f.name == "image" else meta_part[f.name].tolist()) for f in SCHEMA}
    table = pa.Table.from_pydict(cols, schema=SCHEMA)
    return table.replace_schema_metadata({METADATA_KEY: json.dumps(md).encode()})


def write_shards(plan: Plan, out_dir: Path, sp: ShardParams, phash: str) -> tuple[dict[str, list[dict[str, Any]]], Path]:
    """Stream the images into their parts and write data/shards/{split}/part-NNNNN.parquet.

    Writes into a temporary folder beside `out_dir` and swaps it in at the end, so an interrupted
    run leaves the previous shards (or none) and never a mix. Returns the files per split and the
    finished temporary folder, which the caller completes (manifest) and swaps in (_swap_in).
    """
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    # the folder goes where atomic writes put their temporary files (.dvc/tmp/atomic, named with
    # this process's id): one left by a killed run is removed here, by the next run
    tmp_root = temp_dir_for(out_dir)
    remove_stale_temps(tmp_root)
    remove_stale_temps(out_dir.parent, names=[out_dir.name], legacy=True)  # before the process id
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.{os.getpid()}.", suffix=".tmp", dir=tmp_root))
    try:
        spool_dir = tmp / ".spool"
        spool_dir.mkdir()
        target = {sid: (sp_, int(pt), int(ps)) for sid, sp_, pt, ps in
                  plan.meta[["sample_id", "split", "part", "pos"]].itertuples(index=False)}
        spool_schema = pa.schema([("pos", pa.int32()), ("image", pa.binary())])
        writers: dict[tuple[str, int], ipc.RecordBatchFileWriter] = {}
        W, H = plan.image_size
        n_images = 0
        for path in tqdm(plan.render_files, desc="shards: stream images", unit="bg"):
            pf = pq.ParquetFile(path)
            for batch in pf.iter_batches(batch_size=64, columns=["sample_id", "image"]):
                sids = batch.column(0).to_pylist()
                imgs = batch.column(1)
                groups: dict[tuple[str, int], tuple[list[int], list[int]]] = {}
                for i, sid in enumerate(sids):
                    t = target.get(sid)
                    if t is None:  # excluded (listed in the manifest)
                        continue
                    g = groups.setdefault((t[0], t[1]), ([], []))
                    g[0].append(i)
                    g[1].append(t[2])
                for key, (idx, pos) in groups.items():
                    sel = imgs.take(pa.array(idx, pa.int32()))
                    for j, data in zip(idx, sel.to_pylist()):
                        try:
                            size = jpeg_size(data)
                        except Exception as e:  # PIL raises several types on garbage
                            raise InputError(path, f"sample {sids[j]!r} image", f"not a readable JPEG: {e}") from e
                        if size != (W, H):
                            raise InputError(path, f"sample {sids[j]!r} image", f"size {size} != {(W, H)}")
                    if key not in writers:
                        writers[key] = ipc.new_file(spool_dir / f"{key[0]}-{key[1]:05d}.arrow", spool_schema)
                    writers[key].write_batch(pa.record_batch([pa.array(pos, pa.int32()), sel], schema=spool_schema))
                    n_images += len(idx)
        for w in writers.values():
            w.close()
        if n_images != len(plan.meta):
            raise InputError(plan.render_files[0].parent, "images", f"streamed {n_images} images for {len(plan.meta)} planned samples")
        files: dict[str, list[dict[str, Any]]] = {s: [] for s in SPLITS}
        compression = {f.name: ("NONE" if f.name == "image" else sp.compression) for f in SCHEMA}
        for split in SPLITS:
            (tmp / split).mkdir()
            m = plan.meta[plan.meta["split"] == split]
            if plan.joint_min is None or plan.joint_max is None:
                raise RuntimeError("write_shards needs a normalised plan (normalise_plan)")
            md = shard_metadata(plan.image_size, phash, split, plan.joint_min, plan.joint_max, plan.cameras)
            for part, mp in tqdm(m.groupby("part", sort=True), desc=f"shards: write {split}", unit="file"):
                mp = mp.sort_values("pos")
                with pa.memory_map(str(spool_dir / f"{split}-{part:05d}.arrow")) as src:
                    sp_table = ipc.open_file(src).read_all()
                pos = sp_table.column("pos").to_numpy()
                if sorted(pos.tolist()) != mp["pos"].tolist():
                    raise RuntimeError(f"spool of {split} part {part} holds rows {sorted(pos.tolist())[:5]}...")
                images = sp_table.column("image").take(pa.array(np.argsort(pos, kind="stable"))).to_pylist()
                table = _part_table(mp, images, md)
                name = f"part-{part:05d}.parquet"
                dest = tmp / split / name
                pq.write_table(table, dest, row_group_size=sp.row_group_size, compression=compression,
                               use_dictionary=[f.name for f in SCHEMA if f.name in ("background_id", "target_class")],
                               write_page_checksum=True)
                files[split].append({"name": name, "rows": table.num_rows, "bytes": dest.stat().st_size,
                                     "sha256": file_sha256(dest)})
                del images, table, sp_table
        shutil.rmtree(spool_dir)
        return files, tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _swap_in(tmp: Path, out_dir: Path) -> None:
    trash = None
    if out_dir.exists():
        trash = tmp.with_name(f".{out_dir.name}.{os.getpid()}.old_swap.tmp")  # a stale one: remove_stale_temps
        os.replace(out_dir, trash)
    os.replace(tmp, out_dir)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)


def build_manifest(plan: Plan, files: Mapping[str, list[dict[str, Any]]], phash: str, sp: ShardParams,
                   label_source: str) -> dict[str, Any]:
    """manifest.json: counts per split, per target class (and all visible instances), per target
    cell (x, y), per variant; every excluded sample with its reason; the files."""
    m = plan.meta
    man: dict[str, Any] = {"splits": {s: int((m["split"] == s).sum()) for s in SPLITS}}
    man["per_class"] = {s: {c: int(n) for c, n in m[m["split"] == s]["target_class"].value_counts().sort_index().items()}
                        for s in SPLITS}
    inst: dict[str, dict[str, int]] = {s: {} for s in SPLITS}
    for split, classes, present in m[["split", "classes", "present"]].itertuples(index=False):
        for c, p in zip(classes, present):
            if p:
                inst[split][c] = inst[split].get(c, 0) + 1
    man["per_class_instances"] = {s: dict(sorted(d.items())) for s, d in inst.items()}
    cells = m["target_cell"].map(lambda c: f"{c[0]},{c[1]}")
    man["per_cell"] = {s: {k: int(n) for k, n in sorted(cells[m["split"] == s].value_counts().items())} for s in SPLITS}
    man["per_variant"] = {s: {str(k): int(n) for k, n in sorted(m[m["split"] == s]["variant"].value_counts().items())}
                          for s in SPLITS}
    man["excluded"] = list(plan.excluded)
    man["files"] = {s: list(v) for s, v in files.items()}
    man["class_names"] = list(blocks.CLASS_NAMES)
    man["image_size"] = list(plan.image_size)
    man["labels"] = label_source
    if plan.joint_min is not None and plan.joint_max is not None:
        man["joints"] = {"normalisation": JOINT_NORMALISATION, "names": list(nico_arm.JOINT_NAMES),
                         "min": [float(v) for v in plan.joint_min], "max": [float(v) for v in plan.joint_max]}
    man["params_hash"] = phash
    man["rows_per_file"], man["row_group_size"] = sp.rows_per_file, sp.row_group_size
    return man


# ----------------------------------------------------------------------------- stage


def run(params: Mapping[str, Any], etr_dir: Path = Path("data/etr"), renders_dir: Path = Path("data/renders"),
        ik_dir: Path = Path("data/ik"), out_dir: Path = Path("data/shards"),
        calib_dir: Path = Path("data/calibration")) -> dict[str, Any]:
    """The whole stage on explicit folders; returns the manifest."""
    log = get_logger(STAGE)
    clock = Stopwatch()
    sp = ShardParams.from_params(params)
    seed = int(params["seed"])
    bg_ids = list(params["backgrounds"]["ids"])
    target_mode = params["ik"]["target"]
    samples = load_samples(etr_dir / "samples.parquet")
    layouts = load_layout_blocks(etr_dir / "layouts.parquet")
    if target_mode == "grid":
        labels_path = ik_dir / "grid.parquet"
        labels: Mapping[Any, Any] = load_grid_labels(labels_path)
        key = "cell"
    elif target_mode == "actual":
        labels_path = ik_dir / "actual.parquet"
        check_actual_noise(ik_dir / "summary.json", params["render"]["noise"])
        labels = load_actual_labels(labels_path)
        key = "sample"
    else:
        raise InputError("params.yaml", "ik.target", f"{target_mode!r} is neither 'grid' nor 'actual'")
    log.info("read %d samples, %d layouts, %d labels from %s (ik.target %s)",
             len(samples), len(layouts), len(labels), labels_path, target_mode)
    plan = plan_shards(samples, layouts, renders_dir, bg_ids, labels, key, labels_path, sp, seed)
    normalise_plan(plan, calib_dir)
    log.info("joints normalised by the training split's min/max (rad): min %s, max %s; cameras of %d "
             "backgrounds from %s", np.round(plan.joint_min, 4).tolist(), np.round(plan.joint_max, 4).tolist(),
             len(plan.cameras), calib_dir)
    phash = params_hash(params)
    files, tmp = write_shards(plan, out_dir, sp, phash)
    try:
        man = build_manifest(plan, files, phash, sp, f"{labels_path} (ik.target {target_mode})")
        write_json(tmp / "manifest.json", man)
        _swap_in(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    size = sum(f["bytes"] for v in files.values() for f in v)
    log.info("wrote %s: %s, %d files, %.1f MB (%.1f MB per 1,000 samples)", out_dir,
             ", ".join(f"{s} {man['splits'][s]}" for s in SPLITS), sum(len(v) for v in files.values()),
             size / 1e6, size / 1e3 / max(1, len(plan.meta)))
    reasons: dict[str, int] = {}
    for e in plan.excluded:
        kind = re.sub(r"\(?-?[\d.]+(, -?[\d.]+)*\)?", "#", e["reason"])
        reasons[kind] = reasons.get(kind, 0) + 1
    log.info("skipped %d samples (listed in manifest.excluded)%s", len(plan.excluded),
             "".join(f"; {n}x {r}" for r, n in sorted(reasons.items())))
    log.info("done in %.1f s", clock.seconds)
    return man


def main() -> None:
    run(load_params(backgrounds_params.SECTION, render_params.SECTION, ik_params.SECTION, shards_params.SECTION))


if __name__ == "__main__":
    stage_main("shards", main)
