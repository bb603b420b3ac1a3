"""Pass 1: which samples go where (split, part, row) and which are excluded, and why."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from core.errors import InputError
from core.log import get_logger
from core.renders import COLUMNS as RENDER_COLUMNS
from core.rng import rng_for
from core.shards import SCHEMA
from core.tables import SPLITS, read_table
from datagen.shards.config import STAGE, ShardParams
from datagen.shards.inputs import jpeg_size, normalise_render_row


@dataclass
class Plan:
    meta: pd.DataFrame  # kept samples: every output column except image, + split/part/pos
    excluded: list[dict[str, str]]
    image_size: tuple[int, int]
    render_files: list[Path]
    joint_min: np.ndarray | None = None  # set by normalise_plan: the training split's min/max
    joint_max: np.ndarray | None = None
    cameras: dict[str, Any] = dataclasses.field(default_factory=dict)


def render_path(renders_dir: Path, background_id: str) -> Path:
    return renders_dir / f"{background_id}.parquet"


def plan_shards(
    samples: pd.DataFrame,
    layouts: Mapping[int, Mapping[int, tuple[str, tuple[int, int, int]]]],
    renders_dir: Path,
    background_ids: Iterable[str],
    labels: Mapping[Any, tuple[np.ndarray, np.ndarray, float, bool]],
    label_key: str,
    labels_path: Path,
    sp: ShardParams,
    seed: int,
) -> Plan:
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
        df = read_table(path, cols)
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
            assert image_size is not None  # probed above: df has this row
            r = normalise_render_row(path, rec, image_size)
            if r["target_block_id"] != int(s["target_block_id"]):
                raise InputError(
                    path,
                    f"sample {sid!r}",
                    f"target_block_id {r['target_block_id']} != samples' {s['target_block_id']}",
                )
            lay = layouts.get(int(s["layout_id"]))
            if lay is None:
                raise InputError("data/etr/layouts.parquet", f"layout {s['layout_id']}", f"missing (sample {sid!r})")
            if sorted(r["block_ids"]) != sorted(lay):
                raise InputError(
                    path, f"sample {sid!r}", f"block_ids {r['block_ids']} != layout {s['layout_id']}'s {sorted(lay)}"
                )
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
                reason = (
                    f"target block {r['target_block_id']} visible fraction {r['visible'][tk]:.3f} "
                    f"< shards.min_target_visible {sp.min_target_visible}"
                )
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
            rows.append(
                dict(
                    sample_id=sid,
                    layout_id=int(s["layout_id"]),
                    background_id=bg,
                    variant=int(s["variant"]),
                    sentence=str(s["sentence"]),
                    **{k: r[k] for k in ("boxes", "classes", "block_ids", "visible", "present")},
                    target_block_id=r["target_block_id"],
                    target_class=tclass,
                    target_box=r["boxes"][tk],
                    target_cell=list(tcell),
                    cells=[list(lay[b][1]) for b in r["block_ids"]],
                    joints=q.tolist(),
                    joints_norm=qn.tolist(),
                    split=s["split"],
                )
            )
    not_rendered = [sid for sid in samples["sample_id"] if sid not in seen]
    if not_rendered:
        bg = by_id.loc[not_rendered[0], "background_id"]
        raise InputError(
            render_path(renders_dir, bg),
            f"sample {not_rendered[0]!r}",
            f"not rendered ({len(not_rendered)} samples missing in all)",
        )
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
    log.info(
        "planned %d samples (%s), excluded %d",
        len(meta),
        ", ".join(f"{s} {int((meta['split'] == s).sum())}" for s in SPLITS),
        len(excluded),
    )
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
