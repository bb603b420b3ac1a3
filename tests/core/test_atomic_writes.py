"""Atomic writes: no temporary file outlives a run, nor lives where DVC hashes it. A writer killed
with SIGKILL mid-write leaves its temporary file in .dvc/tmp/atomic/ (not in the output folder),
and the next write removes it; `dvc status` is clean after the rerun."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from core.files import TEMP_SUBDIR, atomic_path, remove_stale_temps, temp_dir_for, write_bytes
from tests.fixtures.pipeline_repo import dvc, env, run

WRITER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from core.files import atomic_path
    target = Path(sys.argv[1])
    with atomic_path(target) as tmp:
        with open(tmp, "wb") as f:
            f.write(b"half a file" * 1000)
            f.flush()
            if len(sys.argv) > 2:  # announce the temporary file and our pid, then hang mid-write
                Path(sys.argv[2]).write_text(f"{tmp}\\n")
                time.sleep(120)
        tmp.write_bytes(b"done")
""")


def _killed_mid_write(target: Path, tmp_path: Path) -> Path:
    """Run WRITER on `target`, SIGKILL it mid-write; returns the temporary file it was writing."""
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    ready = tmp_path / "ready.txt"
    ready.unlink(missing_ok=True)
    proc = subprocess.Popen([sys.executable, str(script), str(target), str(ready)], env=env())
    try:
        for _ in range(600):
            if ready.is_file() and ready.read_text().endswith("\n"):
                break
            if proc.poll() is not None:
                raise AssertionError(f"writer exited early ({proc.returncode})")
            time.sleep(0.05)
        else:
            raise AssertionError("writer never reached the middle of its write")
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    return Path(ready.read_text().strip())


def test_temporary_files_go_to_dvc_tmp_inside_a_dvc_project(tmp_path):
    (tmp_path / ".dvc").mkdir()
    target = tmp_path / "data" / "renders" / "bg00.parquet"
    assert temp_dir_for(target) == tmp_path / TEMP_SUBDIR
    with atomic_path(target) as tmp:
        assert tmp.parent == tmp_path / TEMP_SUBDIR and tmp.name.startswith(f".bg00.parquet.{os.getpid()}.")
        tmp.write_bytes(b"x")
        assert list(target.parent.iterdir()) == []  # nothing in the output folder mid-write
    assert target.read_bytes() == b"x" and list((tmp_path / TEMP_SUBDIR).iterdir()) == []


def test_killed_writer_leaves_nothing_in_the_output_folder(tmp_path):
    (tmp_path / ".dvc").mkdir()
    out = tmp_path / "data" / "renders"
    stray = _killed_mid_write(out / "bg00.parquet", tmp_path)
    assert stray.is_file() and stray.parent == tmp_path / TEMP_SUBDIR
    assert list(out.iterdir()) == []  # the DVC output folder holds no trace of the killed write
    write_bytes(out / "bg01.parquet", b"next")  # the next atomic write removes the dead writer's file
    assert not stray.exists() and sorted(p.name for p in out.iterdir()) == ["bg01.parquet"]


def test_killed_writer_outside_a_dvc_project_is_cleaned_beside_the_target(tmp_path):
    out = tmp_path / "plain"
    stray = _killed_mid_write(out / "x.json", tmp_path)
    assert stray.parent == out and stray.name.startswith(".x.json.")
    assert remove_stale_temps(out, ["other.json"]) == []  # only the named targets' files
    assert remove_stale_temps(out, ["x.json"]) == [stray] and list(out.iterdir()) == []


