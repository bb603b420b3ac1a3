"""tools.experiments: the studies' queued runs and their tables; end to end, the ablation's
four rows through `dvc exp run --queue` / `dvc queue start` on the 50-sample subset (one seed,
two iterations) and reports/ablation.md."""

from __future__ import annotations

import json
import re
import sys

import pytest

from core.errors import InputError
from tests.fixtures.pipeline_repo import copy_repo, dvc, quick_args, run
from tools.experiments import (
    ABLATION_ROWS,
    EVAL_METRICS,
    PAPER_PROFILE,
    TRAIN_METRICS,
    ExpResult,
    ablation_specs,
    ablation_table,
    backbone_specs,
    backbone_table,
    dvc_queue,
    mean_std,
    paper_specs,
    parse_exp_show,
)

# Two iterations are enough for the machinery; the upstream stages come from the run cache.
FAST = ("train.iterations=2", "train.log_every=1", "train.plateau_every=2", "train.checkpoint_every=2")


def _kv(spec) -> dict[str, str]:
    return dict(o.split("=", 1) for o in spec.overrides)


def test_ablation_specs_are_the_papers_four_rows_per_seed():
    specs = ablation_specs([0, 1, 2], ["subset=50"])
    assert len(specs) == 12 and len({s.name for s in specs}) == 12
    weights = {(s.row, tuple(float(_kv(s)[f"train.loss.{k}"]) for k in ("reg", "cls", "vis"))) for s in specs}
    assert weights == {("cls-only", (0, 1, 1)), ("none", (0, 0, 1)), ("both", (1, 1, 1)), ("reg-only", (1, 0, 1))}
    for s in specs:
        assert _kv(s)["train.seed"] == str(s.seed) and _kv(s)["subset"] == "50"
        assert re.fullmatch(r"abl-[a-z-]+-s\d", s.name)


def test_studies_run_in_the_papers_profile_unless_told_cpu():
    """params.yaml is the CPU profile: a study sets the paper's configuration back, -S still wins."""
    paper = _kv(paper_specs([0])[0])
    assert paper["train.backbone"] == "resnet152" and paper["train.input_size"] == "[990,540]"
    assert paper["train.visuomotor.fusion"] == "paper" and paper["train.optimizer.lr"] == "1e-05"
    assert paper["train.iterations"] == "32000" and paper["train.batch_size"] == "1" and paper["train.seed"] == "0"
    assert set(PAPER_PROFILE) <= set(paper)
    abl = _kv(ablation_specs([1])[0])
    assert abl["train.backbone"] == "resnet152" and abl["train.seed"] == "1"
    cpu = _kv(ablation_specs([0], profile="cpu")[0])
    assert "train.backbone" not in cpu and set(cpu) == {
        "train.loss.reg",
        "train.loss.cls",
        "train.loss.vis",
        "train.seed",
    }
    assert _kv(paper_specs([0], ["train.iterations=5"])[0])["train.iterations"] == "5"


def test_a_study_refuses_overrides_of_its_own_keys():
    with pytest.raises(InputError, match="train.loss.cls"):
        ablation_specs([0], ["train.loss.cls=0"])
    with pytest.raises(InputError, match="train.backbone"):
        backbone_specs([0], None, ["train.backbone=resnet18"])
    with pytest.raises(InputError, match="key=value"):
        ablation_specs([0], ["subset"])
    with pytest.raises(InputError, match="repeated"):
        ablation_specs([0, 0])
    with pytest.raises(InputError, match="resnet9"):
        backbone_specs([0], ["resnet9"])


def test_backbone_specs_train_detection_only_and_keep_overridable_defaults():
    specs = backbone_specs([0, 1], ["resnet50", "densenet121"])
    assert [s.name for s in specs] == ["bb-resnet50-s0", "bb-resnet50-s1", "bb-densenet121-s0", "bb-densenet121-s1"]
    assert all(_kv(s)["train.loss.vis"] == "0" and _kv(s)["train.iterations"] == "50000" for s in specs)
    assert _kv(backbone_specs([0], ["resnet50"], ["train.iterations=7"])[0])["train.iterations"] == "7"


