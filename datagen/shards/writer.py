"""Pass 2: the shard files, their metadata (joint range, cameras) and the manifest, written atomically."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.ipc as ipc
import pyarrow.parquet as pq
from tqdm import tqdm

from core import blocks, joints, nico_arm
from core.errors import InputError
from core.files import file_sha256, make_temp_dir, remove_stale_temps
from core.shards import FORMAT_VERSION, JOINT_NORMALISATION, METADATA_KEY, SCHEMA
from core.tables import SPLITS
from datagen.shards.config import ShardParams
from datagen.shards.inputs import jpeg_size
from datagen.shards.plan import Plan


def training_joint_range(meta: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) per joint, radians, over the training split's labels: the normalisation of
    `joints_norm` (a joint that never moves in the training split keeps a 1 rad range)."""
    train = meta[meta["split"] == "train"]
    if not len(train):
        raise InputError(
            "data/shards",
            "train split",
            "no training samples: the joints' min/max normalisation needs at least one (raise subset?)",
        )
    q = np.stack(train["joints"].map(np.asarray)).astype(np.float64)
    lo, hi = q.min(0), q.max(0)
    flat = hi - lo < 1e-6
    hi[flat] = lo[flat] + 1.0
    return lo, hi


def normalise_joints(meta: pd.DataFrame, lo: np.ndarray, hi: np.ndarray) -> None:
    """Replace `joints_norm` by (joints - lo) / (hi - lo), in place (validation rows may fall
    slightly outside [0, 1] where they reach beyond the training labels)."""
    q = np.stack(meta["joints"].map(np.asarray)).astype(np.float64)
    meta["joints_norm"] = list(joints.normalise(q, lo, hi).astype(np.float32).tolist())


def read_cameras(calib_dir: Path, background_ids: Iterable[str], image_size: tuple[int, int]) -> dict[str, Any]:
    """Each background's camera for the stored image size: {id: {K, R, t}} (K scaled from the
    calibrated photo to `image_size` as the renderer scales it; R, t: board -> OpenCV camera)."""
    import cv2

    from core.camera import read_calibration, scale_intrinsics

    out = {}
    for bg in background_ids:
        c = read_calibration(calib_dir / f"{bg}.json")
        K = np.asarray(c["K"], float).reshape(3, 3)
        rvec = np.asarray(c["rvec"], float).reshape(3)
        tvec = np.asarray(c["tvec"], float).reshape(3)
        src = tuple(int(v) for v in c["image_size"])
        R = cv2.Rodrigues(rvec.reshape(3, 1))[0]
        out[bg] = {"K": scale_intrinsics(K, src, image_size).tolist(), "R": R.tolist(), "t": tvec.tolist()}
    return out


def shard_metadata(
    image_size: tuple[int, int],
    phash: str,
    split: str,
    joint_min: Iterable[float],
    joint_max: Iterable[float],
    cameras: Mapping[str, Any],
) -> dict[str, Any]:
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