def test_live_writers_and_foreign_files_are_kept(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    legacy = out / ".bg03.parquet.k3j_h5g6.tmp"  # the format before the process id: a killed run's
    legacy.write_bytes(b"old")
    mine = out / f".a.json.{os.getpid()}.abcdefgh.tmp"  # a live writer (this process)
    mine.write_bytes(b"live")
    other = out / ".notes.tmp"
    other.write_bytes(b"user's")
    assert remove_stale_temps(out) == []  # legacy names only on request
    assert remove_stale_temps(out, legacy=True) == [legacy]
    assert mine.exists() and other.exists()


def test_stage_killed_mid_write_then_rerun_leaves_dvc_status_clean(tmp_path):
    """A two-stage DVC project: `make` writes out/a.bin (atomic_path), `use` depends on the folder
    out/ (as shards on data/renders). `make` is killed mid-write; the rerun completes and
    `dvc status` reports nothing changed."""
    root = tmp_path / "repo"
    root.mkdir()
    (root / "writer.py").write_text(WRITER)
    (root / "use.py").write_text(
        "import pathlib; pathlib.Path('sum.txt').write_text("
        "str(sorted(p.name for p in pathlib.Path('out').iterdir())))\n"
    )
    ready = tmp_path / "ready.txt"
    (root / "dvc.yaml").write_text(
        textwrap.dedent("""
        stages:
          make:
            cmd: python writer.py out/a.bin ${hang}
            deps: [writer.py]
            params: [hang]
            outs: [out/a.bin]
          use:
            cmd: python use.py
            deps: [use.py, out]
            outs: [sum.txt]
    """)
    )
    (root / "params.yaml").write_text("hang: ''\n")
    run(root, "git", "init", "-q", "-b", "main")
    dvc(root, "init", "-q")
    dvc(root, "repro")
    assert dvc(root, "status").stdout.strip().endswith("up to date.")
    # rerun `make` with a hang, kill its process mid-write
    (root / "params.yaml").write_text(f"hang: {ready}\n")
    (root / "writer.py").write_text(WRITER + "\n# changed\n")
    proc = subprocess.Popen(
        [sys.executable, "-m", "dvc", "repro", "make"],
        cwd=root,
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    for _ in range(1200):
        if ready.is_file() and ready.read_text().endswith("\n"):
            break
        time.sleep(0.05)
    else:
        proc.kill()
        raise AssertionError("the stage never reached the middle of its write:\n" + proc.communicate()[0])
    stray = Path(ready.read_text().strip())
    writer_pid = int(stray.name.split(".")[-3])
    os.kill(writer_pid, signal.SIGKILL)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode != 0, out
    assert list((root / "out").glob(".*.tmp")) == []  # nothing stray where `use` hashes its dependency
    (root / "params.yaml").write_text("hang: ''\n")
    dvc(root, "repro")
    status = dvc(root, "status").stdout
    assert status.strip().endswith("up to date."), status
    assert not stray.exists()  # the rerun's write removed the killed writer's temporary file
    assert sorted(p.name for p in (root / "out").iterdir()) == [".gitignore", "a.bin"]  # DVC's own .gitignore


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_shards_temp_folders_of_a_killed_run_are_removed_by_the_next(tmp_path):
    """`shards` builds its new folder in .dvc/tmp/atomic/ under its process id; the folder of a
    killed run (and one left beside data/shards by the older code) goes at the next run."""
    from tests.fixtures.shards import fixture_params, make_inputs, run_stage

    (tmp_path / ".dvc").mkdir()
    dirs = make_inputs(tmp_path / "data")
    atomic = tmp_path / TEMP_SUBDIR
    stale = atomic / f".shards.{_dead_pid()}.abcd1234.tmp"
    legacy = tmp_path / "data" / ".shards.abcd1234.tmp"
    for folder in (stale, legacy):
        (folder / "train").mkdir(parents=True)
        (folder / "train" / "part-00000.parquet").write_bytes(b"half a shard" * 1000)
    run_stage(dirs, fixture_params())
    assert not stale.exists() and not legacy.exists()
    assert sorted(atomic.iterdir()) == []  # nor anything of this run
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == ["calibration", "etr", "ik", "renders", "shards"]
    run_stage(dirs, fixture_params())  # a rerun swaps the old folder out and leaves no trash
    assert sorted(atomic.iterdir()) == []
