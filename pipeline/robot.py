"""NICO's left arm in MuJoCo: the model (written from pipeline/nico_arm.py), forward kinematics of
the grasp site, and inverse kinematics with mink + DAQP.

The MJCF is generated here from the figures in `pipeline.nico_arm` and the board geometry in
`pipeline.board`, so the spec's numbers live in one place (tests/test_robot.py checks the compiled
model against them). The world frame is NICO's torso frame (x forward, y left, z up).

API used by `ik` and `evaluate`:
    robot = Robot.from_params(params)        # or Robot(board)
    robot.fk(q)        -> grasp-site position(s), torso frame   (q: (6,) or (N, 6), rad)
    robot.fk_board(q)  -> the same in the board frame
    robot.solve_ik(target_torso, q0) -> IKResult(q, error_m, iterations)
    normalise(q) / denormalise(q_norm): joint angles <-> [0, 1] by the joint limits
"""
from __future__ import annotations

import ctypes
import functools
import os
from dataclasses import dataclass
from typing import Any, Mapping, Sequence



def _prepare_egl() -> bool:
    """Make MuJoCo's EGL backend importable; True if it is. It needs the EGLDeviceEXT type, which
    the PyOpenGL release pinned by pyrender (3.1.0) lacks; that type is an opaque pointer
    (EGL_EXT_device_base: `typedef void *EGLDeviceEXT`), so we supply it. Without this,
    `import mujoco` itself fails under MUJOCO_GL=egl."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        # OpenGL.GL.shaders first: imported after OpenGL.EGL, its extension check fails
        # (PyOpenGL 3.1.0: "startswith first arg must be bytes"), so pyrender could not be imported
        # after this module (tests/test_robot.py)
        import OpenGL.GL.shaders  # noqa: F401
        from OpenGL import EGL
    except ImportError:  # no PyOpenGL: no off-screen rendering; FK/IK are unaffected
        return False
    if not hasattr(EGL, "EGLDeviceEXT"):
        EGL.EGLDeviceEXT = ctypes.c_void_p
    return True


# Off-screen rendering through EGL (reports/ik.png), set up before MuJoCo's import reads MUJOCO_GL.
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "egl":
    _prepare_egl()

import mink  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from pipeline import nico_arm
from pipeline.board import Board

JOINT_NAMES = nico_arm.JOINT_NAMES
LOWER = np.array(nico_arm.JOINT_LOWER)
UPPER = np.array(nico_arm.JOINT_UPPER)
GRASP_SITE = "grasp"

# The grasp point in the left_palm frame. The three finger bases lie on the palm: index and ring
# side by side at palm z = 0.040 (y = 0.006), the thumb opposite them at y = 0.020, lower on the
# palm (z = 0.008). The fingers extend along palm +z and close towards the thumb's side (+y), so a
# block is held in front of the palm, between thumb and fingers, about a block's half-width
# (13 mm) beyond the finger bases along the fingers. We take: x = midway between index and ring
# (the hand's centre line), y = the thumb base's y (the plane where thumb and fingers meet),
# z = finger bases + 3 cm (the middle of the phalanges, where a 26 mm block is enclosed).
_F = nico_arm.FINGER_BASES
GRASP_POINT_IN_PALM = (
    0.5 * (_F["index"][0] + _F["ring"][0]),
    _F["thumb"][1],
    0.5 * (_F["index"][2] + _F["ring"][2]) + 0.03,
)
# Axis of the fingers in the palm frame (the direction the hand points): the grasp orientation
# task aligns it with the approach direction.
FINGER_AXIS_IN_PALM = (0.0, 0.0, 1.0)


def normalise(q: np.ndarray) -> np.ndarray:
    """Joint angles (rad, ..., 6) -> [0, 1] by the joint limits."""
    return (np.asarray(q, float) - LOWER) / (UPPER - LOWER)


def denormalise(q_norm: np.ndarray) -> np.ndarray:
    """[0, 1] (..., 6) -> joint angles in rad."""
    return LOWER + np.asarray(q_norm, float) * (UPPER - LOWER)


def _v(values: Sequence[float]) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def _link_geom(name: str, to: Sequence[float], radius: float, rgba: str) -> str:
    """A capsule from the body origin to the child joint's origin (simple link geometry)."""
    return (f'<geom name="{name}" type="capsule" fromto="0 0 0 {_v(to)}" size="{radius}" '
            f'rgba="{rgba}"/>')


