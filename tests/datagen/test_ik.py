"""Stage `ik`: the grid labels through the grasp sequence, per-sample labels, the stage end to end."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from core.errors import InputError
from core.noise import NoiseRanges, block_noise
from datagen import ik as nico
from pipeline import ik
from pipeline.params.all_sections import load_all_params
from tests.fixtures.pipeline_repo import stage_args
from tests.fixtures.project import NOISE

ROOT = Path(__file__).resolve().parents[2]
# Stated continuity bounds (rad, any joint) between consecutive steps of a reachable cell: B -> C
# and C -> D move the hand 5 cm and 3 cm straight down; A -> B carries it from the prepare
# point across the board (up to ~25 cm).
MAX_JUMP = {("A", "B"): 1.5, ("B", "C"): 0.8, ("C", "D"): 0.8}


@pytest.fixture(scope="module")
def params() -> dict:
    return load_all_params(ROOT / "params.yaml")


@pytest.fixture(scope="module")
def robot(params) -> nico.Robot:
    return nico.Robot.from_params(params)


@pytest.fixture(scope="module")
def p(params) -> nico.IKParams:
    return nico.IKParams.from_params(params)


@pytest.fixture(scope="module")
def grid(robot, p) -> pd.DataFrame:
    return nico.solve_grid(robot, p, progress=False)


def test_grid_schema(grid, robot):
    assert list(grid.columns) == ["x", "y", "z", "step", "q", "q_norm", "error_m", "reachable"]
    assert len(grid) == 512 * 4
    assert set(grid["step"]) == set(nico.STEPS)
    assert len(grid.drop_duplicates(["x", "y", "z", "step"])) == len(grid)
    assert all(len(q) == 6 for q in grid["q"]) and all(len(q) == 6 for q in grid["q_norm"])


def test_stored_angles_reach_the_targets(grid, robot, p):
    b = robot.board
    d = grid[grid["step"] == "D"]
    q = np.stack(d["q"].to_numpy())
    targets = np.stack([nico.target_torso(b, c) for c in d[["x", "y", "z"]].to_numpy()])
    err = np.linalg.norm(robot.fk(q) - targets, axis=1)
    np.testing.assert_allclose(err, d["error_m"].to_numpy(), atol=1e-12)
    ok = d["reachable"].to_numpy()
    assert np.all(err[ok] <= 1e-3) and np.all(err[~ok] > 1e-3)
    # in the board frame too (what `evaluate` uses)
    np.testing.assert_allclose(robot.fk_board(q[ok]), b.cell_centre(*d[["x", "y", "z"]].to_numpy()[ok].T), atol=1e-3)
    # intermediate steps: hover targets above the cell
    for step, h in (("B", p.hover_b), ("C", p.hover_c)):
        s = grid[grid["step"] == step]
        e = np.linalg.norm(robot.fk(np.stack(s["q"].to_numpy())) - targets - [0, 0, h], axis=1)
        np.testing.assert_allclose(e, s["error_m"].to_numpy(), atol=1e-12)


def test_placement_reaches_the_levels_layouts_use(grid):
    d = grid[grid["step"] == "D"]
    per_level = d.groupby("z")["reachable"].mean()
    assert (per_level.loc[0:6] == 1.0).all(), per_level.to_dict()
    assert d["reachable"].mean() > 0.95


def test_limits_respected_and_normalised(grid):
    q = np.stack(grid["q"].to_numpy())
    qn = np.stack(grid["q_norm"].to_numpy())
    assert np.all(q >= nico.LOWER) and np.all(q <= nico.UPPER)
    assert np.all(qn >= 0) and np.all(qn <= 1)
    np.testing.assert_allclose(qn, nico.normalise(q), atol=1e-12)


def test_consecutive_steps_are_continuous(grid):
    q = {s: np.stack(grid.loc[grid["step"] == s, "q"].to_numpy()) for s in nico.STEPS}
    ok = grid.loc[grid["step"] == "D", "reachable"].to_numpy()
    for (a, b), bound in MAX_JUMP.items():
        jump = np.abs(q[b] - q[a])[ok].max()
        assert jump <= bound, f"{a}->{b}: a joint moved {jump:.2f} rad"
    # step A is one prepare pose for every cell
    assert np.ptp(q["A"], axis=0).max() == 0.0


def test_grasp_from_above(grid, robot):
    d = grid[grid["step"] == "D"]
    axes = np.array([robot.finger_axis(np.array(q)) for q in d.loc[d["reachable"], "q"]])
    tilt = np.degrees(np.arccos(-axes[:, 2]))
    assert np.median(tilt) < 20 and tilt.max() < 60


def test_same_params_same_table(grid, params):
    again = nico.solve_grid(nico.Robot.from_params(params), nico.IKParams.from_params(params), progress=False)
    pd.testing.assert_frame_equal(grid, again)


def test_ik_params_validation(params):
    from pipeline.params import ik as ik_schema

    schema = ik_schema.SECTION["ik"]
    with pytest.raises(InputError, match="ik.target: 'noisy' \\(a text\\): expected one of grid, actual"):
        schema.check({**params["ik"], "target": "noisy"}, "ik")
    with pytest.raises(InputError, match="ik.hovers: unknown key; did you mean hover"):
        schema.check({**params["ik"], "hovers": {}}, "ik")
    bad = {**params, "ik": {**params["ik"], "rest": [0, 0, 0, 0, 0, 0.5]}}  # wrist_x limit is 0
    with pytest.raises(InputError, match="ik.rest: .* within the joint limits"):
        nico.IKParams.from_params(bad)


# ---- ik.target: actual -------------------------------------------------------------------------


def fixture_etr(n_layouts: int = 3, per_layout: int = 8) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Small layouts/samples in the etr contract's columns."""
    layouts = pd.DataFrame(
        [
            {"layout_id": 1, "block_id": 0, "shape": "cube", "color": "red", "x": 0, "y": 0, "z": 0},
            {"layout_id": 1, "block_id": 1, "shape": "cube", "color": "blue", "x": 0, "y": 0, "z": 1},
            {"layout_id": 2, "block_id": 0, "shape": "prism", "color": "green", "x": 7, "y": 7, "z": 0},
            {"layout_id": 3, "block_id": 0, "shape": "cube", "color": "gray", "x": 4, "y": 2, "z": 0},
            {"layout_id": 3, "block_id": 1, "shape": "cube", "color": "white", "x": 4, "y": 2, "z": 1},
            {"layout_id": 3, "block_id": 2, "shape": "prism", "color": "cyan", "x": 4, "y": 2, "z": 2},
        ]
    )
    rows = []
    for lid, target in ((1, 1), (2, 0), (3, 2))[:n_layouts]:
        for k in range(per_layout):
            rows.append(
                {
                    "sample_id": f"L{lid:05d}_bg{k:02d}_v{k % 4}",
                    "layout_id": lid,
                    "background_id": f"bg{k:02d}",
                    "variant": k % 4,
                    "split": "train",
                    "target_block_id": target,
                    "sentence": "take the block",
                }
            )
    return pd.DataFrame(rows), layouts


