"""The shard dataset: streams data/shards/<split>/part-*.parquet into PyTorch, row group by row group.

    ds = ShardDataset("data/shards", "train", input_size=(248, 136), tokenizer=tok, shuffle=True)
    loader = DataLoader(ds, batch_size=1, num_workers=2, collate_fn=collate)

Order. One epoch's order is a list of the split's rows fixed by (seed, epoch): without shuffle the
on-disk order (itself a seeded permutation written by the `shards` stage); with shuffle the row
groups are permuted and the rows of each window of `shuffle_window` consecutive row groups are
permuted together. Under torch.distributed rank r takes positions r, r + world, ... of that list
(no duplicates; ranks differ by at most one sample). Within a rank, the list is cut into chunks of
`batch_size` and chunk c goes to DataLoader worker c % num_workers: the DataLoader collects batches
from its workers round-robin, so it delivers exactly the epoch order whatever the number of
workers, and skip(n) resumes exactly (pass the DataLoader's batch_size). Each worker reads the row
groups its chunks touch (a few MB, ~1% of the cost of decoding them) and decodes only its rows.
set_epoch/skip act on the next iteration: use persistent_workers=False (the default), since
persistent workers keep the copy of the dataset they were started with.

Errors. The constructor checks every file against the manifest (names, sizes, row counts) and
reads every footer, so a truncated or replaced shard fails there, in the main process, with an
InputError naming the file; verify='hash' also compares SHA-256 digests (about 1 GB/s). Corrupt
data pages (the stage writes page checksums) fail in the worker with an InputError naming the
file and row group, which the DataLoader re-raises in the main process.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch.utils.data import IterableDataset, get_worker_info

from core.crop import BoardRegion, Crop, CropJitter, board_crop, jittered_crop
from core.errors import InputError
from core.files import file_sha256
from core.rng import rng_for
from core.shards import (
    MANIFEST,
    file_metadata,
    joint_range,
    read_manifest,
    require_format,
    shard_files,
)
from model.vocab import Tokenizer

_COLUMNS = (
    "sample_id",
    "background_id",
    "sentence",
    "image",
    "boxes",
    "classes",
    "present",
    "block_ids",
    "cells",
    "variant",
    "target_class",
    "target_box",
    "target_cell",
    "joints",
    "joints_norm",
)


def camera_vector(cam: dict[str, Any]) -> np.ndarray:
    """A camera {K, R, t} (K at the stored image size; R, t board -> OpenCV camera) as the 16
    numbers the model takes: fx, fy, cx, cy, R row by row, t."""
    K = np.asarray(cam["K"], np.float64)
    return np.concatenate(
        [
            [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
            np.asarray(cam["R"], np.float64).ravel(),
            np.asarray(cam["t"], np.float64).ravel(),
        ]
    ).astype(np.float32)


def sentences(shard_dir: str | os.PathLike, split: str = "train") -> list[str]:
    """Every sentence of a split (reads that column only): the vocabulary's source."""
    out: list[str] = []
    for f in shard_files(shard_dir, split):
        try:
            out += pq.read_table(f, columns=["sentence"]).column(0).to_pylist()
        except (pa.ArrowException, OSError) as e:
            raise InputError(f, "sentence column", f"cannot read: {e}") from e
    return out


