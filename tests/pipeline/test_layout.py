"""The project's layering, checked on the imports themselves: core imports nothing of the project,
the model package only core, the data-making libraries only core; no library is a command line;
pipeline/ holds the stages alone."""

from __future__ import annotations

import ast

import pytest
import yaml

from tests.fixtures.imports import ROOT, import_closure, stage_module, stages

# package -> the project packages its import closure may reach (itself included)
ALLOWED = {
    "core": {"core"},
    "model": {"model", "core"},
    "datagen": {"datagen", "core"},
    "evaluation": {"evaluation", "model", "datagen", "core"},
}
LIBRARIES = tuple(ALLOWED)


def modules_of(package: str) -> list[str]:
    files = sorted((ROOT / package).rglob("*.py"))
    return [".".join(f.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__") for f in files]


@pytest.mark.parametrize("package", LIBRARIES)
def test_a_library_imports_only_the_packages_below_it(package):
    wrong = {}
    for module in modules_of(package):
        reached = {f.relative_to(ROOT).parts[0] for f in import_closure(module)}
        if reached - ALLOWED[package]:
            wrong[module] = sorted(reached - ALLOWED[package])
    assert not wrong, f"{package} modules reach packages above them: {wrong}"


@pytest.mark.parametrize("package", LIBRARIES)
def test_no_library_module_is_a_command_line(package):
    for f in sorted((ROOT / package).rglob("*.py")):
        tree = ast.parse(f.read_text())
        mains = [n for n in tree.body if isinstance(n, ast.If) and "__main__" in ast.unparse(n.test)]
        imports = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        assert not mains and "argparse" not in imports, (
            f"{f.relative_to(ROOT)} is a command line: it belongs in pipeline/ or tools/"
        )


def test_pipeline_holds_the_stages_and_their_params_reader_alone():
    doc = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    modules = {stage_module(s) for s in stages().values()}
    assert modules == {f"pipeline.{name}" for name in doc["stages"]}  # the module of a stage is its name
    files = {f.name for f in (ROOT / "pipeline").glob("*.py")} - {"__init__.py"}
    assert files == {f"{name}.py" for name in doc["stages"]}
    assert {p.name for p in (ROOT / "pipeline").iterdir() if p.is_dir() and p.name != "__pycache__"} == {"params"}


# where the pipeline's data lives; a stage names none of it itself: dvc.yaml passes every path
DATA_ROOTS = ("data", "models", "metrics", "reports", "inputs")
MAX_STAGE_LINES = 120


def path_literals(tree: ast.AST) -> list[str]:
    """The words of string constants that name a data path (docstrings included)."""
    texts = [n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)]
    words = [word.strip("`'\"(),.:;") for text in texts for word in text.split()]
    return [word for word in words if "/" in word and word.split("/")[0] in DATA_ROOTS]


@pytest.mark.parametrize("name", sorted(stages()))
def test_a_stage_module_is_thin_and_keeps_no_data_path(name):
    f = ROOT / "pipeline" / f"{name}.py"
    lines = f.read_text().splitlines()
    assert len(lines) <= MAX_STAGE_LINES, f"{f.relative_to(ROOT)}: {len(lines)} lines; its work belongs in a library"
    found = path_literals(ast.parse(f.read_text()))
    assert not found, f"{f.relative_to(ROOT)} names data paths of its own (dvc.yaml passes them): {found[:3]}"


def declared_paths(stage: dict) -> set[str]:
    """The deps, outs, metrics and plots of a stage, as dvc.yaml writes them."""
    paths = set()
    for key in ("deps", "outs", "metrics", "plots"):
        for entry in stage.get(key, []):
            paths.add(str(next(iter(entry)) if isinstance(entry, dict) else entry))
    return paths


@pytest.mark.parametrize("name", sorted(stages()))
def test_every_path_a_stage_command_passes_is_declared(name):
    """A path on the command line is a dep or an output of the stage (or a folder above some):
    what the stage reads or writes is what DVC tracks."""
    stage = stages()[name]
    declared = declared_paths(stage)
    words = stage["cmd"].split()
    paths = [w for w in words if w.split("/")[0] in DATA_ROOTS]
    assert paths, f"{name}: its command passes no path"
    for path in paths:
        covered = any(d == path or d.startswith(path.rstrip("/") + "/") for d in declared)
        assert covered, f"{name}: {path} is passed on its command but is neither a dep nor an output"
