"""The ETR tables every later stage reads (DESIGN.md's contracts): where they are, their columns,
and their one reader each (`read_samples`, `read_layouts`), which checks what every reader relies on."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from core.blocks import COLOURS, class_name
from core.board import Board
from core.errors import InputError

LAYOUTS_NAME = "layouts.parquet"  # the file names of the tables in the etr stage's folder
SAMPLES_NAME = "samples.parquet"
LAYOUT_COLUMNS = ("layout_id", "block_id", "shape", "color", "x", "y", "z")
SAMPLE_COLUMNS = ("sample_id", "layout_id", "background_id", "variant", "split", "target_block_id", "sentence")
SPLITS = ("train", "val")
SHAPE_ALIASES = {"cube": "cube", "prism": "prism", "pyramid": "prism"}  # ETR 'prism' = the paper's pyramid


def require_columns(df: pd.DataFrame, path: str | Path, columns: Sequence[str]) -> None:
    """InputError naming the table and the columns it lacks."""
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise InputError(path, "columns", f"missing {missing}; has {list(df.columns)}")


def read_table(path: str | Path, columns: Sequence[str] | None = None) -> pd.DataFrame:
    """A Parquet table, all its columns or only `columns` (which must be there), as a DataFrame;
    the one Parquet reader of the stages' inputs, with errors that name the file."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "file", "missing (has its stage run?)")
    try:
        names = pq.read_schema(path).names
        missing = [c for c in columns or () if c not in names]
        if missing:
            raise InputError(path, "columns", f"missing {missing}; has {names}")
        table = pq.read_table(path, columns=list(columns) if columns is not None else None)
    except (pa.ArrowException, OSError, KeyError) as e:
        raise InputError(path, "file", f"cannot read as Parquet: {e}") from e
    return table.to_pandas()


def read_samples(path: str | Path) -> pd.DataFrame:
    """samples.parquet, checked: its columns, unique ids, known splits, non-empty sentences."""
    return check_samples(read_table(path), path)


def check_samples(df: pd.DataFrame, path: str | Path = SAMPLES_NAME) -> pd.DataFrame:
    """The checks of `read_samples` on a table already read."""
    require_columns(df, path, SAMPLE_COLUMNS)
    dup = df["sample_id"][df["sample_id"].duplicated()]
    if len(dup):
        raise InputError(path, f"sample_id {dup.iloc[0]!r}", "duplicated")
    bad = df[~df["split"].isin(SPLITS)]
    if len(bad):
        raise InputError(
            path, f"sample {bad['sample_id'].iloc[0]!r}", f"split {bad['split'].iloc[0]!r} not in {SPLITS}"
        )
    empty = df[df["sentence"].fillna("").str.strip() == ""]
    if len(empty):
        raise InputError(path, f"sample {empty['sample_id'].iloc[0]!r}", "empty sentence")
    return df.reset_index(drop=True)


@dataclass(frozen=True)
class LayoutBlock:
    """One block of a layout: its id, ETR shape (`cube` or `prism`), colour and grid cell (x, y, z)."""

    block_id: int
    shape: str
    colour: str
    cell: tuple[int, int, int]

    @property
    def class_name(self) -> str:
        return class_name(self.shape, self.colour)


Layouts = dict[int, tuple[LayoutBlock, ...]]


def read_layouts(path: str | Path, board: Board | None = None) -> Layouts:
    """layouts.parquet as {layout_id: its blocks in block-id order}, checked (`check_layouts`)."""
    return check_layouts(read_table(path), path, board)


def check_layouts(df: pd.DataFrame, path: str | Path = LAYOUTS_NAME, board: Board | None = None) -> Layouts:
    """The blocks of every layout of a layouts table already read, checked: known shapes (ETR's
    `prism` or the paper's `pyramid`) and colours, block ids 0..n-1 per layout (the per-block
    noise is drawn in that order) and, given the board, cells inside its grid."""
    require_columns(df, path, LAYOUT_COLUMNS)
    out: Layouts = {}
    for lid, g in df.groupby("layout_id", sort=True):
        g = g.sort_values("block_id", kind="stable")
        if g["block_id"].duplicated().any():
            raise InputError(
                path, f"layout {lid}", f"duplicate block_id {int(g['block_id'][g['block_id'].duplicated()].iloc[0])}"
            )
        ids = g["block_id"].to_numpy()
        if ids.tolist() != list(range(len(ids))):
            raise InputError(path, f"layout {lid}", f"block ids {ids.tolist()} are not 0..n-1")
        blocks = []
        for r in g.itertuples(index=False):
            where = f"layout {lid} block {r.block_id}"
            shape = SHAPE_ALIASES.get(str(r.shape))
            if shape is None:
                raise InputError(path, where, f"unknown shape {r.shape!r} (cube, prism or pyramid)")
            if r.color not in COLOURS:
                raise InputError(path, where, f"unknown colour {r.color!r} (one of {sorted(COLOURS)})")
            cell = (int(r.x), int(r.y), int(r.z))
            if board is not None and not (
                0 <= cell[0] < board.squares and 0 <= cell[1] < board.squares and 0 <= cell[2] < board.levels
            ):
                raise InputError(
                    path, where, f"cell {cell} outside the {board.squares} x {board.squares} x {board.levels} grid"
                )
            blocks.append(LayoutBlock(int(r.block_id), shape, str(r.color), cell))
        out[int(lid)] = tuple(blocks)
    return out
