"""Issue 20 in a throw-away copy of the project: DVC's hashes of the code folders a stage depends
on ignore the bytecode Python writes beside them (.dvcignore), so importing the code calls no
stage changed; and the `check_params` stage (dvc.yaml's, alone in the copy) stops `dvc repro`
on a key no other stage reads."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.fixtures.pipeline_repo import ROOT, dvc, env, run

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="needs git")


def code_folders() -> list[str]:
    """The folders that dvc.yaml's stages depend on and that hold Python code."""
    stages = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]
    folders = set()
    for stage in stages.values():
        for dep in stage.get("do", stage).get("deps", []):
            dep = str(next(iter(dep)) if isinstance(dep, dict) else dep)
            if (ROOT / dep).is_dir() and any((ROOT / dep).rglob("*.py")):
                folders.add(dep)
    return sorted(folders)


def _copy(dest: Path, rels: list[str]) -> None:
    for rel in [".dvcignore", ".gitignore", ".dvc/config", ".dvc/.gitignore", *rels]:
        src = ROOT / rel
        if src.is_dir():
            shutil.copytree(src, dest / rel, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        elif src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    run(dest, "git", "init", "-q", "-b", "main")


def test_bytecode_beside_the_code_changes_no_dvc_hash(tmp_path):
    folders = code_folders()
    assert {"datagen/etr", "model/training", "evaluation"} <= set(folders)
    _copy(tmp_path, folders)
    stage = {"cmd": f"{Path(sys.executable).name} -c pass", "deps": folders}
    (tmp_path / "dvc.yaml").write_text(yaml.safe_dump({"stages": {"code": stage}}))
    dvc(tmp_path, "repro", "-q")
    e = {k: v for k, v in env().items() if k != "PYTHONDONTWRITEBYTECODE"}
    subprocess.run([sys.executable, "-m", "compileall", "-q", *folders], cwd=tmp_path, env=e, check=True)
    assert any((tmp_path / "datagen" / "etr").rglob("__pycache__/*.pyc"))
    status = dvc(tmp_path, "status", "--json").stdout.strip()
    assert status in ("{}", ""), f"dvc status calls bytecode a change: {status}"
    assert dvc(tmp_path, "check-ignore", "datagen/etr/__pycache__/x.cpython-312.pyc", check=False).returncode == 0


def test_params_stage_stops_repro_on_a_key_no_stage_reads(tmp_path):
    rels = ["params.yaml", "pipeline", "core", "model/config.py", "model/__init__.py"]
    _copy(tmp_path, rels)
    stage = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]["check_params"]
    (tmp_path / "dvc.yaml").write_text(yaml.safe_dump({"stages": {"check_params": stage}}))
    out = dvc(tmp_path, "repro", "check_params")
    assert "checked every key of params.yaml" in out.stderr + out.stdout
    with open(tmp_path / "params.yaml", "a") as f:
        f.write("epochs: 10\n")
    r = dvc(tmp_path, "repro", "check_params", check=False)
    assert r.returncode != 0
    assert "[check_params] params.yaml: epochs: unknown key" in r.stdout + r.stderr
    assert "Traceback" not in r.stdout + r.stderr
