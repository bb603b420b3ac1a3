"""Shared helpers: seeded randomness, atomic writes, the board geometry, the pose noise."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from core.blocks import CLASS_NAMES, class_name
from core.board import Board
from core.errors import InputError
from core.files import atomic_path, write_json
from core.noise import block_noise
from core.rng import rng_for
from pipeline.params.all_sections import load_all_params
from tests.fixtures.project import NOISE


def test_rng_for_depends_only_on_seed_and_keys():
    a = rng_for(1, "render", "L00001_bg00_v1").random(4)
    b = rng_for(1, "render", "L00001_bg00_v1").random(4)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, rng_for(2, "render", "L00001_bg00_v1").random(4))
    assert not np.array_equal(a, rng_for(1, "render", "L00001_bg00_v2").random(4))
    # stable across processes (no hash randomisation)
    code = "from core.rng import rng_for; print(rng_for(1, 'render', 'L00001_bg00_v1').random())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert float(out.stdout) == a[0]


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.json"
    write_json(target, {"a": 1})
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert target.read_text().strip() == '{\n  "a": 1\n}'
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_input_error_names_file_element_reason():
    e = InputError("data/x.xml", "line 3", "malformed")
    assert str(e) == "data/x.xml: line 3: malformed" and e.file == "data/x.xml"


def test_board_from_params_and_frames():
    board = Board.from_params(load_all_params()["backgrounds"]["board"])
    assert board.pattern_size == (7, 7)
    corners = board.inner_corners()
    assert corners.shape == (49, 3)
    assert np.allclose(corners[1] - corners[0], [board.square_size, 0, 0])  # index = row * 7 + col
    assert np.allclose(corners[7] - corners[0], [0, board.square_size, 0])
    c = board.cell_centre(0, 0, 0)
    assert np.allclose(c, [board.square_size / 2, board.square_size / 2, board.block_size / 2])
    assert board.cell_centre([0, 7], [0, 7], [0, 3]).shape == (2, 3)
    # grid x grows to the robot's left (+y torso), grid y towards the robot (-x torso)
    p0, px, py = board.to_torso(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float))
    assert np.allclose(px - p0, [0, 1, 0]) and np.allclose(py - p0, [-1, 0, 0])
    T = board.board_to_torso()
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.isclose(np.linalg.det(T[:3, :3]), 1)


def test_board_has_no_defaults_and_its_schema_rejects_unknown_keys():
    with pytest.raises(TypeError):
        Board()  # params.yaml is the one source of the board (it once drifted from a default here)
    from core.params import ParamsError
    from pipeline.params.backgrounds import BOARD as BOARD_SCHEMA

    with pytest.raises(ParamsError, match="backgrounds.board.sqare_size: unknown key; did you mean square_size"):
        BOARD_SCHEMA.check({"squares": 8, "sqare_size": 0.03}, "backgrounds.board")


def test_class_names():
    assert len(CLASS_NAMES) == 16 and CLASS_NAMES[0] == "cube_blue" and CLASS_NAMES[8] == "pyramid_blue"
    assert class_name("prism", "white") == "pyramid_white"
    with pytest.raises(ValueError):
        class_name("sphere", "red")


def test_block_noise_ranges_and_clean_variant():
    r = NOISE
    clean = block_noise(0, "s", 0, 5, r)
    assert np.all(clean.scale == 1) and not clean.rotation.any() and not clean.displacement.any()
    n = block_noise(0, "s", 2, 2000, r)
    assert np.abs(n.scale - 1).max() <= 0.1 and np.abs(n.scale - 1).max() > 0.09
    assert np.abs(np.rad2deg(n.rotation[:, :2])).max() <= 6 and np.abs(np.rad2deg(n.rotation[:, 2])).max() <= 10
    assert np.abs(n.displacement).max() <= 0.01
    again = block_noise(0, "s", 2, 2000, r)
    assert np.array_equal(n.displacement, again.displacement)


def test_an_input_error_is_one_line_whatever_the_input_holds():
    """A key or value read from a file may hold line breaks (hypothesis found `{"\\n": 0}` as a
    params section): the message writes them as \\n, the attributes keep them."""
    e = InputError("params.yaml", "backgrounds.\n", "unknown key\r\nexpected one of ...")
    assert str(e) == "params.yaml: backgrounds.\\n: unknown key\\r\\nexpected one of ..."
    assert e.element == "backgrounds.\n"


def test_stage_paths_are_the_options_of_dvc_yamls_commands():
    from pathlib import Path

    from core.workspace import stage_paths
    from tests.fixtures.imports import ROOT

    train = stage_paths("train", ROOT / "dvc.yaml")
    assert set(train) == {"shards", "ik_grid", "models", "state", "live"}
    assert train["ik_grid"] == Path("data/ik/grid.parquet")
    assert "background" not in stage_paths("render", ROOT / "dvc.yaml")  # the foreach item is no path
    with pytest.raises(InputError, match="stage 'nope'"):
        stage_paths("nope", ROOT / "dvc.yaml")
