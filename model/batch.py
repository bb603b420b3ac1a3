"""Batches of shard samples: `collate` stacks them into a `Batch`, a dict that pickles its
small tensors inline and its images as uint8 (a DataLoader worker hands it over cheaply)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple, cast

import numpy as np
import torch
from torch.utils.data import default_collate, get_worker_info

from model.data import to_float
from model.vocab import PAD_ID

_INLINE_MAX = 1 << 16  # bytes: smaller tensors travel inside the pickle, not through shared memory


class _Inline(NamedTuple):
    dtype: str
    shape: tuple[int, ...]
    data: bytes


def _pack(v: Any) -> Any:
    if (
        isinstance(v, torch.Tensor)
        and v.device.type == "cpu"
        and v.numel() * v.element_size() <= _INLINE_MAX
        and v.dtype in (torch.float32, torch.int64, torch.bool, torch.uint8)
    ):
        a = v.detach().contiguous().numpy()
        return _Inline(a.dtype.str, tuple(a.shape), a.tobytes())
    if isinstance(v, list):
        return [_pack(x) for x in v]
    return v


def _unpack(v: Any) -> Any:
    if isinstance(v, _Inline):
        return torch.from_numpy(np.frombuffer(bytearray(v.data), dtype=np.dtype(v.dtype)).reshape(v.shape))
    if isinstance(v, list):
        return [_unpack(x) for x in v]
    return v


class _U8Image(NamedTuple):
    u8: torch.Tensor


def _rebuild_batch(packed: dict[str, Any]) -> Batch:
    return Batch({k: (to_float(_unpack(v.u8)) if isinstance(v, _U8Image) else _unpack(v)) for k, v in packed.items()})


class Batch(dict):
    """collate's result: a plain dict, except that it pickles its small tensors inline.

    A DataLoader worker otherwise hands every tensor over through its own shared-memory
    segment and file descriptor; with a dozen small tensors per sample that costs more than
    decoding the image (measured: ~230 vs ~700 items/s for one tensor). The images go through
    shared memory as the uint8 pixels they were made from and become floats again on arrival
    (bit-identical): a quarter of the bytes, measured ~230 vs ~120 images/s at 990 x 540."""

    _image_u8: torch.Tensor | None = None
    _image_float: torch.Tensor | None = None

    def __reduce__(self) -> tuple[Any, tuple[dict[str, Any]]]:
        packed = {k: _pack(v) for k, v in self.items()}
        if self._image_u8 is not None and self.get("image") is self._image_float:
            packed["image"] = _U8Image(_pack(self._image_u8))
        return _rebuild_batch, (packed,)


def collate(batch: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """A list of items -> a batch: tensors stacked, tokens padded with PAD_ID plus token_mask
    (True = real token), boxes and labels as lists (a count per image), strings as lists."""
    if not batch:
        raise ValueError("empty batch")
    out = Batch()
    if len(batch) == 1:  # the paper's batch 1: a view, no copy
        out["image"] = batch[0]["image"].unsqueeze(0)
    else:
        out["image"] = torch.stack([b["image"] for b in batch])
    u8 = [getattr(b["image"], "_u8", None) for b in batch]
    if get_worker_info() is not None and all(u is not None for u in u8):
        u8t = cast("list[torch.Tensor]", u8)  # none is None (checked)
        out._image_u8 = u8t[0].unsqueeze(0) if len(u8t) == 1 else torch.stack(u8t)
        out._image_float = out["image"]
    for key in ("joints", "joints_rad", "target_box", "target_cell", "camera"):
        out[key] = default_collate([b[key] for b in batch])
    if "crop" in batch[0]:  # the shard loader's items carry it; hand-made ones need not
        out["crop"] = default_collate([b["crop"] for b in batch])
    for key in ("target_label", "n_blocks", "variant"):
        out[key] = torch.tensor([b[key] for b in batch], dtype=torch.long)
    for key in ("boxes", "labels", "sample_id", "sentence", "background_id"):
        out[key] = [b[key] for b in batch]
    if "levels" in batch[0]:  # the shard loader's items carry each box's block level
        out["levels"] = [b["levels"] for b in batch]
    if "tokens" in batch[0]:
        seqs = [b["tokens"] for b in batch]
        L = max(1, max(len(s) for s in seqs))
        tokens = torch.full((len(seqs), L), PAD_ID, dtype=torch.long)
        mask = torch.zeros((len(seqs), L), dtype=torch.bool)
        for j, s in enumerate(seqs):
            tokens[j, : len(s)] = s
            mask[j, : len(s)] = True
        out["tokens"] = tokens
        out["token_mask"] = mask
    return out
