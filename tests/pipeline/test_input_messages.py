"""What a new user's bad input is told, and where: short error lines that quote the start of long
values, a too-long command caught by `etr` (the first stage that sees it, not `train`), and a
photo without a board named by the user's own file in inputs/photos/."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.board import Board
from core.errors import InputError, quote
from datagen.backgrounds.photos import import_photos
from datagen.calibration import Intrinsics
from datagen.calibration.photos import calibrate_background
from datagen.etr.treebank import read_treebank
from pipeline.etr import run as etr_run
from pipeline.params.all_sections import load_all_params
from tests.fixtures.treebank import COMMANDS, write_tree

REPO = Path(__file__).resolve().parents[2]
PARAMS = load_all_params(REPO / "params.yaml")
LONG = " ".join(["pick up the red cube"] * 250)  # 1,250 words, 5,249 characters


def test_quote_cuts_long_values():
    assert quote("the red cube") == "'the red cube'"
    q = quote(LONG)
    assert q.startswith("'pick up the red cube pick") and q.endswith(f"... ({len(LONG):,} characters)")
    assert len(q) < 120


def test_input_error_lines_stay_short_and_keep_their_end():
    e = InputError("data/shards/train", f"sentence {LONG}", f"too long: {LONG}; raise train.language.max_tokens")
    line = str(e)
    assert len(line) < 600 and "\n" not in line
    assert line.startswith("data/shards/train: sentence pick up") and line.endswith("raise train.language.max_tokens")
    assert "characters ...]" in line
    assert e.reason.endswith("max_tokens") and len(e.reason) > 5000  # the attributes keep everything
    assert str(InputError("f.xml", "line 3", "malformed")) == "f.xml: line 3: malformed"


def test_etr_discards_a_command_longer_than_max_words(tmp_path):
    cmds = COMMANDS.replace("</commands>", f'<command id="77" sceneId="6" text="{LONG}"/></commands>')
    folder = write_tree(tmp_path / "etr", commands_xml=cmds)
    tb = read_treebank(folder, max_words=64)
    assert 77 not in tb.commands and 9014 in tb.commands
    (reason,) = [d.reason for d in tb.discarded if d.id == "77"]
    assert reason.startswith("1250 words, more than etr.max_words = 64: 'pick up the red cube")
    assert len(reason) < 150 and f"({len(LONG):,} characters)" in reason
    assert 77 in read_treebank(folder, max_words=None).commands  # 0/None: any length
    # the stage reads etr.max_words and lists the command in discarded.csv
    params = copy.deepcopy(PARAMS)
    params["etr"].update(source=str(folder), max_words=64)
    params["subset"] = 0
    tables = etr_run(params, out=tmp_path / "out")
    assert 77 not in set(tables["commands"].command_id)
    csv = (tmp_path / "out" / "discarded.csv").read_text()
    assert "more than etr.max_words = 64" in csv and max(map(len, csv.splitlines())) < 250
    assert PARAMS["etr"]["max_words"] <= PARAMS["train"]["language"]["max_tokens"]


def test_backgrounds_record_where_each_photo_came_from(tmp_path):
    src, out = tmp_path / "inputs" / "photos", tmp_path / "out"
    src.mkdir(parents=True)
    for name in ("a.png", "b.jpg"):
        cv2.imwrite(str(src / name), np.full((1080, 1920, 3), 128, np.uint8))
    import_photos(src, ["a", "b"], out)
    assert json.loads((out / "sources.json").read_text()) == {"a": str(src / "a.png"), "b": str(src / "b.jpg")}


def test_photo_without_a_board_names_the_users_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    bg = Path("data/backgrounds")
    bg.mkdir(parents=True)
    cv2.imwrite(str(bg / "bg03.png"), np.full((1080, 1920, 3), 200, np.uint8))  # no board in it
    board = Board.from_params(PARAMS["backgrounds"]["board"])
    K = np.array([[1400.0, 0, 960], [0, 1400, 540], [0, 0, 1]])
    intr = Intrinsics(K, np.zeros(5), float("nan"), [], {}, [])
    with pytest.raises(InputError) as e:  # synthetic (no sources.json): the copy is the photo
        calibrate_background("bg03", intr, board, PARAMS["calibrate"], bg, Path("data/calibration"))
    assert e.value.file == "data/backgrounds/bg03.png" and "not found" in e.value.reason
    (bg / "sources.json").write_text(json.dumps({"bg03": "inputs/photos/bg03.jpg"}))
    with pytest.raises(InputError) as e:
        calibrate_background("bg03", intr, board, PARAMS["calibrate"], bg, Path("data/calibration"))
    assert str(e.value).startswith("inputs/photos/bg03.jpg (copied to data/backgrounds/bg03.png): checkerboard")