def test_actual_targets_use_the_render_noise(robot, params):
    samples, layouts = fixture_etr()
    ranges = NoiseRanges.from_params(params["render"]["noise"])
    t = nico.actual_targets(samples, layouts, robot.board, params["seed"], ranges)
    assert list(t["sample_id"]) == list(samples["sample_id"])
    for s, row in zip(samples.itertuples(), t.itertuples()):
        n = int((layouts["layout_id"] == s.layout_id).sum())
        expect = block_noise(params["seed"], s.sample_id, s.variant, n, ranges).displacement[s.target_block_id]
        np.testing.assert_array_equal(row.displacement, expect)
        assert (np.abs(row.displacement) <= ranges.displacement).all()
        assert (np.abs(row.displacement).max() > 0) == (s.variant > 0)
    assert t.iloc[0]["cell"] == (0, 0, 1)


def test_actual_target_errors_name_the_sample(robot, params):
    samples, layouts = fixture_etr()
    bad = samples.copy()
    bad.loc[3, "target_block_id"] = 5
    with pytest.raises(InputError, match=r"samples.parquet: sample 'L00001_bg03_v3': target block 5"):
        nico.actual_targets(bad, layouts, robot.board, 1, NOISE)
    bad = samples.copy()
    bad.loc[0, "layout_id"] = 99
    with pytest.raises(InputError, match="layout 99"):
        nico.actual_targets(bad, layouts, robot.board, 1, NOISE)
    with pytest.raises(InputError, match="missing"):
        nico.actual_targets(samples.drop(columns="variant"), layouts, robot.board, 1, NOISE)


