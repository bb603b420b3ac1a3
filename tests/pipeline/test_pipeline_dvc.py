"""The whole pipeline through DVC itself on the 50-sample subset (the CI run), and what a change
of one parameter or one photo rebuilds afterwards."""

from __future__ import annotations

import json

import pandas as pd
import pytest
import yaml

from tests.fixtures.pipeline_repo import dvc

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("ci_subset")]  # builds it (tests/conftest.py)


@pytest.fixture(scope="module")
def repo(ci_subset):
    """A copy of the project after `dvc exp run` of the quick configuration (tests/conftest.py)."""
    return ci_subset


def test_every_stage_ran_and_is_up_to_date(repo):
    status = dvc(repo, "status", "--json").stdout
    assert json.loads(status) == {}, status
    stages = yaml.safe_load((repo / "dvc.lock").read_text())["stages"]
    for name in ("etr", "backgrounds", "ik", "shards", "train", "evaluate"):
        assert name in stages
    ids = yaml.safe_load((repo / "params.yaml").read_text())["backgrounds"]["ids"]
    for bg in ids:
        assert f"calibrate@{bg}" in stages and f"render@{bg}" in stages


def test_subset_flows_through(repo):
    samples = pd.read_parquet(repo / "data/etr/samples.parquet")
    assert len(samples) == 50
    rendered = pd.concat([pd.read_parquet(p, columns=["sample_id"]) for p in (repo / "data/renders").glob("*.parquet")])
    assert sorted(rendered.sample_id) == sorted(samples.sample_id)
    grid = pd.read_parquet(repo / "data/ik/grid.parquet")
    assert len(grid) == 512 * 4


def test_shards_manifest(repo):
    man = json.loads((repo / "data/shards/manifest.json").read_text())
    samples = pd.read_parquet(repo / "data/etr/samples.parquet")
    kept = man["splits"]["train"] + man["splits"]["val"]
    assert kept + len(man["excluded"]) == len(samples) == 50
    assert man["splits"]["train"] > 0 and man["splits"]["val"] > 0
    assert all(e["reason"] for e in man["excluded"])
    for key in ("per_class", "per_cell", "per_variant"):
        assert man[key]
    parts = sorted((repo / "data/shards").glob("*/part-*.parquet"))
    rows = pd.concat([pd.read_parquet(p, columns=["sample_id"]) for p in parts])
    assert rows.sample_id.is_unique and len(rows) == kept


def test_train_wrote_a_loadable_model(repo):
    from model.checkpoint import load

    model = load(repo / "models")
    assert model.step == 20
    assert len(model.class_names) == 16 and len(model.tokenizer) > 10
    metrics = json.loads((repo / "metrics/train/metrics.json").read_text())
    assert metrics, metrics


METRICS = [
    "detection.map50",
    "visuomotor.mse",
    "reach.success_rate",
    "reach.wrong_object_rate",
    "reach.mean_distance_m",
    "controls.constant_mse",
    "controls.shuffled_sentence_mse",
    "bias.pearson_r",
    "bias.pearson_p",
]


def test_evaluate_reports_every_metric(repo):
    metrics = json.loads((repo / "reports/metrics.json").read_text())
    for dotted in METRICS:
        node = metrics
        for part in dotted.split("."):
            assert part in node, f"{dotted} missing from reports/metrics.json"
            node = node[part]
        # a number, or null where it is undefined (e.g. Pearson r over a constant per-cell mAP)
        assert node is None or isinstance(node, (int, float)), (dotted, node)
    for name in ("visuomotor.mse", "controls.constant_mse", "controls.shuffled_sentence_mse", "reach.mean_distance_m"):
        section, key = name.split(".")
        assert metrics[section][key] >= 0
    html = (repo / "reports/index.html").read_text()
    assert "<img" in html and "data:image/png;base64," in html
    shown = json.loads(dvc(repo, "metrics", "show", "--json").stdout)
    assert shown, "dvc metrics show lists nothing"
