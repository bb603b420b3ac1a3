"""The renders' contract (DESIGN.md): data/renders/<id>.parquet, one row per sample of a background
(JPEG bytes at OUTPUT_SIZE, boxes, classes, block ids, visible fractions), and its one writer."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from core.files import atomic_path

OUTPUT_SIZE = (990, 540)  # width, height: the paper's image size
# the columns every reader needs (`present` is derived by the shards when a renderer lacks it)
COLUMNS = ("sample_id", "image", "boxes", "classes", "block_ids", "visible", "target_block_id")
ROW_GROUP = 64

SCHEMA = pa.schema(
    [
        ("sample_id", pa.string()),
        ("image", pa.binary()),
        ("boxes", pa.list_(pa.list_(pa.float64()))),
        ("classes", pa.list_(pa.string())),
        ("block_ids", pa.list_(pa.int64())),
        ("visible", pa.list_(pa.float64())),
        ("present", pa.list_(pa.bool_())),
        ("target_block_id", pa.int64()),
    ],
    metadata={
        "render": json.dumps(
            {
                "image_size": list(OUTPUT_SIZE),
                "image_format": "jpeg",
                "boxes": "[x1, y1, x2, y2] pixel-edge coordinates of the visible part in the output image "
                "(x2, y2 exclusive); null where present is false",
                "order": "per-block lists follow block_id order of the layout",
            }
        )
    },
)


def write_renders(path: Path, rows: Iterable[dict[str, Any]]) -> int:
    """Stream rows into `path` atomically (row groups of ROW_GROUP rows); returns the row count."""
    count = 0
    with atomic_path(path) as tmp:
        with pq.ParquetWriter(
            tmp, SCHEMA, compression={"image": "NONE"} | {c: "SNAPPY" for c in SCHEMA.names if c != "image"}
        ) as writer:
            batch: list[dict[str, Any]] = []
            for row in rows:
                batch.append(row)
                if len(batch) == ROW_GROUP:
                    writer.write_table(pa.Table.from_pylist(batch, schema=SCHEMA))
                    count += len(batch)
                    batch = []
            if batch or count == 0:
                writer.write_table(pa.Table.from_pylist(batch, schema=SCHEMA))
                count += len(batch)
    return count