def build_mjcf(board: Board) -> str:
    """MJCF text of NICO's upper body (left arm with its six joints), table, board and grid sites."""
    arm = nico_arm.LEFT_ARM
    link_rgba = "0.85 0.85 0.82 1"
    joint_rgba = "0.30 0.30 0.35 1"

    # Left arm: a chain of bodies, each at its joint's origin, rotated by the joint's rpy.
    chain_open, chain_close = [], []
    for k, j in enumerate(arm):
        nxt = arm[k + 1].xyz if k + 1 < len(arm) else None
        geoms = [f'<geom name="{j.child}_joint" type="sphere" size="0.016" rgba="{joint_rgba}"/>']
        if nxt is not None:
            geoms.append(_link_geom(f"{j.child}_link", nxt, 0.018, link_rgba))
        else:
            geoms.extend(_hand_geoms())
        chain_open.append(
            f'<body name="{j.child}" pos="{_v(j.xyz)}" euler="{_v(j.rpy)}">'
            f'<joint name="{j.name}" type="hinge" axis="{_v(j.axis)}" range="{j.lower:.9g} {j.upper:.9g}" '
            f'limited="true"/>' + "".join(geoms))
        chain_close.append("</body>")
    left_arm = "\n".join(chain_open) + "".join(chain_close)

    # Head: fixed at zero (not part of the labels), only for the picture.
    hz, hy = nico_arm.HEAD
    head = (f'<body name="{hz.child}" pos="{_v(hz.xyz)}" euler="{_v(hz.rpy)}">'
            f'<geom type="capsule" fromto="0 0 0 {_v(hy.xyz)}" size="0.02" rgba="{link_rgba}"/>'
            f'<body name="{hy.child}" pos="{_v(hy.xyz)}" euler="{_v(hy.rpy)}">'
            f'<geom name="head" type="ellipsoid" pos="0.01 0 0.06" size="0.075 0.07 0.085" rgba="{link_rgba}"/>'
            f'<geom type="sphere" pos="0.075 0.028 0.07" size="0.012" rgba="0.1 0.1 0.1 1"/>'
            f'<geom type="sphere" pos="0.075 -0.028 0.07" size="0.012" rgba="0.1 0.1 0.1 1"/>'
            f'</body></body>')

    # Torso and a static right arm hanging down (visual only), mirrored from the left shoulder.
    sh = arm[0].xyz
    torso = (f'<geom name="torso" type="box" pos="0 0 {sh[2] - 0.17:.4f}" size="0.055 {sh[1] + 0.02:.4f} 0.18" '
             f'rgba="{link_rgba}"/>'
             f'<geom name="right_arm" type="capsule" fromto="0.03 {-sh[1] - 0.09:.4f} {sh[2] + 0.01:.4f} '
             f'0.03 {-sh[1] - 0.09:.4f} {sh[2] - 0.32:.4f}" size="0.018" rgba="{link_rgba}"/>')

    # Table, checkerboard and grid, placed by the board's transform into the torso frame.
    T = board.board_to_torso()
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, T[:3, :3].ravel())
    s, m, n = board.square_size, board.margin, board.squares
    sheet_half = board.side / 2 + m
    # The table's near edge (board +y is towards the robot) just beyond the sheet's near margin,
    # so the table never cuts into the torso; it extends 0.3 m beyond the board's far edge.
    near, far = board.side + m + 0.005, -0.30
    table_half = (board.side / 2 + 0.25, (near - far) / 2, 0.02)
    table_centre = (board.side / 2, (near + far) / 2, -table_half[2] - 0.001)
    board_geoms = [
        f'<geom name="table" type="box" pos="{_v(table_centre)}" size="{_v(table_half)}" rgba="0.55 0.42 0.30 1"/>',
        f'<geom name="sheet" type="box" pos="{board.side / 2:.6g} {board.side / 2:.6g} -0.0005" '
        f'size="{sheet_half:.6g} {sheet_half:.6g} 0.0005" rgba="0.95 0.95 0.95 1"/>',
    ]
    floor_z = -float(T[2, 3])  # the floor (torso z = 0) in the board frame
    for lx in (table_centre[0] - table_half[0] + 0.04, table_centre[0] + table_half[0] - 0.04):
        for ly in (table_centre[1] - table_half[1] + 0.04, table_centre[1] + table_half[1] - 0.04):
            board_geoms.append(f'<geom type="capsule" fromto="{lx:.4f} {ly:.4f} -0.04 {lx:.4f} {ly:.4f} '
                               f'{floor_z:.4f}" size="0.02" rgba="0.45 0.34 0.24 1"/>')
    for i in range(n):
        for jj in range(n):
            if (i + jj) % 2 == 0:  # dark when i + j is even (pipeline/board.py)
                board_geoms.append(
                    f'<geom name="square_{i}_{jj}" type="box" pos="{(i + 0.5) * s:.6g} {(jj + 0.5) * s:.6g} 0.0001" '
                    f'size="{s / 2:.6g} {s / 2:.6g} 0.0001" rgba="0.08 0.08 0.08 1"/>')
    sites = []
    for x in range(n):
        for y in range(n):
            for z in range(board.levels):
                c = board.cell_centre(x, y, z)
                sites.append(f'<site name="cell_{x}_{y}_{z}" pos="{_v(c)}" size="0.004" group="3" '
                             f'rgba="0.2 0.6 1.0 0.35"/>')
    board_body = (f'<body name="board" pos="{_v(T[:3, 3])}" quat="{_v(quat)}">'
                  + "".join(board_geoms) + "".join(sites) + "</body>")

    half = board.block_size / 2
    return f"""<mujoco model="nico_left_arm">
  <compiler angle="radian" eulerseq="XYZ" autolimits="true"/>
  <option gravity="0 0 0" timestep="0.002"/>
  <visual><global offwidth="1280" offheight="960"/><quality shadowsize="4096"/></visual>
  <default><geom contype="0" conaffinity="0"/><site group="3"/></default>
  <worldbody>
    <light name="key" pos="0.6 0.6 1.8" dir="-0.3 -0.3 -1" diffuse="0.8 0.8 0.8"/>
    <light name="fill" pos="0.8 -0.6 1.4" dir="-0.4 0.3 -1" diffuse="0.35 0.35 0.35" castshadow="false"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.75 0.77 0.80 1"/>
    <body name="torso">
      {torso}
      {head}
      {left_arm}
    </body>
    {board_body}
    <body name="target" mocap="true" pos="{_v(board.to_torso(board.cell_centre(0, 0, 0)))}">
      <geom name="target_block" type="box" size="{half} {half} {half}" rgba="0.9 0.15 0.1 1"/>
    </body>
  </worldbody>
</mujoco>
"""


