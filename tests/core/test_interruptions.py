"""Issue 20: SIGINT and SIGTERM end a stage with one line, not a traceback; temporary files and
folders of dead writers in .dvc/tmp/atomic are removed when any stage starts; a folder written
through atomic_dir is replaced only on success; outputs get the umask's permissions."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from core import files

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_ends_a_stage_with_one_line(tmp_path, sig):
    code = textwrap.dedent(
        f"""
        import os, signal, time
        from core.cli import stage_main

        # a process started in the background by a non-interactive shell (CI, `cmd &`) inherits
        # SIGINT ignored; Python's own handler is what a user's terminal gives it
        signal.signal(signal.SIGINT, signal.default_int_handler)
        from core.files import write_text

        def main():
            with open("started", "w"):
                pass
            write_text("out.txt", "new")
            os.kill(os.getpid(), {int(sig)})
            time.sleep(30)

        stage_main("demo", main)
        """
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 128 + int(sig), r.stderr
    assert r.stderr.splitlines() == [
        f"[demo] stopped by {sig.name}: the writes it completed are kept, none is left half-written"
    ]
    assert (tmp_path / "out.txt").read_text() == "new"


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stage_start_sweeps_temps_of_dead_writers(tmp_path, monkeypatch):
    (tmp_path / ".dvc").mkdir()
    atomic = tmp_path / files.TEMP_SUBDIR
    atomic.mkdir(parents=True)
    dead, alive = _dead_pid(), os.getpid()
    (atomic / f".shards.{dead}.abcd1234.tmp").mkdir()
    (atomic / f".shards.{dead}.abcd1234.tmp" / "part-00000.parquet").write_bytes(b"x" * 100)
    (atomic / f".model.pt.{dead}.zz99_x00.tmp").write_bytes(b"x")
    (atomic / f".mine.{alive}.abcd1234.tmp").write_bytes(b"x")
    sub = tmp_path / "sub"
    sub.mkdir()
    monkeypatch.chdir(sub)
    removed = files.sweep_stale_temps()
    assert sorted(p.name for p in removed) == [f".model.pt.{dead}.zz99_x00.tmp", f".shards.{dead}.abcd1234.tmp"]
    assert [p.name for p in atomic.iterdir()] == [f".mine.{alive}.abcd1234.tmp"]
    assert files.sweep_stale_temps(Path("/")) == []  # outside a DVC project: nothing


def test_stage_main_sweeps_at_start(tmp_path, monkeypatch):
    from core.cli import stage_main

    (tmp_path / ".dvc").mkdir()
    atomic = tmp_path / files.TEMP_SUBDIR
    atomic.mkdir(parents=True)
    stale = atomic / f".shards.{_dead_pid()}.abcd1234.tmp"
    stale.mkdir()
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        stage_main("demo", lambda: 0)
    assert e.value.code == 0 and not stale.exists()


def test_atomic_dir_replaces_only_on_success(tmp_path):
    (tmp_path / ".dvc").mkdir()
    target = tmp_path / "metrics" / "train"
    target.mkdir(parents=True)
    (target / "metrics.json").write_text("committed")
    with pytest.raises(KeyboardInterrupt):
        with files.atomic_dir(target, start_from=target) as tmp:
            assert (tmp / "metrics.json").read_text() == "committed"  # a copy to continue from
            (tmp / "metrics.json").write_text("half")
            raise KeyboardInterrupt
    assert (target / "metrics.json").read_text() == "committed"
    assert list((tmp_path / files.TEMP_SUBDIR).iterdir()) == []
    with files.atomic_dir(target) as tmp:
        assert list(tmp.iterdir()) == []
        (tmp / "plots").mkdir()
        (tmp / "metrics.json").write_text("new")
    assert sorted(p.name for p in target.iterdir()) == ["metrics.json", "plots"]
    assert (target / "metrics.json").read_text() == "new"
    assert list((tmp_path / files.TEMP_SUBDIR).iterdir()) == []


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_outputs_get_the_umask_permissions(tmp_path, umask):
    (tmp_path / ".dvc").mkdir()
    old = os.umask(umask)
    try:
        files.write_text(tmp_path / "reports" / "metrics.json", "{}")
        files.write_bytes(tmp_path / "plain.bin", b"x")  # outside .dvc's tree rules: same
        with files.atomic_dir(tmp_path / "folder") as tmp:
            (tmp / "a").write_text("a")
    finally:
        os.umask(old)
    assert (tmp_path / "reports" / "metrics.json").stat().st_mode & 0o777 == 0o666 & ~umask
    assert (tmp_path / "plain.bin").stat().st_mode & 0o777 == 0o666 & ~umask
    assert (tmp_path / "folder").stat().st_mode & 0o777 == 0o777 & ~umask


def test_publish_dir_replaces_the_target_by_a_copy_at_once(tmp_path, monkeypatch):
    (tmp_path / ".dvc").mkdir()
    live, target = tmp_path / "data" / "train" / "live", tmp_path / "metrics" / "train"
    (live / "plots" / "metrics").mkdir(parents=True)
    (live / "metrics.json").write_text("run 2")
    (live / "plots" / "metrics" / "loss.tsv").write_text("step\tloss\n1\t0.5\n")
    (target / "plots" / "metrics").mkdir(parents=True)
    (target / "metrics.json").write_text("run 1")
    (target / "plots" / "metrics" / "old.tsv").write_text("step\told\n")

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(files, "replace_dir", killed)
    with pytest.raises(KeyboardInterrupt):
        files.publish_dir(live, target)
    assert (target / "metrics.json").read_text() == "run 1"  # the committed curves, untouched
    monkeypatch.undo()
    files.publish_dir(live, target)
    assert (target / "metrics.json").read_text() == "run 2"
    assert sorted(p.name for p in (target / "plots" / "metrics").iterdir()) == ["loss.tsv"]
    assert (live / "metrics.json").read_text() == "run 2"  # the source stays (the resume state)
    assert list((tmp_path / files.TEMP_SUBDIR).iterdir()) == []
    with pytest.raises(FileNotFoundError):
        files.publish_dir(tmp_path / "nothing", target)
