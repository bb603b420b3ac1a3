"""dvc.yaml lists what each stage imports: the project-internal import closure of every stage's
module (modules under pipeline/ and model/, found statically with `ast`, imports inside functions
included) is covered by the stage's `deps`, a folder dep covering the files under it. Otherwise a
change to an imported helper would not rerun the stage."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "model")
CMD_MODULE = re.compile(r"\bpython3?\s+-m\s+([\w.]+)")


def stages() -> dict[str, dict]:
    """Every stage of dvc.yaml by name; a foreach/matrix stage contributes its `do` body."""
    doc = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    return {name: body.get("do", body) for name, body in doc["stages"].items()}


def module_file(module: str) -> Path | None:
    """The project file of a dotted module name, or None if it is not a project module."""
    if module.split(".")[0] not in PACKAGES:
        return None
    base = ROOT.joinpath(*module.split("."))
    for f in (base.with_suffix(".py"), base / "__init__.py"):
        if f.is_file():
            return f
    return None


def _package_of(file: Path) -> str:
    """The package a file belongs to (for a package's __init__.py: that package)."""
    return ".".join(file.relative_to(ROOT).parts[:-1])


def imported_modules(file: Path) -> set[str]:
    """Dotted names this file imports anywhere (module level or inside functions); for
    `from a import b` both `a` and `a.b` (b may be a submodule); relative imports resolved."""
    tree = ast.parse(file.read_text(), str(file))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                pkg = _package_of(file).split(".")
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
    return names


def _needs_init(init: Path) -> bool:
    """A package __init__ counts only if it holds code: a docstring alone changes nothing."""
    body = ast.parse(init.read_text()).body
    return any(not (isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)) for n in body)


def import_closure(module: str) -> set[Path]:
    """Project files reached from `module` by imports (packages' non-trivial __init__ included)."""
    start = module_file(module)
    assert start is not None, f"{module} is not a project module"
    seen: set[Path] = set()
    todo = [start]
    while todo:
        f = todo.pop()
        if f in seen:
            continue
        seen.add(f)
        for name in imported_modules(f):
            parts = name.split(".")
            for k in range(1, len(parts) + 1):  # importing a.b.c runs a/__init__ and a/b/__init__ too
                g = module_file(".".join(parts[:k]))
                if g is not None and (g.name != "__init__.py" or _needs_init(g)):
                    todo.append(g)
    return seen


def covered(file: Path, deps: list[str]) -> bool:
    rel = file.relative_to(ROOT).as_posix()
    return any(rel == d or rel.startswith(d.rstrip("/") + "/") for d in deps)


def stage_module(stage: dict) -> str | None:
    m = CMD_MODULE.search(str(stage.get("cmd", "")))
    return m.group(1) if m else None


def missing_deps() -> dict[str, list[str]]:
    """Per stage, the files of its import closure that its deps do not cover."""
    out = {}
    for name, stage in stages().items():
        module = stage_module(stage)
        if module is None or module_file(module) is None:
            continue
        deps = [str(next(iter(d))) if isinstance(d, dict) else str(d) for d in stage.get("deps", [])]
        lacking = sorted(f.relative_to(ROOT).as_posix() for f in import_closure(module) if not covered(f, deps))
        if lacking:
            out[name] = lacking
    return out


def test_every_stage_runs_a_project_module():
    for name, stage in stages().items():
        module = stage_module(stage)
        assert module and module_file(module), f"stage {name}: cmd {stage.get('cmd')!r} runs no module of {PACKAGES}"


def test_deps_cover_the_import_closure_of_every_stage():
    missing = missing_deps()
    assert not missing, "dvc.yaml deps lack files the stage imports:\n" + "\n".join(
        f"  {stage}: {', '.join(files)}" for stage, files in missing.items())


def test_closure_follows_imports_inside_functions_and_from_package_imports():
    # model/predict.py imports pipeline.etr_language inside a function and `from pipeline import nico_arm`
    closure = {f.relative_to(ROOT).as_posix() for f in import_closure("model.predict")}
    assert {"pipeline/etr_language.py", "pipeline/etr_format.py", "pipeline/nico_arm.py"} <= closure
    assert "pipeline/__init__.py" not in closure  # a docstring-only package file changes nothing


@pytest.mark.parametrize("dep, ok", [("pipeline", True), ("pipeline/", True), ("pipeline/etr.py", True),
                                     ("pipeline/etr", False), ("model", False)])
def test_folder_deps_cover_their_files(dep, ok):
    assert covered(ROOT / "pipeline" / "etr.py", [dep]) is ok
