"""The design card's promise, checked from DVC's own output: after a full run on the 50-sample
subset, a change rebuilds only what depends on it.

Parameter changes are checked without running anything: `dvc status --json` names the stages the
change itself invalidates, and `dvc repro --dry --force-downstream` the stages a repro would then
run (those plus everything downstream of them). The photo replacement is a real `dvc repro`
up to the shards (the photo import reruns and writes every photo again, so only the run shows which
outputs changed), checked from its "Running stage" lines, and then `dvc status` for the stale rest."""

from __future__ import annotations

import contextlib
import json
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml

from tests.fixtures.pipeline_repo import copy_repo, dvc

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("incremental")]  # one process: one copy

DOWNSTREAM = {"shards", "train", "evaluate"}


@pytest.fixture(scope="module")
def repo(tmp_path_factory, ci_subset) -> Path:
    """A copy of the CI subset (a full `dvc exp run` of the quick configuration, tests/conftest.py),
    up to date, to change."""
    root = copy_repo(ci_subset, tmp_path_factory.mktemp("incremental") / "repo")
    assert status(root) == {}
    return root


def status(root: Path) -> dict[str, Any]:
    return json.loads(dvc(root, "status", "--json").stdout)


def ran(log: str) -> set[str]:
    """The stages a repro log says it ran or restored from the run cache."""
    return set(re.findall(r"^Running stage '([^']+)'", log, re.M)) | set(
        re.findall(r"^Stage '([^']+)' is cached - skipping run", log, re.M)
    )


def all_stages(root: Path) -> set[str]:
    return set(yaml.safe_load((root / "dvc.lock").read_text())["stages"])


def _set(params: dict, dotted: str, value: Any) -> None:
    *path, last = dotted.split(".")
    node = params
    for k in path:
        node = node[k]
    assert last in node, dotted
    node[last] = value


@contextlib.contextmanager
def changed_params(root: Path, **changes: Any) -> Iterator[None]:
    """params.yaml with some keys (dotted, '__' for '.') changed; restored afterwards."""
    path = root / "params.yaml"
    original = path.read_text()
    params = yaml.safe_load(original)
    for key, value in changes.items():
        _set(params, key.replace("__", "."), value)
    path.write_text(yaml.safe_dump(params, sort_keys=False))
    try:
        yield
    finally:
        path.write_text(original)


def planned(root: Path) -> tuple[set[str], set[str]]:
    """(stages the change invalidates, stages a repro would run), from dvc status / repro --dry."""
    direct = set(status(root))
    log = dvc(root, "repro", "--dry", "--force-downstream").stdout
    return direct, ran(log)


def _foreach(root: Path, name: str) -> set[str]:
    return {s for s in all_stages(root) if s.startswith(f"{name}@")}


# every edit of params.yaml reruns check_params (it depends on the whole file; nothing depends on it)
CHECK = {"check_params"}


def test_a_loss_weight_reruns_only_train_and_evaluate(repo):
    with changed_params(repo, train__loss__cls=0.5):
        direct, plan = planned(repo)
    assert direct == {"train"} | CHECK
    assert plan == {"train", "evaluate"} | CHECK


def test_a_render_noise_range_reruns_renders_and_what_follows(repo):
    with changed_params(repo, render__noise__scale=0.12):
        direct, plan = planned(repo)
    renders = _foreach(repo, "render")
    assert len(renders) == 15
    # shards declares render.noise itself (it checks per-sample labels against it)
    assert direct == renders | {"shards"} | CHECK
    assert plan == renders | DOWNSTREAM | CHECK
    assert not plan & ({"etr", "backgrounds", "ik"} | _foreach(repo, "calibrate"))


def test_an_ik_parameter_reruns_ik_and_what_follows_but_no_render(repo):
    with changed_params(repo, ik__hover__B=0.09):
        direct, plan = planned(repo)
    assert direct == {"ik"} | CHECK
    assert plan == {"ik"} | DOWNSTREAM | CHECK
    assert not plan & _foreach(repo, "render")


def test_one_replaced_photo_rebuilds_only_its_own_calibration_and_render(repo):
    photos = repo / "inputs/photos"
    bgs = repo / "data/backgrounds"
    for png in bgs.glob("*.png"):
        shutil.copy2(png, photos / png.name)
    (photos / "views").mkdir()
    for png in (bgs / "views").glob("*.png"):
        shutil.copy2(png, photos / "views" / png.name)
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["backgrounds"]["source"] = "inputs/photos"
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))

    # The same photos through the real-photo route: byte-identical copies, nothing to re-render.
    switched = ran(dvc(repo, "repro").stdout)
    assert "backgrounds" in switched
    assert not switched & (_foreach(repo, "render") | {"etr", "ik"} | DOWNSTREAM), switched
    assert status(repo) == {}

    # A slightly brighter bg03: still a calibratable board, but a different photo. Up to the
    # shards for real; what is then stale downstream, DVC's status says (no training needed).
    img = cv2.imread(str(photos / "bg03.png"))
    assert cv2.imwrite(str(photos / "bg03.png"), cv2.add(img, np.full_like(img, 6)))
    replaced = ran(dvc(repo, "repro", "shards").stdout)
    assert replaced == {"backgrounds", "calibrate@bg03", "render@bg03", "shards"}, replaced
    assert set(status(repo)) == {"train", "evaluate"}
