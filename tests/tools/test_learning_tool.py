"""tools.learning: every recipe is a valid params profile that builds a model, and the report
shows images seen and images/s per row."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from core.errors import InputError
from core.params import check_params
from model.config import config_from_params
from pipeline.params import TOP
from pipeline.params.all_sections import SECTIONS, load_all_params
from tools import learning

PARAMS = load_all_params()


@pytest.mark.parametrize("name", sorted(learning.RECIPES))
def test_every_recipe_is_a_valid_params_profile(name: str) -> None:
    params = learning.apply_overrides(PARAMS, learning.RECIPES[name][1])
    merged = {k: v for s in SECTIONS for k, v in s.items()}
    checked = check_params(params, merged, TOP)
    board = checked["backgrounds"]["board"]
    config_from_params(checked["train"], vocab_size=50, image_size=(990, 540), board=board)  # raises if not


def test_cpu_v1_is_the_profile_before_issue_19() -> None:
    p = learning.apply_overrides(PARAMS, learning.CPU_V1)["train"]
    assert (p["frame"], p["input_size"], p["batch_size"], p["pyramid_levels"]) == ("image", [496, 272], 2, 5)
    assert p["visuomotor"]["reach"] == "regress"


def test_recipes_recorded_before_v8_keep_centred_crops_and_v8s_seeds_the_shift() -> None:
    def jitter(name: str) -> dict:
        return learning.apply_overrides(PARAMS, learning.RECIPES[name][1])["train"]["crop_jitter"]

    assert PARAMS["train"]["crop_jitter"]["shift"] > 0  # params.yaml is cpu-profile-v8
    assert jitter("v7-fp32") == jitter("v7-fp32-seed1") == {"scale": 0.0, "shift": 0.0}  # v7's: centred crops
    assert jitter("crop-jitter-shift-seed1") == PARAMS["train"]["crop_jitter"]
    assert jitter("v8-seed2") == PARAMS["train"]["crop_jitter"]
    assert learning.apply_overrides(PARAMS, learning.RECIPES["v8-seed2"][1])["train"]["seed"] == 2


def test_recipes_recorded_before_v10_keep_torchvisions_width_and_5400_iterations() -> None:
    def train(name: str) -> dict:
        return learning.apply_overrides(PARAMS, learning.RECIPES[name][1])["train"]

    assert (PARAMS["train"]["width"], PARAMS["train"]["iterations"]) == (32, 6600)  # params.yaml is cpu-profile-v10
    assert learning.apply_overrides(PARAMS, learning.CPU_V1)["train"]["width"] == 64
    assert (train("v9-seed1")["width"], train("v9-seed1")["iterations"]) == (64, 5400)
    assert (train("patch-stem")["width"], train("v9-short")["iterations"]) == (64, 750)
    assert (train("width32")["width"], train("width32")["iterations"]) == (32, 5400)
    assert (train("width48")["width"], train("width32-6600")["iterations"]) == (48, 6600)


def test_the_report_gives_images_seen_and_images_per_second(tmp_path: Path) -> None:
    for name, step, batch, secs, wall_from in (("a", 100, 8, 80.0, 0), ("b", 50, 2, 100.0, 0), ("c", 100, 8, 40.0, 50)):
        run = tmp_path / name
        run.mkdir()
        val = dict(samples=10, map50=0.1, mse=0.03, constant_mse=0.036, shuffled_sentence_mse=0.04)
        kinds = {"same_stack": 0.25, "same_class": 0.125, "other_class": 0.125} if name == "a" else None
        figures = {"val": {**val, "reach_success_rate": 0.1, "wrong_object_rate": 0.5, "wrong_object_kinds": kinds}}
        summary = dict(recipe=name, what="w", step=step, train={"batch_size": batch}, train_seconds=secs)
        if wall_from:  # resumed from its own state: the wall time covers steps 50-100 only
            summary["wall_from_step"] = wall_from
        (run / "summary.json").write_text(json.dumps({**summary, "figures": figures, "cpu": "X (AVX2, 2 cores)"}))
    text = learning.write_report(tmp_path).read_text()
    row_a = next(line for line in text.splitlines() if line.startswith("| a |"))
    assert "| 800 | 10.00 |" in row_a and "X (AVX2, 2 cores)" in row_a
    assert "| 0.500 | 0.250 / 0.125 / 0.125 |" in row_a  # wrong object and where the arm went
    row_b = next(line for line in text.splitlines() if line.startswith("| b |"))
    assert "| 100 | 1.00 |" in row_b
    assert "| 0.500 | – |" in row_b  # recorded before wrong_object_kinds existed
    row_c = next(line for line in text.splitlines() if line.startswith("| c |"))
    assert "| 800 | 10.00 | 0.7 min |" in row_c  # 400 images in 40 s, not 800


def test_every_recipe_gets_its_own_curve_style() -> None:
    from tools.learning.report import recipe_styles

    styles = recipe_styles(len(learning.RECIPES))
    assert len(set(styles)) == len(learning.RECIPES)
    many = recipe_styles(240)
    assert len(set(many)) == 240
    # neighbours in the list differ in hue (the old tab20 gave two shades of one hue side by side)
    assert all(a[0] != b[0] for a, b in zip(many, many[1:]))
    with pytest.raises(ValueError, match="241 recipes"):
        recipe_styles(241)


def write_curve_run(out: Path, name: str, step: int, train_seconds: float) -> None:
    """A recorded run with one loss curve (vis) to `step` and minimal validation figures."""
    run = out / name
    (run / "curves" / "train" / "loss").mkdir(parents=True)
    rows = "\n".join(f"{s}\t{1.0 / (s + 1)}" for s in range(0, step + 1, 10))
    (run / "curves" / "train" / "loss" / "vis.tsv").write_text("step\tvis\n" + rows + "\n")
    val = dict(samples=10, map50=0.1, mse=0.03, constant_mse=0.036, shuffled_sentence_mse=0.04)
    figures = {"val": {**val, "reach_success_rate": 0.1, "wrong_object_rate": 0.5}}
    summary = dict(recipe=name, what="w", step=step, train={"batch_size": 2}, train_seconds=train_seconds)
    (run / "summary.json").write_text(json.dumps({**summary, "figures": figures}))


def test_the_full_budget_curves_hold_the_longest_runs_alone(tmp_path: Path) -> None:
    for name, step in (("long-a", 100), ("long-b", 100), ("short", 50)):
        write_curve_run(tmp_path, name, step, float(step))
    from tools.learning.report import full_budget_runs

    runs = [json.loads((tmp_path / n / "summary.json").read_text()) for n in ("short", "long-a", "long-b")]
    assert [r["recipe"] for r in full_budget_runs(runs)] == ["long-a", "long-b"]
    # a budget that grew keeps the profile before it beside it; a short run stays out
    grown = [{"recipe": n, "step": s} for n, s in (("v9", 5400), ("v10", 6600), ("v9-short", 750), ("v2", 3600))]
    assert [r["recipe"] for r in full_budget_runs(grown)] == ["v9", "v10"]
    text = learning.write_report(tmp_path).read_text()
    assert (tmp_path / "curves.png").exists() and (tmp_path / "curves_full_budget.png").exists()
    assert "full budget (100 iterations)" in text
    (tmp_path / "curves_full_budget.png").unlink()
    (tmp_path / "short" / "summary.json").unlink()  # every run at one budget: the one figure says it all
    text = learning.write_report(tmp_path).read_text()
    assert not (tmp_path / "curves_full_budget.png").exists() and "full budget" not in text


def test_a_recipe_keeps_its_curve_style_in_both_figures(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import matplotlib.figure

    from evaluation import figures

    for name, step, secs in (("short", 50, 1.0), ("long-a", 100, 2.0), ("long-b", 100, 3.0)):
        write_curve_run(tmp_path, name, step, secs)
    drawn: dict[str, dict[str, tuple[str, str]]] = {}
    save = figures.save_figure

    def record_styles(fig: matplotlib.figure.Figure, path: Path) -> Path:
        lines = [ln for ax in fig.axes for ln in ax.get_lines()]
        drawn[Path(path).name] = {str(ln.get_label()): (str(ln.get_color()), str(ln.get_linestyle())) for ln in lines}
        return save(fig, path)

    monkeypatch.setattr(figures, "save_figure", record_styles)
    learning.write_report(tmp_path)
    every, full = drawn["curves.png"], drawn["curves_full_budget.png"]
    assert set(full) == {"long-a", "long-b"} and set(every) == {"short", "long-a", "long-b"}
    assert all(full[name] == every[name] for name in full)
    assert len(set(every.values())) == 3


def test_record_refuses_what_it_cannot_record(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from tools.learning.__main__ import main

    monkeypatch.chdir(tmp_path)  # nothing to record from here: the refusal comes before any read
    for seconds in ("-1", "0", "nan"):
        with pytest.raises(SystemExit) as exit_:
            main(["record", "some-run", "--train-seconds", seconds])
        assert exit_.value.code == 2
        assert f"--train-seconds: {float(seconds)}: expected the train stage's seconds, > 0" in capsys.readouterr().err
    assert main(["record", "some-run"]) == 1  # no workspace here: one line naming the file
    assert "params.yaml: file: cannot read" in capsys.readouterr().err
    from tools.learning.runs import record

    with pytest.raises(InputError, match=r"metrics.json: record some-run: missing: the run to record is"):
        record("some-run", "w", {}, PARAMS, tmp_path / "models", tmp_path / "live", tmp_path / "reports", None, None)
    assert not any(tmp_path.iterdir())
