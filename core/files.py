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
        if tmp_path.is_file():  # mkstemp makes it 0600: outputs get the usual permissions
            os.chmod(tmp_path, 0o666 & ~current_umask())
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


def current_umask() -> int:
    """The process's umask (read by setting it and putting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def make_temp_dir(target: str | os.PathLike) -> Path:
    """A new temporary folder for the atomic write of the folder `target` (in `temp_dir_for`,
    named with this process's id so that `remove_stale_temps` removes it once its writer is
    gone), with the usual permissions (mkdtemp makes it 0700)."""
    target = Path(target)
    tmp_root = temp_dir_for(target)
    remove_stale_temps(tmp_root)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.{os.getpid()}.", suffix=".tmp", dir=tmp_root))
    os.chmod(tmp, 0o777 & ~current_umask())
    return tmp


def replace_dir(tmp: str | os.PathLike, target: str | os.PathLike) -> None:
    """Put the folder `tmp` in place of the folder `target` (which may not exist): two renames,
    the old folder first moved aside under a temporary name (removed after, or by
    `remove_stale_temps` if this process dies in between)."""
    tmp, target = Path(tmp), Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    trash = None
    if target.exists():
        trash = tmp.with_name(f".{target.name}.{os.getpid()}.old_swap.tmp")
        if trash.exists():
            shutil.rmtree(trash)
        os.replace(target, trash)
    os.replace(tmp, target)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)


@contextlib.contextmanager
def atomic_dir(target: str | os.PathLike, start_from: str | os.PathLike | None = None) -> Iterator[Path]:
    """Yield a temporary folder that replaces the folder `target` only if the block succeeds;
    an exception, Ctrl-C or kill leaves `target` as it was. With `start_from` (an existing
    folder, e.g. `target` itself or a resume state's copy) the temporary folder starts as a copy
    of it, so that a writer can continue what is there."""
    tmp = make_temp_dir(target)
    try:
        if start_from is not None and Path(start_from).is_dir():
            shutil.copytree(start_from, tmp, dirs_exist_ok=True)
        yield tmp
        replace_dir(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def publish_dir(src: str | os.PathLike, target: str | os.PathLike) -> None:
    """Replace the folder `target` by a copy of the folder `src` at once (a copy into a temporary
    folder, then replace_dir): an interruption leaves `target` as it was. The train stage logs
    into its resume state (data/train/live) and publishes the finished curves to metrics/train
    this way, so that an interrupted or failed run never touches the committed ones."""
    src = Path(src)
    if not src.is_dir():
        raise FileNotFoundError(f"{src}: no such folder to publish")
    with atomic_dir(target, start_from=src):
        pass


def sweep_stale_temps(start: str | os.PathLike = ".") -> list[Path]:
    """Remove the temporary files and folders of dead writers in the DVC project's
    .dvc/tmp/atomic above `start` (nothing outside a DVC project); returns what was removed.
    Every stage calls it when it starts (core.cli.stage_main)."""
    here = Path(start).absolute()
    for folder in (here, *here.parents):
        if (folder / ".dvc").is_dir():
            return remove_stale_temps(folder / TEMP_SUBDIR)
    return []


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
