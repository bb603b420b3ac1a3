"""The evaluate stage's inputs read and checked: shard metadata, layout cells, per-sample IK targets, sentences."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from core.errors import InputError
from core.tables import read_layouts

META_COLUMNS = (
    "sample_id",
    "layout_id",
    "background_id",
    "variant",
    "sentence",
    "classes",
    "block_ids",
    "present",
    "target_block_id",
    "target_class",
    "target_cell",
    "joints",
    "joints_norm",
)


def read_split_meta(shard_dir: Path, split: str, columns: Sequence[str] = META_COLUMNS) -> pd.DataFrame:
    """Every column but the images of a split, in the loader's unshuffled order (file name, row)."""
    from core.shards import shard_files

    frames = []
    for f in shard_files(shard_dir, split):
        try:
            frames.append(pq.read_table(f, columns=list(columns)).to_pandas())
        except (pa.ArrowException, OSError, KeyError) as e:
            raise InputError(f, "columns", f"cannot read {list(columns)}: {e}") from e
    if not frames:
        raise InputError(shard_dir / split, "files", "no part-*.parquet files")
    return pd.concat(frames, ignore_index=True)


def read_layout_cells(path: Path) -> dict[tuple[int, int], tuple[int, int, int]]:
    """layouts.parquet as {(layout_id, block_id): (x, y, z)} (core.tables.read_layouts)."""
    return {(lid, b.block_id): b.cell for lid, blocks in read_layouts(path).items() for b in blocks}


def block_cells(
    meta: pd.DataFrame, cells: Mapping[tuple[int, int], tuple[int, int, int]], source: str | Path
) -> list[np.ndarray]:
    """Per sample: (x, y, z) of every block of its layout, in the shard's block order."""
    out = []
    for sid, lid, bids in meta[["sample_id", "layout_id", "block_ids"]].itertuples(index=False):
        try:
            out.append(np.array([cells[(int(lid), int(b))] for b in bids], np.int64).reshape(-1, 3))
        except KeyError as e:
            raise InputError(
                source,
                f"layout {lid} block {e.args[0][1]}",
                f"not in layouts.parquet (sample {sid!r}); shards and etr from different runs?",
            ) from e
    return out


def actual_targets(path: Path, sample_ids: Sequence[str]) -> dict[str, np.ndarray]:
    """data/ik/actual.parquet: step D's board-frame target (the noisy block centre) per sample."""
    if not path.exists():
        raise InputError(path, "file", "missing: ik.target is actual but the ik stage wrote no per-sample labels")
    df = pd.read_parquet(path, columns=["sample_id", "step", "target_board"])
    df = df[df["step"] == "D"]
    out = {str(s): np.asarray(t, float) for s, t in zip(df["sample_id"], df["target_board"])}
    missing = [s for s in sample_ids if s not in out]
    if missing:
        raise InputError(
            path, f"sample {missing[0]!r}", f"no step-D target ({len(missing)} validation samples missing)"
        )
    return out


def check_sentences(sentences: Sequence[str], sample_ids: Sequence[str], max_tokens: int, source: Path) -> None:
    """A validation sentence longer than the model's max_tokens cannot be encoded: say which."""
    from model.vocab import Tokenizer

    for sid, s in zip(sample_ids, sentences):
        n = len(Tokenizer.split(s))
        if n == 0 or n > max_tokens:
            raise InputError(source, f"sample {sid!r} sentence", f"{n} words; the model takes 1..{max_tokens}")
