"""dvc.yaml lists what each stage imports: the project-internal import closure of every stage's
module (modules under pipeline/ and model/, found statically with `ast`, imports inside functions
included) is covered by the stage's `deps`, a folder dep covering the files under it. Otherwise a
change to an imported helper would not rerun the stage."""

from __future__ import annotations

import pytest

from tests.fixtures.imports import PACKAGES, ROOT, covered, import_closure, module_file, stage_module, stages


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
        f"  {stage}: {', '.join(files)}" for stage, files in missing.items()
    )


def test_closure_follows_imports_inside_functions_and_from_package_imports():
    # model/predict.py imports model.checkpoint inside a function; pipeline/ik.py imports
    # `from datagen import robot`, whose __init__ imports the robot's modules
    closure = {f.relative_to(ROOT).as_posix() for f in import_closure("model.predict")}
    assert {"model/checkpoint.py", "model/network.py", "core/blocks.py"} <= closure
    assert "model/__init__.py" not in closure  # a docstring-only package file changes nothing
    ik = {f.relative_to(ROOT).as_posix() for f in import_closure("pipeline.ik")}
    assert {"datagen/ik/__init__.py", "datagen/ik/arm.py", "datagen/ik/mjcf.py"} <= ik


@pytest.mark.parametrize(
    "dep, ok",
    [("pipeline", True), ("pipeline/", True), ("pipeline/etr.py", True), ("pipeline/etr", False), ("model", False)],
)
def test_folder_deps_cover_their_files(dep, ok):
    assert covered(ROOT / "pipeline" / "etr.py", [dep]) is ok
