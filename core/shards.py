"""The shards' contract (DESIGN.md): the Parquet schema of data/shards/{train,val}/part-NNNNN.parquet,
the `nico_shards` schema metadata and manifest.json, with their one reader each."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from core.errors import InputError

METADATA_KEY = b"nico_shards"
FORMAT_VERSION = 3  # 2: joints_norm by the training split's min/max; cameras in the metadata; 3: cells
JOINT_NORMALISATION = "train_minmax"
MANIFEST = "manifest.json"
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
        ("boxes", pa.list_(BOX)),  # null entry = block not visible (no invented box)
        ("classes", pa.list_(pa.string())),
        ("block_ids", pa.list_(pa.int32())),
        ("cells", pa.list_(pa.list_(pa.int32(), 3))),  # (x, y, z) of every block in its layout, block_ids order
        ("visible", LIST_F32),
        ("present", pa.list_(pa.bool_())),  # normalised visibility flag, whatever the renderer wrote
        ("target_block_id", pa.int32()),
        ("target_class", pa.string()),
        ("target_box", BOX),
        ("target_cell", pa.list_(pa.int32(), 3)),  # (x, y, z) of the target block in its layout
        ("joints", pa.list_(pa.float32(), 6)),  # radians, core.nico_arm.JOINT_NAMES order
        ("joints_norm", pa.list_(pa.float32(), 6)),  # [0, 1] by the training split's min/max (joint_range)
    ]
)


def read_manifest(shard_dir: str | os.PathLike) -> dict[str, Any]:
    """data/shards/manifest.json as a dict."""
    path = Path(shard_dir) / MANIFEST
    try:
        man = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise InputError(path, "file", "missing (has the shards stage run?)") from e
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(path, "file", f"cannot read JSON: {e}") from e
    for key in ("splits", "files", "excluded"):
        if key not in man:
            raise InputError(path, key, "missing key")
    return man


def shard_files(shard_dir: str | os.PathLike, split: str) -> list[Path]:
    """The split's part-*.parquet files, in name order."""
    d = Path(shard_dir) / split
    if not d.is_dir():
        raise InputError(d, "folder", f"no {split!r} split here (has the shards stage run?)")
    return sorted(d.glob("part-*.parquet"))


def file_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The `nico_shards` schema metadata of one shard (class names, joints, image size, hash)."""
    path = Path(path)
    try:
        schema = pq.read_schema(path)
    except (pa.ArrowException, OSError) as e:
        raise InputError(path, "footer", f"not a readable Parquet file (truncated or corrupt?): {e}") from e
    raw = (schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        raise InputError(path, "schema metadata", f"no {METADATA_KEY.decode()!r} entry: not written by pipeline.shards")
    return json.loads(raw)


def shard_metadata(shard_dir: str | os.PathLike, split: str = "train") -> dict[str, Any]:
    """The metadata of the split's first shard (every shard of a run carries the same)."""
    files = shard_files(shard_dir, split)
    if not files:
        raise InputError(Path(shard_dir) / split, "folder", "no part-*.parquet files")
    return file_metadata(files[0])


def class_names(shard_dir: str | os.PathLike, split: str = "train") -> tuple[str, ...]:
    """Class index order of the shards."""
    return tuple(shard_metadata(shard_dir, split)["class_names"])


def require_format(md: dict[str, Any], source: str | os.PathLike = "shards") -> None:
    """InputError unless the shards were written in this code's format (FORMAT_VERSION)."""
    found = md.get("format_version")
    if found != FORMAT_VERSION:
        raise InputError(
            source,
            "schema metadata",
            f"shards of format_version {found}, this code reads {FORMAT_VERSION} "
            "(written by an older pipeline.shards: rerun `dvc repro shards`)",
        )


def joint_range(md: dict[str, Any], source: str | os.PathLike = "shards") -> tuple[np.ndarray, np.ndarray]:
    """(min, max) per joint in radians by which the shards' joints_norm were scaled (the training
    split's label range, as the original code normalises)."""
    if md.get("joint_normalisation") != JOINT_NORMALISATION or "joint_min" not in md:
        raise InputError(
            source,
            "schema metadata",
            "joints not normalised by the training split's min/max "
            "(shards written before that change: rerun `dvc repro shards`)",
        )
    return np.asarray(md["joint_min"], float), np.asarray(md["joint_max"], float)


def joint_limits(shard_dir: str | os.PathLike, split: str = "train") -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """(joint names, min, max) in radians, in the shards' joint order: the range that maps the
    joints onto [0, 1] (the training split's label range)."""
    md = shard_metadata(shard_dir, split)
    lo, hi = joint_range(md, Path(shard_dir) / split)
    return tuple(md["joint_names"]), lo, hi
