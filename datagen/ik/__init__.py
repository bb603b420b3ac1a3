"""NICO's left arm in MuJoCo: the model (written from core/nico_arm.py), forward kinematics of
the grasp site, and inverse kinematics with mink + DAQP.

The MJCF is generated here from the figures in `core.nico_arm` and the board geometry in
`core.board`, so the spec's numbers live in one place (tests/datagen/test_robot.py checks the compiled
model against them). The world frame is NICO's torso frame (x forward, y left, z up).

API used by `ik` and `evaluate` (grasp sequence, per-sample targets and the ik report in `grasp`,
`targets` and `report`):
    robot = Robot.from_params(params)        # or Robot(board)
    robot.fk(q)        -> grasp-site position(s), torso frame   (q: (6,) or (N, 6), rad)
    robot.fk_board(q)  -> the same in the board frame
    robot.solve_ik(target_torso, q0) -> IKResult(q, error_m, iterations)
    normalise(q) / denormalise(q_norm): joint angles <-> [0, 1] by the joint limits
"""

from datagen.ik import egl  # noqa: F401  (first: MuJoCo's EGL backend before `import mujoco`)
from datagen.ik.arm import IKResult, IKSettings, Robot, denormalise, normalise
from datagen.ik.grasp import STEPS, IKParams, solve_grid, target_torso  # noqa: I001  (after the arm)
from datagen.ik.mjcf import (
    FINGER_AXIS_IN_PALM,
    GRASP_POINT_IN_PALM,
    GRASP_SITE,
    JOINT_NAMES,
    LOWER,
    UPPER,
    build_mjcf,
    load_model,
)
from datagen.ik.report import plot_report, render_arm, summarise
from datagen.ik.targets import actual_targets, solve_actual
from datagen.ik.view import renderer

__all__ = [
    "FINGER_AXIS_IN_PALM",
    "GRASP_POINT_IN_PALM",
    "GRASP_SITE",
    "IKResult",
    "IKSettings",
    "JOINT_NAMES",
    "LOWER",
    "UPPER",
    "Robot",
    "build_mjcf",
    "denormalise",
    "load_model",
    "normalise",
    "renderer",
    "STEPS",
    "IKParams",
    "solve_grid",
    "target_torso",
    "actual_targets",
    "solve_actual",
    "plot_report",
    "render_arm",
    "summarise",
]
