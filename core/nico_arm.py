"""NICO's published kinematic figures (specs/nico-left-arm.md) as data: the one source from which
the MuJoCo model is written and against which it is tested.

Metres and radians; `rpy` is URDF fixed-axis roll-pitch-yaw (R = Rz @ Ry @ Rx); the joint axis is
given in the child frame.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class JointSpec:
    name: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower: float
    upper: float


LEFT_ARM = (
    JointSpec(
        "l_shoulder_z",
        "torso",
        "left_shoulder",
        (0.026783, 0.049488, 0.748809),
        (0, 0, 0.019617),
        (0, 0, 1),
        -2.182,
        1.745,
    ),
    JointSpec(
        "l_shoulder_y",
        "left_shoulder",
        "left_collarbone",
        (0.022445, 0.022567, 0.037),
        (0, -0.00445, -0.019538),
        (0, 1, 0),
        -3.124,
        3.142,
    ),
    JointSpec(
        "l_arm_x",
        "left_collarbone",
        "left_upper_arm",
        (0.0245, 0.073663, -0.022853),
        (0.000683, -0.051282, -0.000035),
        (1, 0, 0),
        -1.8675,
        3.002,
    ),
    JointSpec(
        "l_elbow_y",
        "left_upper_arm",
        "left_lower_arm",
        (-0.034583, 0.023066, -0.169859),
        (0, 0.055976, 0),
        (0, -1, 0),
        -1.745,
        1.745,
    ),
    JointSpec(
        "l_wrist_z",
        "left_lower_arm",
        "left_wrist",
        (0, -0.010201, -0.12555),
        (3.141593, 0, 0.028703),
        (0, 0, -1),
        -1.571,
        1.571,
    ),
    JointSpec(
        "l_wrist_x",
        "left_wrist",
        "left_palm",
        (0.023416, 0.006052, 0.070837),
        (0.460941, 0, 0),
        (1, 0, 0),
        -0.872665,
        0.0,
    ),
)

HEAD = (
    JointSpec("head_z", "torso", "neck", (0.001283, -0.000212, 0.756309), (0, 0, 0), (0, 0, 1), -3.124, 3.142),
    JointSpec("head_y", "neck", "head", (0, 0.023001, 0.0745), (0, 0, 0), (0, 1, 0), -1.553, 1.379),
)

# Finger base joints of the Seed Robotics SR-DH4D hand, in the left_palm frame.
FINGER_BASES = {
    "thumb": (-0.028, 0.0199, 0.00842),
    "index": (-0.001439, 0.006226, 0.040004),
    "ring": (-0.036179, 0.006226, 0.04057),
}

JOINT_NAMES = tuple(j.name for j in LEFT_ARM)
JOINT_LOWER = tuple(j.lower for j in LEFT_ARM)
JOINT_UPPER = tuple(j.upper for j in LEFT_ARM)