def write_shards(
    plan: Plan, out_dir: Path, sp: ShardParams, phash: str
) -> tuple[dict[str, list[dict[str, Any]]], Path]:
    """Stream the images into their parts and write data/shards/{split}/part-NNNNN.parquet.

    Writes into a temporary folder beside `out_dir` and swaps it in at the end, so an interrupted
    run leaves the previous shards (or none) and never a mix. Returns the files per split and the
    finished temporary folder, which the caller completes (manifest) and swaps in (swap_in).
    """
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    # the folder goes where atomic writes put their temporary files (.dvc/tmp/atomic, named with
    # this process's id): one left by a killed run is removed here, by the next run
    remove_stale_temps(out_dir.parent, names=[out_dir.name], legacy=True)  # before the process id
    tmp = make_temp_dir(out_dir)  # with the umask's permissions (mkdtemp's are 0700)
    try:
        spool_dir = tmp / ".spool"
        spool_dir.mkdir()
        target = {
            sid: (sp_, int(pt), int(ps))
            for sid, sp_, pt, ps in plan.meta[["sample_id", "split", "part", "pos"]].itertuples(index=False)
        }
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
            raise InputError(
                plan.render_files[0].parent,
                "images",
                f"streamed {n_images} images for {len(plan.meta)} planned samples",
            )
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
                pq.write_table(
                    table,
                    dest,
                    row_group_size=sp.row_group_size,
                    compression=compression,
                    use_dictionary=[f.name for f in SCHEMA if f.name in ("background_id", "target_class")],
                    write_page_checksum=True,
                )
                files[split].append(
                    {"name": name, "rows": table.num_rows, "bytes": dest.stat().st_size, "sha256": file_sha256(dest)}
                )
                del images, table, sp_table
        shutil.rmtree(spool_dir)
        return files, tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def swap_in(tmp: Path, out_dir: Path) -> None:
    """Replace `out_dir` by the finished folder `tmp` (the old one moved aside, then removed)."""
    trash = None
    if out_dir.exists():
        trash = tmp.with_name(f".{out_dir.name}.{os.getpid()}.old_swap.tmp")  # a stale one: remove_stale_temps
        os.replace(out_dir, trash)
    os.replace(tmp, out_dir)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)


def build_manifest(
    plan: Plan, files: Mapping[str, list[dict[str, Any]]], phash: str, sp: ShardParams, label_source: str
) -> dict[str, Any]:
    """manifest.json: counts per split, per target class (and all visible instances), per target
    cell (x, y), per variant; every excluded sample with its reason; the files."""
    m = plan.meta
    man: dict[str, Any] = {"splits": {s: int((m["split"] == s).sum()) for s in SPLITS}}
    man["per_class"] = {
        s: {c: int(n) for c, n in m[m["split"] == s]["target_class"].value_counts().sort_index().items()}
        for s in SPLITS
    }
    inst: dict[str, dict[str, int]] = {s: {} for s in SPLITS}
    for split, classes, present in m[["split", "classes", "present"]].itertuples(index=False):
        for c, p in zip(classes, present):
            if p:
                inst[split][c] = inst[split].get(c, 0) + 1
    man["per_class_instances"] = {s: dict(sorted(d.items())) for s, d in inst.items()}
    cells = m["target_cell"].map(lambda c: f"{c[0]},{c[1]}")
    man["per_cell"] = {s: {k: int(n) for k, n in sorted(cells[m["split"] == s].value_counts().items())} for s in SPLITS}
    man["per_variant"] = {
        s: {str(k): int(n) for k, n in sorted(m[m["split"] == s]["variant"].value_counts().items())} for s in SPLITS
    }
    man["excluded"] = list(plan.excluded)
    man["files"] = {s: list(v) for s, v in files.items()}
    man["class_names"] = list(blocks.CLASS_NAMES)
    man["image_size"] = list(plan.image_size)
    man["labels"] = label_source
    if plan.joint_min is not None and plan.joint_max is not None:
        man["joints"] = {
            "normalisation": JOINT_NORMALISATION,
            "names": list(nico_arm.JOINT_NAMES),
            "min": [float(v) for v in plan.joint_min],
            "max": [float(v) for v in plan.joint_max],
        }
    man["params_hash"] = phash
    man["rows_per_file"], man["row_group_size"] = sp.rows_per_file, sp.row_group_size
    return man


def normalise_plan(plan: Plan, calib_dir: Path) -> None:
    """The training split's joint min/max into the plan and every row's joints_norm; the cameras
    of the backgrounds in use."""
    plan.joint_min, plan.joint_max = training_joint_range(plan.meta)
    normalise_joints(plan.meta, plan.joint_min, plan.joint_max)
    bgs = list(dict.fromkeys(plan.meta["background_id"]))
    plan.cameras = read_cameras(calib_dir, bgs, plan.image_size)