def verify_shards(shard_dir: str | os.PathLike, split: str, hash: bool = False) -> list[tuple[Path, list[int]]]:
    """Check a split's files against the manifest and read their footers; returns, per file, the
    row count of each row group. Raises InputError naming the file on any mismatch."""
    shard_dir = Path(shard_dir)
    man = read_manifest(shard_dir)
    listed = man["files"].get(split)
    if listed is None:
        raise InputError(shard_dir / MANIFEST, f"files.{split}", "missing")
    files = shard_files(shard_dir, split)
    names = [f.name for f in files]
    if names != [e["name"] for e in listed]:
        raise InputError(
            shard_dir / split, "files", f"{names} differ from the manifest's {[e['name'] for e in listed]}"
        )
    out = []
    first_md = None
    for f, entry in zip(files, listed):
        size = f.stat().st_size
        if size != entry["bytes"]:
            raise InputError(f, "size", f"{size} bytes, manifest says {entry['bytes']} (truncated or replaced?)")
        try:
            meta = pq.ParquetFile(f).metadata
        except (pa.ArrowException, OSError) as e:
            raise InputError(f, "footer", f"not a readable Parquet file (truncated or corrupt?): {e}") from e
        if meta.num_rows != entry["rows"]:
            raise InputError(f, "rows", f"{meta.num_rows}, manifest says {entry['rows']}")
        md = file_metadata(f)
        if md.get("split") != split:
            raise InputError(f, "schema metadata", f"split {md.get('split')!r}, expected {split!r}")
        md = {k: v for k, v in md.items() if k != "split"}
        if first_md is None:
            first_md = md
        elif md != first_md:
            raise InputError(f, "schema metadata", f"differs from {files[0].name}'s (mixed runs?)")
        if hash and file_sha256(f) != entry["sha256"]:
            raise InputError(f, "sha256", "differs from the manifest (corrupt?)")
        out.append((f, [meta.row_group(i).num_rows for i in range(meta.num_row_groups)]))
    return out


# ----------------------------------------------------------------------------- decoding


def _reduced_flag(orig: tuple[int, int], size: tuple[int, int]) -> tuple[int, int]:
    """The largest libjpeg DCT downscale (1/2, 1/4, 1/8) that still gives at least `size`."""
    import cv2

    for r, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2)):
        if -(-orig[0] // r) >= size[0] and -(-orig[1] // r) >= size[1]:
            return flag, r
    return cv2.IMREAD_COLOR, 1


def decode_image(data: Any, orig_size: tuple[int, int], size: tuple[int, int] | None = None) -> np.ndarray:
    """JPEG bytes -> RGB uint8 array (H, W, 3) at `size` (W, H) (default: the stored size).

    Downscaling starts in libjpeg's DCT (reduced decoding) and ends with area resampling."""
    import cv2

    size = cast("tuple[int, int]", tuple(orig_size) if size is None else tuple(size))
    flag, _ = _reduced_flag(orig_size, size)
    full = flag == cv2.IMREAD_COLOR
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB if full else flag)
    if img is None:
        raise ValueError("cv2.imdecode could not decode the JPEG")
    if full and (img.shape[1], img.shape[0]) != tuple(orig_size):
        raise ValueError(f"image is {img.shape[1]} x {img.shape[0]}, metadata says {orig_size[0]} x {orig_size[1]}")
    if (img.shape[1], img.shape[0]) != size:
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    return img if full else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def image_tensor(data: Any, orig_size: tuple[int, int], size: tuple[int, int] | None = None) -> torch.Tensor:
    """JPEG bytes -> FloatTensor[3, H, W] in [0, 1] at `size` (W, H) (default: the stored size).

    OpenCV decodes (torchvision's decode_jpeg, deprecated in 0.29, was ~0.5 ms faster here)."""
    return image_tensor_of(decode_image(data, orig_size, size))


def image_tensor_of(rgb: np.ndarray) -> torch.Tensor:
    """An RGB uint8 array (H, W, 3) -> FloatTensor[3, H, W] in [0, 1], as image_tensor gives it."""
    chw = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)
    out = to_float(chw)
    out._u8 = chw  # type: ignore[attr-defined]
    return out


def to_float(chw: torch.Tensor) -> torch.Tensor:
    """uint8 image -> float32 in [0, 1] (x / 255 as float32 x * (1 / 255): the same bits on every path)."""
    if get_worker_info() is None and torch.get_num_threads() > 1:
        # Outside a worker torch splits this small op over its intra-op threads, which stall on a
        # busy machine (measured 15 ms vs 2.5 ms); numpy's single-threaded cast gives equal values.
        out = np.empty(tuple(chw.shape), np.float32)
        np.multiply(chw.numpy(), np.float32(1.0 / 255.0), out=out)
        return torch.from_numpy(out)
    return chw.to(torch.float32, memory_format=torch.contiguous_format).mul_(1.0 / 255.0)  # 1 thread: fastest


# ----------------------------------------------------------------------------- dataset


