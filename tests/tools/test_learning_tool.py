"""tools.learning: every recipe is a valid params profile that builds a model, and the report
shows images seen and images/s per row."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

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


def test_the_report_gives_images_seen_and_images_per_second(tmp_path: Path) -> None:
    for name, step, batch, secs in (("a", 100, 8, 80.0), ("b", 50, 2, 100.0)):
        run = tmp_path / name
        run.mkdir()
        val = dict(samples=10, map50=0.1, mse=0.03, constant_mse=0.036, shuffled_sentence_mse=0.04)
        figures = {"val": {**val, "reach_success_rate": 0.1, "wrong_object_rate": 0.5}}
        summary = dict(recipe=name, what="w", step=step, train={"batch_size": batch}, train_seconds=secs)
        (run / "summary.json").write_text(json.dumps({**summary, "figures": figures, "cpu": "X (AVX2, 2 cores)"}))
    text = learning.write_report(tmp_path).read_text()
    row_a = next(line for line in text.splitlines() if line.startswith("| a |"))
    assert "| 800 | 10.00 |" in row_a and "X (AVX2, 2 cores)" in row_a
    row_b = next(line for line in text.splitlines() if line.startswith("| b |"))
    assert "| 100 | 1.00 |" in row_b