def _exp(name: str, params: dict, metrics: dict, state: str = "success", ts: str = "2024-01-01T00:00:00") -> dict:
    return {
        "executor": None if state == "success" else {"state": state},
        "name": name,
        "revs": [
            {
                "rev": f"{abs(hash(name + ts)):040x}"[:40],
                "name": name,
                "data": {
                    "timestamp": ts,
                    "params": {"params.yaml": {"data": params}},
                    "metrics": {p: {"data": d} for p, d in metrics.items()},
                },
            }
        ],
    }


def _show(exps: list[dict]) -> list[dict]:
    return [
        {"rev": "workspace", "name": None, "data": {}, "experiments": None},
        {"rev": "0" * 40, "name": "main", "data": {}, "experiments": exps},
    ]


def _abl(row: str, seed: int, mse: float | None, w, **kw) -> dict:
    params = {
        "subset": 50,
        "train": {"backbone": "resnet18", "seed": seed, "loss": dict(zip(("reg", "cls", "vis"), w))},
    }
    metrics = {TRAIN_METRICS: {"train": {"loss": {"vis": 0.5, "cls": 1.25, "reg": 0.75}}}}
    if mse is not None:
        metrics[EVAL_METRICS] = {"visuomotor": {"mse": mse}, "detection": {"map50": 0.5}}
    return _exp(f"abl-{row}-s{seed}", params, metrics, **kw)