class ShardDataset(IterableDataset):
    """Samples of one split as dicts of tensors (see the module docstring for order and errors)."""

    def __init__(
        self,
        shard_dir: str | Path,
        split: str,
        input_size: tuple[int, int] | None = None,
        tokenizer: Tokenizer | None = None,
        shuffle: bool = False,
        seed: int = 0,
        *,
        batch_size: int = 1,
        shuffle_window: int = 4,
        rank: int | None = None,
        world_size: int | None = None,
        verify: str = "size",
        rows: Sequence[int] | None = None,
        crop: BoardRegion | None = None,
        crop_jitter: CropJitter | None = None,
    ):
        super().__init__()
        if verify not in ("size", "hash"):
            raise ValueError(f"verify must be 'size' or 'hash', not {verify!r}")
        if batch_size < 1 or shuffle_window < 1:
            raise ValueError("batch_size and shuffle_window must be >= 1")
        self.shard_dir, self.split = Path(shard_dir), split
        files = verify_shards(self.shard_dir, split, hash=verify == "hash")
        if not files or sum(sum(r) for _, r in files) == 0:
            raise InputError(self.shard_dir / split, "files", "the split holds no samples")
        self.files = [f for f, _ in files]
        self.meta = file_metadata(self.files[0])
        require_format(self.meta, self.files[0])
        self.class_names = tuple(self.meta["class_names"])
        self._class_index = {c: i for i, c in enumerate(self.class_names)}
        self.joint_names = tuple(self.meta["joint_names"])
        # joint_lower/upper: the range joints_norm spans (the training split's min/max, radians)
        lo, hi = joint_range(self.meta, self.files[0])
        self.joint_lower, self.joint_upper = lo.astype(np.float32), hi.astype(np.float32)
        self.image_size = cast("tuple[int, int]", tuple(int(v) for v in self.meta["image_size"]))  # stored (W, H)
        self.input_size = self.image_size if input_size is None else (int(input_size[0]), int(input_size[1]))
        # crop: each image becomes its board crop at input_size (core.crop), and its boxes and
        # camera with it; the item's `crop` maps boxes back to the stored image
        self.crops: dict[str, Crop] = {}
        cams = dict(self.meta.get("cameras", {}))
        # crop_jitter (training): each item's crop box scaled and shifted at random (core.crop.jittered_crop)
        if crop_jitter and crop is None:
            raise ValueError(f"crop_jitter {crop_jitter}: the jitter is a board crop's (crop given)")
        self.region, self.crop_jitter, self.image_cameras = crop, crop_jitter, cams
        if crop is not None:
            self.crops = {bg: board_crop(c, self.image_size, crop, self.input_size) for bg, c in cams.items()}
            cams = {bg: self.crops[bg].camera(c) for bg, c in cams.items()}
        self.cameras = {bg: camera_vector(c) for bg, c in cams.items()}
        self.tokenizer, self.shuffle, self.seed = tokenizer, bool(shuffle), int(seed)
        self.batch_size, self.shuffle_window = int(batch_size), int(shuffle_window)
        # Row groups as (file index, row group index, first global row, rows).
        self._groups: list[tuple[int, int, int, int]] = []
        start = 0
        for fi, (_, counts) in enumerate(files):
            for gi, n in enumerate(counts):
                self._groups.append((fi, gi, start, n))
                start += n
        self._n = start
        # rows: only these global rows (file order), in this order: a fixed part of a split
        self._rows = None if rows is None else np.asarray(rows, np.int64)
        if self._rows is not None and (self._rows.size and (self._rows.min() < 0 or self._rows.max() >= self._n)):
            raise ValueError(f"rows outside 0..{self._n - 1}")
        self._starts = np.array([g[2] for g in self._groups], np.int64)
        if world_size is None:  # torch.distributed decides, when it is up
            dist = torch.distributed
            if dist.is_available() and dist.is_initialized():
                rank, world_size = dist.get_rank(), dist.get_world_size()
            else:
                world_size = 1
        self.rank, self.world_size = int(rank or 0), int(world_size)
        if not 0 <= self.rank < self.world_size:
            raise ValueError(f"rank {self.rank} outside world size {self.world_size}")
        self.epoch, self._skip = 0, 0
        # OpenCV's thread pool does not survive fork: a DataLoader worker forked while the pool
        # exists hangs in cv2 (seen in cv2.setNumThreads inside workers). Workers decode one image
        # each anyway, so the pool is shut here, in the main process, before any worker starts.
        import cv2

        cv2.setNumThreads(1)

    # -- order

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose order the next iteration follows (also clears skip)."""
        self.epoch, self._skip = int(epoch), 0

    def target_rows(self) -> dict[str, Any]:
        """The metadata of this dataset's rows (all ranks; `rows` where given, else the split, in
        file order) as the model sees them, no image decoded: target_box [N, 4] in the model's frame,
        camera [N, C], joints (normalised) [N, 6], target_cell [N, 3], background_id [N]."""
        columns = ["background_id", "target_box", "joints_norm", "target_cell"]
        parts = []
        for path in self.files:
            try:
                parts.append(pq.read_table(path, columns=columns, use_threads=False))
            except (pa.ArrowException, OSError) as e:
                raise InputError(path, "metadata columns", f"cannot read (corrupt shard?): {e}") from e
        table = pa.concat_tables(parts)
        if self._rows is not None:
            table = table.take(pa.array(self._rows))
        cols = {c: table.column(c).to_pylist() for c in columns}
        W, H = self.input_size
        resize = Crop(0.0, 0.0, W / self.image_size[0], H / self.image_size[1], (W, H))
        boxes, cameras = [], []
        for bg, box in zip(cols["background_id"], cols["target_box"]):
            if bg not in self.cameras or (self.crops and bg not in self.crops):
                raise InputError(self.shard_dir / self.split, f"background {bg!r}", "no camera in the schema metadata")
            boxes.append(self.crops.get(bg, resize).boxes_to_crop(box)[0])
            cameras.append(self.cameras[bg])
        return {
            "target_box": torch.from_numpy(np.asarray(boxes, np.float32).reshape(-1, 4)),
            "camera": torch.from_numpy(np.asarray(cameras, np.float32)),
            "joints": torch.tensor(cols["joints_norm"], dtype=torch.float32).reshape(-1, 6),
            "target_cell": torch.tensor(cols["target_cell"], dtype=torch.long).reshape(-1, 3),
            "background_id": cols["background_id"],
        }

    def skip(self, n: int) -> None:
        """Resume: the next iteration leaves out the first n items of this epoch's order (this rank's)."""
        if n < 0:
            raise ValueError("skip count must be >= 0")
        self._skip = int(n)

    def __len__(self) -> int:
        n = self._n if self._rows is None else len(self._rows)
        return len(range(self.rank, n, self.world_size))

    def epoch_order(self, epoch: int | None = None) -> np.ndarray:
        """Global row numbers of the whole split (all ranks) in this epoch's order."""
        epoch = self.epoch if epoch is None else int(epoch)
        if self._rows is not None:
            if not self.shuffle:
                return self._rows
            return self._rows[rng_for(self.seed, "ShardDataset", self.split, epoch).permutation(len(self._rows))]
        if not self.shuffle:
            return np.arange(self._n, dtype=np.int64)
        rng = rng_for(self.seed, "ShardDataset", self.split, epoch)
        groups = rng.permutation(len(self._groups))
        out = []
        for w in range(0, len(groups), self.shuffle_window):
            rows = np.concatenate(
                [
                    np.arange(self._groups[g][2], self._groups[g][2] + self._groups[g][3])
                    for g in groups[w : w + self.shuffle_window]
                ]
            )
            out.append(rows[rng.permutation(len(rows))])
        return np.concatenate(out)

    def rank_order(self) -> np.ndarray:
        """This rank's rows for the next iteration: its share of the epoch order, after skip."""
        return self.epoch_order()[self.rank :: self.world_size][self._skip :]

    def _worker_rows(self) -> np.ndarray:
        rows = self.rank_order()
        info = get_worker_info()
        if info is None or info.num_workers == 1:
            return rows
        chunk = np.arange(len(rows)) // self.batch_size
        return rows[chunk % info.num_workers == info.id]

    # -- reading

    def __iter__(self) -> Iterator[dict[str, Any]]:
        cache: OrderedDict[int, dict[str, Any]] = OrderedDict()
        handles: dict[int, pq.ParquetFile] = {}
        for g in self._worker_rows():
            k = int(np.searchsorted(self._starts, g, side="right") - 1)
            if k not in cache:
                cache[k] = self._read_group(k, handles)
                while len(cache) > self.shuffle_window + 1:
                    cache.popitem(last=False)
            yield self._item(cache[k], int(g - self._groups[k][2]), k)

    def _read_group(self, k: int, handles: dict[int, pq.ParquetFile]) -> dict[str, Any]:
        fi, gi, _, _ = self._groups[k]
        path = self.files[fi]
        try:
            if fi not in handles:
                # No Arrow thread pools: a DataLoader worker is a fork of a process whose pools
                # may be mid-use, and Arrow's pools hang after such a fork.
                handles[fi] = pq.ParquetFile(path, page_checksum_verification=True, pre_buffer=False)
            t = handles[fi].read_row_group(gi, columns=list(_COLUMNS), use_threads=False)
        except (pa.ArrowException, OSError) as e:
            raise InputError(path, f"row group {gi}", f"cannot read (corrupt shard?): {e}") from e
        cols = {c: t.column(c).to_pylist() for c in _COLUMNS if c != "image"}
        cols["image"] = t.column("image").combine_chunks()
        cols["_path"], cols["_gi"] = path, gi
        return cols

    def _item(self, g: dict[str, Any], i: int, k: int) -> dict[str, Any]:
        sid = g["sample_id"][i]
        bg = g["background_id"][i]
        W, H = self.input_size
        crop = self.crops.get(bg)
        if self.crops and crop is None:
            raise InputError(g["_path"], f"sample {sid!r}", f"no camera for background {bg!r} to crop its image by")
        if crop is None:
            crop = Crop(0.0, 0.0, W / self.image_size[0], H / self.image_size[1], (W, H))  # the whole image, resized
        cam = self.cameras.get(bg)
        if self.crop_jitter and self.region is not None:  # (region: set whenever crop_jitter is, see __init__)
            rng = rng_for(self.seed, "crop_jitter", self.split, self.epoch, sid)
            full = self.image_cameras[bg]
            keep = [b for b, p in zip(g["boxes"][i], g["present"][i]) if p] + [g["target_box"][i]]
            crop = jittered_crop(crop, full, self.region, keep, self.crop_jitter, rng)
            cam = camera_vector(crop.camera(full))
        try:
            data = memoryview(g["image"][i].as_buffer())
            if self.crops:
                image = image_tensor_of(crop.apply(decode_image(data, self.image_size)))
            else:
                image = image_tensor(data, self.image_size, self.input_size)
        except ValueError as e:
            raise InputError(g["_path"], f"row group {g['_gi']} sample {sid!r} image", str(e)) from e
        vis = [
            (b, c, cell[2])
            for b, c, cell, p in zip(g["boxes"][i], g["classes"][i], g["cells"][i], g["present"][i])
            if p
        ]
        boxes = crop.boxes_to_crop([b for b, _, _ in vis]).astype(np.float32)
        labels = [self._class_index[c] for _, c, _ in vis]
        sentence = g["sentence"][i]
        item = dict(
            image=image,
            boxes=torch.from_numpy(boxes),
            labels=torch.tensor(labels, dtype=torch.long),
            levels=torch.tensor([z for _, _, z in vis], dtype=torch.long),  # each box's block level
            joints=torch.tensor(g["joints_norm"][i], dtype=torch.float32),
            joints_rad=torch.tensor(g["joints"][i], dtype=torch.float32),
            target_box=torch.from_numpy(crop.boxes_to_crop(g["target_box"][i])[0].astype(np.float32)),
            crop=torch.from_numpy(crop.as_vector()),
            target_label=self._class_index[g["target_class"][i]],
            target_cell=torch.tensor(g["target_cell"][i], dtype=torch.long),
            sample_id=sid,
            sentence=sentence,
            variant=int(g["variant"][i]),
            n_blocks=len(g["block_ids"][i]),  # every block of the layout, visible or not
            background_id=g["background_id"][i],
        )
        if cam is None:
            raise InputError(
                g["_path"],
                f"sample {sid!r}",
                f"no camera for background {g['background_id'][i]!r} in the schema metadata",
            )
        item["camera"] = torch.from_numpy(cam)
        if self.tokenizer is not None:
            item["tokens"] = torch.tensor(self.tokenizer.encode(sentence), dtype=torch.long)
        return item
