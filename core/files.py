"""Atomic writes (a temporary name, then a rename) and file hashing; the project's params file."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

PARAMS_FILE = Path("params.yaml")


# Temporary files of atomic writes. Inside a DVC project (a folder with .dvc/ above the target)
# they go to .dvc/tmp/atomic/, where neither DVC's hashing of outputs and dependencies nor git
# sees them, on the project's filesystem so that the final os.replace stays atomic; elsewhere (or
# when that folder is on another device) beside the target, hidden. Their names carry the writer's
# process id: a file whose writer is gone (killed mid-write) is removed by the next atomic write
# into the same folder and by `remove_stale_temps` (the stages call it on their output folders).
TEMP_SUBDIR = Path(".dvc") / "tmp" / "atomic"


_TEMP_NAME = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[a-z0-9_]{8}\.tmp$")  # mkstemp: 8 random


_LEGACY_TEMP_NAME = re.compile(r"^\.(?P<name>.+)\.[a-z0-9_]{8}\.tmp$")  # before the process id


def temp_dir_for(path: str | os.PathLike) -> Path:
    """Where the temporary file of an atomic write of `path` goes (see TEMP_SUBDIR)."""
    parent = Path(path).absolute().parent
    for folder in (parent, *parent.parents):
        if (folder / ".dvc").is_dir():
            tmp_dir = folder / TEMP_SUBDIR
            try:
                tmp_dir.mkdir(parents=True, exist_ok=True)
                parent.mkdir(parents=True, exist_ok=True)
                if os.stat(tmp_dir).st_dev == os.stat(parent).st_dev:
                    return tmp_dir
            except OSError:
                pass
            break
    return parent


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by someone else
        return True
    return True


def remove_stale_temps(
    folder: str | os.PathLike, names: Iterable[str] | None = None, legacy: bool = False
) -> list[Path]:
    """Delete the temporary files (and folders) of atomic writes in `folder` whose writer no longer runs; only
    those for the target file names in `names` when given; with `legacy`, also those of the
    older format without a process id (beside the target, by any writer: call it only on a
    stage's own output folder). Returns what was deleted."""
    folder = Path(folder)
    wanted = None if names is None else set(names)
    removed: list[Path] = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        m = _TEMP_NAME.match(entry.name) or (_LEGACY_TEMP_NAME.match(entry.name) if legacy else None)
        if m is None or (wanted is not None and m["name"] not in wanted):
            continue
        if "pid" in m.re.groupindex and _pid_alive(int(m["pid"])):
            continue
        try:
            if entry.is_dir(follow_symlinks=False):  # a temporary folder (the shards stage's)
                shutil.rmtree(entry.path)
            else:
                os.unlink(entry.path)
            removed.append(Path(entry.path))
        except OSError:
            pass
    return removed


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path for `path`; rename it onto `path` only if the block succeeds.

    The temporary file lives in `temp_dir_for(path)` (not inside a DVC output folder) and never
    outlives the block; one left by a killed writer is removed by the next atomic write there."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_dir = temp_dir_for(path)
    remove_stale_temps(tmp_dir)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=tmp_dir)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_parquet(path: str | os.PathLike, table: Any, **kwargs: Any) -> None:
    """Write a pyarrow Table or pandas DataFrame to Parquet atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not isinstance(table, pa.Table):
        table = pa.Table.from_pandas(table, preserve_index=False)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, **kwargs)


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
