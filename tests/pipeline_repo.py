"""A throw-away copy of the project as its own git + DVC repository, for tests that run the
pipeline through DVC itself (`dvc exp run`, `dvc status`, `dvc repro --dry`)."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# The CI/quick configuration: params.yaml's pipeline on the first 50 samples with a tiny model.
QUICK = ["subset=50", "train.backbone=resnet18", "train.iterations=20", "train.input_size=[248,136]",
         "train.workers=0", "train.checkpoint_every=10", "train.log_every=5", "train.plateau_every=10",
         "train.warmup=5", "train.language.d_model=32", "train.language.ff_dim=64", "render.workers=1"]


def env() -> dict[str, str]:
    """The test's own interpreter first on PATH, so stage commands (`python -m ...`) and `dvc`
    run in this environment; git identity for the throw-away commits."""
    e = dict(os.environ)
    e["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{e.get('PATH', '')}"
    e.update(GIT_AUTHOR_NAME="test", GIT_AUTHOR_EMAIL="test@example.org",
             GIT_COMMITTER_NAME="test", GIT_COMMITTER_EMAIL="test@example.org",
             PYOPENGL_PLATFORM="egl", MUJOCO_GL="egl", DVC_NO_ANALYTICS="1")
    e.pop("PYTHONPATH", None)
    return e


def run(cwd: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(list(args), cwd=cwd, env=env(), capture_output=True, text=True)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}")
    return proc


def dvc(cwd: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    return run(cwd, sys.executable, "-m", "dvc", *args, check=check)


def make_repo(dest: Path) -> Path:
    """Copy the project's tracked and unignored files (no data/, no venv) into a new git repo."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split("\0")
    for rel in filter(None, files):
        src = ROOT / rel
        if not src.is_file() or rel == "dvc.lock":
            continue
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dest / rel)
    run(dest, "git", "init", "-q", "-b", "main")
    run(dest, "git", "add", "-A")
    run(dest, "git", "commit", "-qm", "snapshot of the project under test")
    return dest


def quick_args(*extra: str) -> list[str]:
    return [a for kv in (*QUICK, *extra) for a in ("-S", kv)]


def shared_cache(root: Path, tmp_path_factory) -> Path:
    """Point `root`'s DVC cache (config.local) at one cache per test session: a second test
    module's full quick run then restores the stages it shares with the first from DVC's run
    cache (all but `train`, `ik` and `evaluate`: DVC keeps stages with persistent or uncached
    plain outputs out of the run cache)."""
    cache = tmp_path_factory.getbasetemp() / "dvc-cache"
    dvc(root, "cache", "dir", "--local", str(cache))
    return cache
