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
