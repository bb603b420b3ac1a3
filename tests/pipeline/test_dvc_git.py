"""DVC's conventions for what git holds after a run: dvc.lock is committed (never git-ignored),
every cached stage output is git-ignored (DVC tracks it), and the uncached metrics, plots and
reports are committed on purpose (not git-ignored), so `dvc metrics diff` / `dvc plots diff`
across commits find them. Patterns only (`git check-ignore --no-index`); git state is untouched."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(
    shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs git and the project's git checkout"
)


def ignored(path: str) -> bool:
    """Whether .gitignore patterns ignore `path` as a file or as a folder."""
    return any(
        subprocess.run(["git", "check-ignore", "-q", "--no-index", p], cwd=ROOT).returncode == 0
        for p in (path, path.rstrip("/") + "/")
    )


def outputs() -> list[tuple[str, str, str, dict]]:
    """(stage, section, path, options) of every output in dvc.yaml; foreach items expanded."""
    doc = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    ids = yaml.safe_load((ROOT / "params.yaml").read_text())["backgrounds"]["ids"]
    rows = []
    for name, stage in doc["stages"].items():
        body, items = (stage["do"], ids) if "foreach" in stage else (stage, [None])
        for section in ("outs", "metrics", "plots"):
            for entry in body.get(section, []):
                path, opts = next(iter(entry.items())) if isinstance(entry, dict) else (entry, {})
                for item in items:
                    rows.append((name, section, str(path).replace("${item}", str(item)), opts or {}))
    return rows


def test_dvc_lock_is_not_git_ignored():
    assert not ignored("dvc.lock")


def test_cached_outputs_are_git_ignored():
    wrong = [f"{s}: {p}" for s, sec, p, o in outputs() if o.get("cache", True) and not ignored(p)]
    assert not wrong, f"cached outputs git would see: {wrong}"


def test_uncached_results_are_committed_on_purpose():
    # data/ is DVC's alone (DESIGN.md): an uncached out there (train's resume state) is scratch
    wrong = [
        f"{s}: {p}"
        for s, sec, p, o in outputs()
        if not o.get("cache", True) and (sec != "outs" or not p.startswith("data/")) and ignored(p)
    ]
    assert not wrong, f"uncached results that .gitignore hides: {wrong}"