def test_actual_labels(robot, p, grid, params, monkeypatch):
    samples, layouts = fixture_etr(per_layout=16)
    ranges = NoiseRanges.from_params(params["render"]["noise"])
    t = nico.actual_targets(samples, layouts, robot.board, params["seed"], ranges)
    one = nico.solve_actual(robot, nico.IKParams(**{**p.__dict__, "workers": 1}), t, grid, progress=False)
    assert list(one.columns) == ["sample_id", "target_board", "step", "q", "q_norm", "error_m", "reachable"]
    assert len(one) == 4 * len(samples)
    d = one[one["step"] == "D"].reset_index(drop=True)
    q = np.stack(d["q"].to_numpy())
    cells = np.array(t["cell"].tolist())
    want = robot.board.cell_centre(*cells.T) + np.stack(t["displacement"].to_numpy())
    np.testing.assert_allclose(np.stack(d["target_board"].to_numpy()), want, atol=1e-12)
    assert d["reachable"].all()
    np.testing.assert_allclose(robot.fk_board(q), want, atol=1e-3)
    assert np.all(q >= nico.LOWER) and np.all(q <= nico.UPPER)
    # a clean sample (variant 0) gets exactly its cell's grid labels
    g = grid.set_index(["x", "y", "z", "step"])
    for (sid, cell), v in zip(zip(t["sample_id"], t["cell"]), samples["variant"]):
        if v == 0:
            for s in nico.STEPS:
                row = one[(one["sample_id"] == sid) & (one["step"] == s)].iloc[0]
                assert row["q"] == list(g.loc[(*cell, s), "q"])
    # several worker processes give the same table as one
    monkeypatch.setattr(nico.targets, "CHUNK", 8)
    two = nico.solve_actual(robot, nico.IKParams(**{**p.__dict__, "workers": 2}), t, grid, progress=False)
    pd.testing.assert_frame_equal(one, two)


def test_stage_end_to_end(tmp_path, monkeypatch):
    """`python -m pipeline.ik`'s main(), with dvc.yaml's arguments, in a scratch directory with
    ik.target: actual."""
    params = load_all_params(ROOT / "params.yaml")
    params["ik"]["target"] = "actual"
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    samples, layouts = fixture_etr(per_layout=4)
    (tmp_path / "data/etr").mkdir(parents=True)
    samples.to_parquet(tmp_path / "data/etr/samples.parquet")
    layouts.to_parquet(tmp_path / "data/etr/layouts.parquet")
    monkeypatch.chdir(tmp_path)
    ik.main(stage_args("ik"))
    grid = pd.read_parquet("data/ik/grid.parquet")
    actual = pd.read_parquet("data/ik/actual.parquet")
    assert len(grid) == 2048 and len(actual) == 4 * len(samples)
    summary = yaml.safe_load(Path("data/ik/summary.json").read_text())
    assert summary["cells"] == 512 and summary["actual"]["samples"] == len(samples)
    assert summary["reachable"] == int(grid.loc[grid["step"] == "D", "reachable"].sum())
    png = Path("reports/ik.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 100_000
    # back to grid: the stale per-sample table goes
    params["ik"]["target"] = "grid"
    Path("params.yaml").write_text(yaml.safe_dump(params))
    ik.main(stage_args("ik"))
    assert not Path("data/ik/actual.parquet").exists()
    pd.testing.assert_frame_equal(pd.read_parquet("data/ik/grid.parquet"), grid)


def test_render_shows_the_arm(robot, grid):
    """The off-screen picture differs between two arm poses (MuJoCo's EGL renderer really draws)."""
    g = grid[grid["step"] == "D"]
    a = nico.render_arm(robot, np.array(g.iloc[0]["q"]), None, size=(120, 160))
    b = nico.render_arm(robot, np.array(g.iloc[-1]["q"]), None, size=(120, 160))
    assert a.shape == (120, 160, 3) and a.std() > 10
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 0.5
