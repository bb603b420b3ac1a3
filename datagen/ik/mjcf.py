"""The MuJoCo model of NICO's upper body, written from the figures in `core.nico_arm` and the
board geometry in `core.board`: the left arm's six joints, the hand's grasp site, table and board."""

from __future__ import annotations

import functools
from collections.abc import Sequence

import mujoco
import numpy as np

from core import nico_arm
from core.board import Board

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


def _v(values: Sequence[float] | np.ndarray) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def _link_geom(name: str, to: Sequence[float], radius: float, rgba: str) -> str:
    """A capsule from the body origin to the child joint's origin (simple link geometry)."""
    return f'<geom name="{name}" type="capsule" fromto="0 0 0 {_v(to)}" size="{radius}" rgba="{rgba}"/>'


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
            f'limited="true"/>' + "".join(geoms)
        )
        chain_close.append("</body>")
    left_arm = "\n".join(chain_open) + "".join(chain_close)

    # Head: fixed at zero (not part of the labels), only for the picture.
    hz, hy = nico_arm.HEAD
    head = (
        f'<body name="{hz.child}" pos="{_v(hz.xyz)}" euler="{_v(hz.rpy)}">'
        f'<geom type="capsule" fromto="0 0 0 {_v(hy.xyz)}" size="0.02" rgba="{link_rgba}"/>'
        f'<body name="{hy.child}" pos="{_v(hy.xyz)}" euler="{_v(hy.rpy)}">'
        f'<geom name="head" type="ellipsoid" pos="0.01 0 0.06" size="0.075 0.07 0.085" rgba="{link_rgba}"/>'
        f'<geom type="sphere" pos="0.075 0.028 0.07" size="0.012" rgba="0.1 0.1 0.1 1"/>'
        f'<geom type="sphere" pos="0.075 -0.028 0.07" size="0.012" rgba="0.1 0.1 0.1 1"/>'
        f"</body></body>"
    )

    # Torso and a static right arm hanging down (visual only), mirrored from the left shoulder.
    sh = arm[0].xyz
    torso = (
        f'<geom name="torso" type="box" pos="0 0 {sh[2] - 0.17:.4f}" size="0.055 {sh[1] + 0.02:.4f} 0.18" '
        f'rgba="{link_rgba}"/>'
        f'<geom name="right_arm" type="capsule" fromto="0.03 {-sh[1] - 0.09:.4f} {sh[2] + 0.01:.4f} '
        f'0.03 {-sh[1] - 0.09:.4f} {sh[2] - 0.32:.4f}" size="0.018" rgba="{link_rgba}"/>'
    )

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
            board_geoms.append(
                f'<geom type="capsule" fromto="{lx:.4f} {ly:.4f} -0.04 {lx:.4f} {ly:.4f} '
                f'{floor_z:.4f}" size="0.02" rgba="0.45 0.34 0.24 1"/>'
            )
    for i in range(n):
        for jj in range(n):
            if (i + jj) % 2 == 0:  # dark when i + j is even (core/board.py)
                board_geoms.append(
                    f'<geom name="square_{i}_{jj}" type="box" pos="{(i + 0.5) * s:.6g} {(jj + 0.5) * s:.6g} 0.0001" '
                    f'size="{s / 2:.6g} {s / 2:.6g} 0.0001" rgba="0.08 0.08 0.08 1"/>'
                )
    sites = []
    for x in range(n):
        for y in range(n):
            for z in range(board.levels):
                c = board.cell_centre(x, y, z)
                sites.append(
                    f'<site name="cell_{x}_{y}_{z}" pos="{_v(c)}" size="0.004" group="3" rgba="0.2 0.6 1.0 0.35"/>'
                )
    board_body = (
        f'<body name="board" pos="{_v(T[:3, 3])}" quat="{_v(quat)}">'
        + "".join(board_geoms)
        + "".join(sites)
        + "</body>"
    )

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
    g.append(f'<site name="{GRASP_SITE}" pos="{_v(GRASP_POINT_IN_PALM)}" size="0.006" group="2" rgba="1 0.8 0 1"/>')
    return g


@functools.lru_cache(maxsize=8)
def load_model(board: Board) -> mujoco.MjModel:
    """The compiled MuJoCo model for this board placement (cached per board)."""
    return mujoco.MjModel.from_xml_string(build_mjcf(board))
