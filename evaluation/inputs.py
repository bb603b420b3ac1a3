"""The evaluate stage's inputs read and checked: shard metadata, layout cells, per-sample IK targets,
sentences, the training split's reference figures, the model against the shards."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from core.board import Board
from core.errors import InputError
from core.tables import read_layouts

ACTUAL_TARGETS_NAME = "actual.parquet"  # the ik stage's per-sample labels (ik.target actual)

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
TRAINING_COLUMNS = ("layout_id", "block_ids", "present", "joints_norm", "sample_id")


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
    """A sentence longer than the model's max_tokens cannot be encoded: say which."""
    from model.vocab import Tokenizer

    for sid, s in zip(sample_ids, sentences):
        n = len(Tokenizer.split(s))
        if n == 0 or n > max_tokens:
            raise InputError(source, f"sample {sid!r} sentence", f"{n} words; the model takes 1..{max_tokens}")


def board_targets(meta: pd.DataFrame, target_mode: str, board: Board, actual_path: Path) -> np.ndarray:
    """Per sample, the board-frame point [N, 3] a reach is measured to: the noisy block centre of
    `actual_path` (ik.target actual), else the centre of the target's grid cell."""
    if target_mode == "actual":
        actual = actual_targets(actual_path, meta["sample_id"].tolist())
        return np.stack([actual[s] for s in meta["sample_id"]])
    target_cells = np.stack(meta["target_cell"].map(np.asarray))
    return board.cell_centre(target_cells[:, 0], target_cells[:, 1], target_cells[:, 2])


@dataclass(frozen=True)
class TrainingReference:
    """The whole training split as the controls need it: a few metadata columns, the block cells
    (the block distribution) and the mean normalised joints (the constant predictor)."""

    meta: pd.DataFrame
    cells: list[np.ndarray]
    mean_joints: np.ndarray


def read_training_reference(
    shard_dir: Path, cells_by_block: Mapping[tuple[int, int], tuple[int, int, int]], layout_path: Path
) -> TrainingReference:
    """The training split's TRAINING_COLUMNS, block cells and mean normalised joints."""
    meta = read_split_meta(shard_dir, "train", TRAINING_COLUMNS)
    if len(meta) == 0:
        raise InputError(
            shard_dir / "train", "files", "no training samples: the constant control needs their mean joints"
        )
    mean_joints = np.stack(meta["joints_norm"].map(np.asarray)).astype(float).mean(0)
    return TrainingReference(meta, block_cells(meta, cells_by_block, layout_path), mean_joints)


def check_model_fits(model: Any, dataset: Any, models_dir: Path, shard_dir: Path) -> None:
    """The model's class names and joint normalisation are the shards' (`dataset`), else which differs."""
    if tuple(dataset.class_names) != tuple(model.class_names):
        raise InputError(
            shard_dir / "val", "class_names", f"{dataset.class_names} differ from the model's {model.class_names}"
        )
    lower, upper = dataset.joint_lower.astype(float), dataset.joint_upper.astype(float)
    limits = model.joint_limits
    if not limits or limits.get("normalisation") != dataset.meta.get("joint_normalisation"):
        raise InputError(
            models_dir,
            "joints",
            f"the model was trained on joints normalised as "
            f"{(limits or {}).get('normalisation') or 'by the joint limits (older shards)'}, the shards as "
            f"{dataset.meta.get('joint_normalisation')!r}: retrain on these shards",
        )
    if (
        list(limits["names"]) != list(dataset.joint_names)
        or not np.allclose(limits["lower"], lower, atol=1e-6)
        or not np.allclose(limits["upper"], upper, atol=1e-6)
    ):
        raise InputError(
            models_dir,
            "joints",
            "the model was trained on joints normalised by another range than the "
            "shards' (the training split's min/max): retrain on these shards",
        )


def describe_model(model: Any) -> str:
    """The loaded model in a few words: backbone, input size, step, classes, vocabulary."""
    config = model.config
    return (
        f"{config.backbone} at {list(config.input_size)}, step {model.step}, {len(model.class_names)} classes, "
        f"vocabulary {len(model.tokenizer)}"
    )