def _hand_geoms() -> list[str]:
    """Palm, three fingers and the grasp site, in the left_palm frame."""
    rgba = "0.25 0.25 0.28 1"
    g = [f'<geom name="palm" type="box" pos="-0.019 0.0 0.018" size="0.024 0.008 0.024" rgba="{rgba}"/>']
    for name, base in nico_arm.FINGER_BASES.items():
        # Fingers bend towards the grasp point: draw each from its base to the grasp point's
        # height, half-closed, so the picture shows where the site sits in the hand.
        tip = np.array(GRASP_POINT_IN_PALM) + 0.6 * (np.array(base) - np.array(GRASP_POINT_IN_PALM))
        tip[2] = GRASP_POINT_IN_PALM[2] + (0.015 if name != "thumb" else 0.0)
        g.append(f'<geom name="{name}" type="capsule" fromto="{_v(base)} {_v(tip)}" size="0.006" rgba="{rgba}"/>')
    g.append(f'<site name="{GRASP_SITE}" pos="{_v(GRASP_POINT_IN_PALM)}" size="0.006" group="2" '
             f'rgba="1 0.8 0 1"/>')
    return g


@functools.lru_cache(maxsize=8)
def load_model(board: Board) -> mujoco.MjModel:
    """The compiled MuJoCo model for this board placement (cached per board)."""
    return mujoco.MjModel.from_xml_string(build_mjcf(board))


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
    def from_params(cls, p: Mapping[str, Any]) -> "IKSettings":
        """From `ik.solver` (checked by pipeline.params.ik; every key required)."""
        q = {k: p[k] for k in cls.__dataclass_fields__}
        for key in ("approach", "posture"):
            q[key] = tuple(float(v) for v in q[key])
        return cls(**q)


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray          # (6,) rad, within the joint limits
    error_m: float         # grasp-site distance to the target, metres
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
        self._axis_task = mink.AxisAlignTask(GRASP_SITE, "site", axis=FINGER_AXIS_IN_PALM,
                                             cost=settings.orientation_cost)
        self._axis_task.set_target(np.asarray(settings.approach, float))
        self._posture_task = mink.PostureTask(self.model, cost=settings.posture_cost)
        self._posture_task.set_target(np.asarray(settings.posture, float))
        self._limits = [mink.ConfigurationLimit(self.model)]

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> "Robot":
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
        for phase, tasks, n_iter in ((1, [self._pos_task, self._axis_task, self._posture_task], st.max_iters),
                                     (2, [self._pos_task], st.polish_iters)):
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


def renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """An off-screen mujoco.Renderer on EGL, also when MuJoCo was imported (elsewhere, before this
    module) without MUJOCO_GL=egl and so picked a windowed backend: the Renderer takes its context
    class from mujoco's gl_context module when it is built, so we point that at EGL."""
    from mujoco.rendering.classic import gl_context

    if os.environ.get("MUJOCO_GL") == "egl" and getattr(gl_context, "GLContext", None) is not None \
            and gl_context.GLContext.__module__ != "mujoco.egl" and _prepare_egl():
        from mujoco.egl import GLContext

        gl_context.GLContext = GLContext
    return mujoco.Renderer(model, height, width)