def _row(md: str, label: str) -> list[str]:
    line = next(l for l in md.splitlines() if l.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_ablation_table_mean_std_over_seeds_and_skips_unfinished_runs():
    exps = [_abl("both", s, m, (1, 1, 1)) for s, m in ((0, 0.1), (1, 0.2), (2, 0.3))]
    exps += [
        _abl("none", 0, 0.05, (0, 0, 1)),
        _abl("none", 1, 9.0, (0, 0, 1), state="failed"),
        _abl("none", 2, 9.0, (0, 0, 1), state="queued"),
        _exp("waspy-roup", {"train": {"loss": {"reg": 1, "cls": 1, "vis": 1}}}, {}),
    ]  # not a study run
    md = ablation_table(parse_exp_show(_show(exps)))
    both = _row(md, "classification + regression")
    assert both[2:5] == ["3", "0, 1, 2", "0.2000 +- 0.1000"] and both[5] == "0.0353 +- 0.00033"
    none = _row(md, "no auxiliary task")
    assert none[2:5] == ["1", "0", "0.0500 (1 run)"]
    assert _row(md, "regression only")[2:5] == ["0", "-", "-"]
    assert "visuomotor.mse" in md


def test_ablation_table_falls_back_to_training_mse_without_evaluate():
    md = ablation_table(parse_exp_show(_show([_abl("cls-only", 0, None, (0, 1, 1))])))
    assert _row(md, "classification only")[4] == "0.5000 (1 run)" and "**training** MSE" in md


def test_ablation_table_rejects_a_run_whose_weights_do_not_match_its_name():
    with pytest.raises(InputError, match="abl-both-s0"):
        ablation_table(parse_exp_show(_show([_abl("both", 0, 0.1, (0, 1, 1))])))


def test_backbone_table_has_the_papers_rows_beside_ours():
    exps = [
        _exp(
            f"bb-resnet50-s{s}",
            {"train": {"backbone": "resnet50", "seed": s}},
            {EVAL_METRICS: {"detection": {"map50": m}}},
        )
        for s, m in ((0, 0.6), (1, 0.8))
    ]
    md = backbone_table(parse_exp_show(_show(exps)))
    assert _row(md, "resnet50") == ["resnet50", "2", "0, 1", "0.7000 +- 0.1414", "Resnet50", "0.8720"]
    assert _row(md, "resnet152")[1:] == ["0", "-", "-", "Resnet152", "0.8930"]
    assert "Mobilenet128 | 0.1240" in md
    assert mean_std([]) == "-"


def _states(*pairs: tuple[str, str]) -> list[ExpResult]:
    return [ExpResult(n, "0" * 40, st, "", {}) for n, st in pairs]


def test_run_queue_waits_through_a_missing_poll_and_names_failures(monkeypatch):
    polls = iter(
        [
            _states(("a", "queued"), ("b", "queued")),  # before the start
            _states(("a", "running"), ("b", "queued")),
            _states(("b", "running")),  # a mid-commit: not listed
            _states(("a", "success"), ("b", "running")),
            _states(("a", "success"), ("b", "failed")),
        ]
    )
    monkeypatch.setattr(dvc_queue, "show", lambda cwd: next(polls))
    monkeypatch.setattr(dvc_queue.subprocess, "call", lambda *a, **k: 0)
    with pytest.raises(RuntimeError, match=r"\['b'\]"):
        dvc_queue.run_queue(2, poll_s=0)
    polls = iter([_states(("a", "queued")), _states(("a", "success"))])
    assert [e.name for e in dvc_queue.run_queue(1, poll_s=0)] == ["a"]


# ----------------------------------------------------------------------------- through DVC


@pytest.fixture(scope="module")
def study(tmp_path_factory, ci_subset):
    """A copy of the CI subset (tests/conftest.py) after queueing, running and tabulating the
    ablation (seed 0). The CI run committed first, as a project commits its dvc.lock: each queued
    run then finds the upstream stages up to date (without the lock, it restores all 33 from the
    run cache, rewriting dvc.lock after each: ~1 min a run)."""
    root = copy_repo(ci_subset, tmp_path_factory.mktemp("experiments") / "repo")
    run(root, "git", "add", "-A")
    run(root, "git", "commit", "-qm", "the CI subset's run")
    cli = [sys.executable, "-m", "tools.experiments"]
    run(root, *cli, "queue", "ablation", "--seeds", "0", *quick_args(*FAST))
    queued = dvc(root, "queue", "status").stdout
    assert queued.count("Queued") == 4, queued
    run(root, *cli, "run", "--jobs", "2", "--timeout", "1200")
    run(root, *cli, "report")
    yield root
    dvc(root, "queue", "stop", check=False)  # the idle queue workers this test started


@pytest.mark.slow
@pytest.mark.xdist_group("study")  # one process: one study
def test_exp_show_lists_every_runs_params_and_metrics(study):
    exps = {e.name: e for e in parse_exp_show(json.loads(dvc(study, "exp", "show", "--json").stdout))}
    for key, _, w in ABLATION_ROWS:
        e = exps[f"abl-{key}-s0"]
        assert e.state == "success"
        assert tuple(e.params[f"train.loss.{k}"] for k in ("reg", "cls", "vis")) == w
        assert e.params["subset"] == 50 and e.params["train.iterations"] == 2 and e.params["train.seed"] == 0
        assert isinstance(e.metrics[EVAL_METRICS]["visuomotor"]["mse"], float)
        assert e.metrics[TRAIN_METRICS]["step"] == 2


@pytest.mark.slow
@pytest.mark.xdist_group("study")  # one process: one study
def test_ablation_report_has_all_four_rows_with_numbers(study):
    md = (study / "reports/ablation.md").read_text()
    assert "visuomotor.mse" in md
    for _, label, _ in ABLATION_ROWS:
        cells = _row(md, label)
        assert cells[2] == "1" and cells[3] == "0", cells
        assert re.fullmatch(r"\d+\.\d{4} \(1 run\)", cells[4]), cells
    assert (study / "reports/backbones.md").read_text().count("| resnet") == 3
