"""The arm as a solver: forward kinematics of the grasp site and inverse kinematics with mink +
DAQP; joint angles <-> [0, 1] by the joint limits."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import mink
import mujoco
import numpy as np

from core import joints
from core.board import Board
from datagen.ik.mjcf import FINGER_AXIS_IN_PALM, GRASP_SITE, JOINT_NAMES, LOWER, UPPER, load_model


def normalise(q: np.ndarray) -> np.ndarray:
    """Joint angles (rad, ..., 6) -> [0, 1] by the joint limits."""
    return joints.normalise(q, LOWER, UPPER)


def denormalise(q_norm: np.ndarray) -> np.ndarray:
    """[0, 1] (..., 6) -> joint angles in rad."""
    return joints.denormalise(np.asarray(q_norm, float), LOWER, UPPER)


@dataclass(frozen=True)
class IKSettings:
    """Solver settings (params.yaml `ik.solver`)."""

    orientation_cost: float  # soft grasp-orientation task, relative to position cost 1
    approach: tuple[float, float, float]  # finger axis target, torso frame
    posture_cost: float  # soft pull in phase 1 towards a posture (keeps one branch)
    posture: tuple[float, ...]  # default posture, rad
    max_iters: int  # phase 1: position + orientation + posture
    polish_iters: int  # phase 2: position only, to make the position exact
    step_tol: float  # phase 1 stops when the joint step (rad, max-norm) is below
    position_tol: float  # phase 2 stops when the position error (m) is below
    damping: float  # Levenberg-Marquardt damping of the QP (rad^-2 scale)

    @classmethod
    def from_params(cls, p: Mapping[str, Any]) -> IKSettings:
        """From `ik.solver` (checked by pipeline.params.ik; every key required)."""
        q = {k: p[k] for k in cls.__dataclass_fields__}
        for key in ("approach", "posture"):
            q[key] = tuple(float(v) for v in q[key])
        return cls(**q)


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray  # (6,) rad, within the joint limits
    error_m: float  # grasp-site distance to the target, metres
    iterations: int


class Robot:
    """The MuJoCo model with one MjData: FK of the grasp site and mink IK (IK needs `settings`;
    without them the robot does forward kinematics only)."""

    def __init__(self, board: Board, settings: IKSettings | None = None):
        self.board = board
        self.settings = settings
        self.model = load_model(board)
        self.data = mujoco.MjData(self.model)
        self._site = self.model.site(GRASP_SITE).id
        self._qadr = np.array([self.model.joint(n).qposadr[0] for n in JOINT_NAMES])
        if not np.array_equal(self._qadr, np.arange(6)) or self.model.nq != 6:
            raise RuntimeError("model: the six arm joints must be its only degrees of freedom")
        self._conf = mink.Configuration(self.model)
        if settings is None:
            return
        self._pos_task = mink.FrameTask(GRASP_SITE, "site", position_cost=1.0, orientation_cost=0.0)
        self._axis_task = mink.AxisAlignTask(
            GRASP_SITE, "site", axis=FINGER_AXIS_IN_PALM, cost=settings.orientation_cost
        )
        self._axis_task.set_target(np.asarray(settings.approach, float))
        self._posture_task = mink.PostureTask(self.model, cost=settings.posture_cost)
        self._posture_task.set_target(np.asarray(settings.posture, float))
        self._limits = [mink.ConfigurationLimit(self.model)]

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> Robot:
        """From params.yaml: backgrounds.board (placement) and ik.solver (settings)."""
        board = Board.from_params(params["backgrounds"]["board"])
        return cls(board, IKSettings.from_params(params["ik"]["solver"]))

    # ---- forward kinematics -------------------------------------------------------------
    def fk(self, q: np.ndarray) -> np.ndarray:
        """Grasp-site position(s) in the torso frame for joint angles q (6,) or (N, 6), rad."""
        q = np.asarray(q, float)
        flat = q.reshape(-1, 6)
        out = np.empty((len(flat), 3))
        for i, qi in enumerate(flat):
            self.data.qpos[:] = qi
            mujoco.mj_kinematics(self.model, self.data)
            out[i] = self.data.site_xpos[self._site]
        return out.reshape(q.shape[:-1] + (3,))

    def fk_board(self, q: np.ndarray) -> np.ndarray:
        """Grasp-site position(s) in the board frame."""
        T = np.linalg.inv(self.board.board_to_torso())
        p = self.fk(q)
        return p @ T[:3, :3].T + T[:3, 3]

    def finger_axis(self, q: np.ndarray) -> np.ndarray:
        """Direction of the fingers (torso frame) at q (6,)."""
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xmat[self._site].reshape(3, 3) @ np.asarray(FINGER_AXIS_IN_PALM)

    # ---- inverse kinematics -------------------------------------------------------------
    def solve_ik(self, target: np.ndarray, q0: np.ndarray, posture: np.ndarray | None = None) -> IKResult:
        """Joint angles that put the grasp site on `target` (torso frame), starting from q0.

        Phase 1 solves position (cost 1), the soft grasp orientation (finger axis along
        `settings.approach`) and a soft posture (`posture`, default `settings.posture`; the
        grasp sequence passes the previous step's angles, so consecutive steps stay close)
        together; phase 2 keeps only the position task and drives its error to zero from there,
        so orientation and posture give way but the position is exact wherever it is reachable.
        mink's configuration limit keeps every iterate within the joint limits. An unreachable
        target returns the best attempt (smallest error) with its error."""
        st = self.settings
        if st is None:
            raise ValueError("Robot built without IKSettings: forward kinematics only")
        target = np.asarray(target, float)
        conf = self._conf
        conf.update(np.clip(np.asarray(q0, float), LOWER, UPPER))
        self._posture_task.set_target(np.asarray(st.posture if posture is None else posture, float))
        it = 0
        for phase, tasks, n_iter in (
            (1, [self._pos_task, self._axis_task, self._posture_task], st.max_iters),
            (2, [self._pos_task], st.polish_iters),
        ):
            best_q, best_err = conf.q.copy(), self._err(target)
            for _ in range(n_iter):
                it += 1
                # A target rotation equal to the site's own makes the frame task's error its
                # pure position error (no SE(3)-log coupling with the rotation).
                rot = mink.SO3.from_matrix(conf.data.site_xmat[self._site].reshape(3, 3))
                self._pos_task.set_target(mink.SE3.from_rotation_and_translation(rot, target))
                dq = mink.solve_ik(conf, tasks, 1.0, "daqp", damping=st.damping, limits=self._limits)
                conf.integrate_inplace(dq, 1.0)
                err = self._err(target)
                if phase == 2 and err < best_err:
                    best_q, best_err = conf.q.copy(), err
                if phase == 1 and np.max(np.abs(dq)) < st.step_tol:
                    break
                if phase == 2 and err < st.position_tol:
                    break
            if phase == 2:
                conf.update(best_q)
        q = np.clip(conf.q.copy(), LOWER, UPPER)
        return IKResult(q, float(np.linalg.norm(self.fk(q) - target)), it)

    def _err(self, target: np.ndarray) -> float:
        return float(np.linalg.norm(self._conf.data.site_xpos[self._site] - target))
