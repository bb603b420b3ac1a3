"""The MuJoCo model of NICO's left arm against the spec's figures, FK and IK."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from core import nico_arm
from core.board import Board
from datagen import ik as nico
from pipeline.params.all_sections import load_all_params


def rpy_matrix(rpy) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll), written out independently."""
    r, p, y = rpy
    cx, sx, cy, sy, cz, sz = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def axis_angle(axis, angle) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def manual_fk(q) -> np.ndarray:
    """Grasp point in the torso frame by chaining the spec's joint transforms (no MuJoCo)."""
    T = np.eye(4)
    for j, qi in zip(nico_arm.LEFT_ARM, q):
        step = np.eye(4)
        step[:3, :3] = rpy_matrix(j.rpy) @ axis_angle(j.axis, qi)
        step[:3, 3] = j.xyz
        T = T @ step
    return (T @ np.append(nico.GRASP_POINT_IN_PALM, 1.0))[:3]


@pytest.fixture(scope="module")
def board() -> Board:
    return Board.from_params(load_all_params()["backgrounds"]["board"])


@pytest.fixture(scope="module")
def robot(board) -> nico.Robot:
    return nico.Robot(board, nico.IKSettings.from_params(load_all_params()["ik"]["solver"]))


def test_joint_frames_axes_limits_equal_spec(robot):
    m = robot.model
    assert m.nq == 6 and m.njnt == 6
    for k, j in enumerate(nico_arm.LEFT_ARM):
        jnt = m.joint(j.name)
        assert jnt.id == k and jnt.qposadr[0] == k
        body = m.body(j.child)
        assert m.body(body.parentid[0]).name == j.parent
        np.testing.assert_allclose(body.pos, j.xyz, atol=1e-9)
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, body.quat)
        np.testing.assert_allclose(R.reshape(3, 3), rpy_matrix(j.rpy), atol=1e-9)
        np.testing.assert_allclose(jnt.axis, j.axis, atol=1e-12)
        np.testing.assert_allclose(jnt.range, [j.lower, j.upper], atol=1e-9)
        assert jnt.limited[0] == 1
    assert nico.JOINT_NAMES == nico_arm.JOINT_NAMES


def test_grasp_site_between_thumb_and_fingers(robot):
    site = robot.model.site(nico.GRASP_SITE)
    assert robot.model.body(site.bodyid[0]).name == "left_palm"
    np.testing.assert_allclose(site.pos, nico.GRASP_POINT_IN_PALM, atol=1e-9)
    f = nico_arm.FINGER_BASES
    g = np.array(nico.GRASP_POINT_IN_PALM)
    # beyond every finger base along the fingers (palm z) by 2-5 cm, between them sideways
    assert all(0.02 <= g[2] - base[2] <= 0.07 for base in f.values())
    assert min(b[0] for b in f.values()) < g[0] < max(b[0] for b in f.values())
    assert f["index"][1] <= g[1] <= f["thumb"][1]


@pytest.mark.parametrize("seed", range(5))
def test_fk_matches_chained_spec_transforms(robot, seed):
    rng = np.random.default_rng(seed)
    q = nico.LOWER + rng.random(6) * (nico.UPPER - nico.LOWER)
    np.testing.assert_allclose(robot.fk(q), manual_fk(q), atol=1e-9)


def test_fk_batch_and_board_frame(robot, board):
    rng = np.random.default_rng(1)
    q = nico.LOWER + rng.random((7, 6)) * (nico.UPPER - nico.LOWER)
    p = robot.fk(q)
    assert p.shape == (7, 3)
    np.testing.assert_allclose(p[3], robot.fk(q[3]))
    np.testing.assert_allclose(board.to_torso(robot.fk_board(q)), p, atol=1e-12)


def test_board_table_and_grid_sites(robot, board):
    m, d = robot.model, robot.data
    mujoco.mj_kinematics(m, d)
    for cell in [(0, 0, 0), (7, 0, 3), (2, 5, 7), (7, 7, 7)]:
        sid = m.site("cell_{}_{}_{}".format(*cell)).id
        np.testing.assert_allclose(d.site_xpos[sid], board.to_torso(board.cell_centre(*cell)), atol=1e-9)
    n_cells = sum(m.site(i).name.startswith("cell_") for i in range(m.nsite))
    assert n_cells == board.squares**2 * board.levels
    table = m.geom("table").id
    top = d.geom_xpos[table][2] + m.geom_size[table][2]
    assert abs(top - (board.origin_in_torso[2] - 0.001)) < 1e-9  # 1 mm under the sheet
    # the square (0, 0) is dark and sits at the board origin corner
    sq = m.geom("square_0_0").id
    np.testing.assert_allclose(d.geom_xpos[sq][:2], board.to_torso([0.015, 0.015, 0])[:2], atol=1e-9)
    # the table stays in front of the torso
    torso = m.geom("torso").id
    near_edge = d.geom_xpos[table][0] - m.geom_size[table][1]  # board y runs along torso -x
    assert near_edge > d.geom_xpos[torso][0] + m.geom_size[torso][0]


def test_normalise_round_trip():
    q = np.array([nico.LOWER, nico.UPPER, (nico.LOWER + nico.UPPER) / 2])
    n = nico.normalise(q)
    np.testing.assert_allclose(n, [[0] * 6, [1] * 6, [0.5] * 6])
    np.testing.assert_allclose(nico.denormalise(n), q)


@pytest.mark.parametrize("seed", range(4))
def test_ik_reaches_a_reachable_point_within_limits(robot, board, seed):
    rng = np.random.default_rng(seed)
    target = board.to_torso(board.cell_centre(*rng.integers(0, 8, 2), rng.integers(0, 5)) + rng.uniform(-0.01, 0.01, 3))
    res = robot.solve_ik(target, np.array(robot.settings.posture))
    assert res.error_m < 1e-4
    assert np.all(res.q >= nico.LOWER) and np.all(res.q <= nico.UPPER)
    np.testing.assert_allclose(robot.fk(res.q), target, atol=1e-4)
    # the soft orientation: fingers roughly down (from above)
    assert robot.finger_axis(res.q)[2] < -0.7


def test_ik_unreachable_keeps_best_attempt_within_limits(robot):
    target = np.array([0.9, 0.9, 0.2])  # ~1 m from the shoulder, far beyond the arm's 0.45 m
    res = robot.solve_ik(target, np.zeros(6))
    assert res.error_m > 0.3
    assert np.all(res.q >= nico.LOWER) and np.all(res.q <= nico.UPPER)
    assert res.error_m == pytest.approx(np.linalg.norm(robot.fk(res.q) - target))


def test_settings_from_params():
    s = nico.IKSettings.from_params(load_all_params()["ik"]["solver"])
    assert s.approach == (0.0, 0.0, -1.0)  # unknown keys: tests/core/test_params.py


def test_a_robot_without_settings_does_forward_kinematics_only(board):
    fk_only = nico.Robot(board)
    assert fk_only.fk(np.zeros(6)).shape == (3,)
    with pytest.raises(ValueError, match="forward kinematics only"):
        fk_only.solve_ik(np.array([0.3, 0.1, 0.0]), np.zeros(6))


def test_pyrender_imports_after_the_robot():
    """The ik stage's module and the renderer's in one process, in this order (evaluate, tests)."""
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-c", "import datagen.ik, datagen.render"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert r.returncode == 0, r.stderr[-2000:]
