"""The training batches: an endless, resumable stream of the shard dataset's epochs."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Any

import torch
from torch.utils.data import DataLoader

from core.errors import InputError


class Batches:
    """Endless batches over epochs of an IterableDataset with set_epoch/skip (ShardDataset),
    counting (epoch, position) so that a resumed run gets exactly the batches that follow."""

    def __init__(
        self,
        dataset: Any,
        collate: Callable,
        batch_size: int,
        workers: int,
        epoch: int = 0,
        position: int = 0,
        worker_start: str = "spawn",
    ):
        self.dataset, self.collate = dataset, collate
        self.batch_size, self.workers, self.worker_start = batch_size, workers, worker_start
        self.epoch, self.position = epoch, position
        self._it: Iterator | None = None

    def _start(self) -> None:
        self.dataset.set_epoch(self.epoch)
        if self.position:
            self.dataset.skip(self.position * self.batch_size)
        # Workers start by `spawn` by default: a forked child of a process whose thread pools
        # (OpenMP, pyarrow, OpenCV) are running can deadlock on a lock copied mid-use.
        context = self.worker_start if self.workers else None
        loader = DataLoader(
            self.dataset,
            batch_size=self.batch_size,
            collate_fn=self.collate,
            num_workers=self.workers,
            persistent_workers=False,
            multiprocessing_context=context,
        )
        self._it = iter(loader)

    def __next__(self) -> dict[str, Any]:
        for _ in range(2):
            if self._it is None:
                self._start()
            assert self._it is not None  # set by _start
            try:
                batch = next(self._it)
                self.position += 1
                return batch
            except StopIteration:
                self._it = None
                self.epoch, self.position = self.epoch + 1, 0
        raise InputError(
            getattr(self.dataset, "shard_dir", "dataset"),
            "train split",
            "yields no batch (fewer samples than ranks x batch size?)",
        )

    def close(self) -> None:
        self._it = None


def cell_index(cells: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Grid cells [B, 3] (x, y, z) -> index x * squares * levels + y * levels + z (the IK table's order)."""
    squares, levels = grid
    return (cells[:, 0] * squares + cells[:, 1]) * levels + cells[:, 2]


def to_device(batch: Mapping[str, Any], device: torch.device, grid: tuple[int, int]) -> dict[str, Any]:
    """The model's inputs from a collated batch, as keyword arguments of its forward (`grid`: the
    board's squares and levels)."""
    return {
        "images": batch["image"].to(device, non_blocking=True),
        "tokens": batch["tokens"].to(device),
        "token_mask": batch["token_mask"].to(device),
        "targets": [
            {"boxes": b.to(device), "labels": l.to(device)}
            | ({"levels": batch["levels"][i].to(device)} if "levels" in batch else {})
            for i, (b, l) in enumerate(zip(batch["boxes"], batch["labels"]))
        ],
        "joints": batch["joints"].to(device),
        "camera": batch["camera"].to(device) if "camera" in batch else None,
        "target_boxes": batch["target_box"].to(device),
        "target_cells": cell_index(batch["target_cell"], grid).to(device),
        "target_labels": batch["target_label"].to(device),
    }
