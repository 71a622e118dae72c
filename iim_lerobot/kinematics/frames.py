"""The one place that says where the two Kinova Gen3 6-DoF arms stand and what their joints may do.

Everything kinematic (the generated URDF, the IK, the safety checks, the reachability map) reads these
numbers; nothing else in the project should hard-code a base pose, a link offset or a joint limit.

Frames (all in the table frame of ``task.actions``: origin at the table centre on its surface, x to the
robot's right, y away from the robot, z up; the bag is centred at the origin and the top-down camera sees
x in [-0.377, 0.377], y in [-0.283, 0.283]):

- ``<arm>_base_link``: the Gen3 mounting frame, z up, x pointing over the table (+y of the world).
- ``<arm>_end_effector_link``: the flange (tool plate), z pointing out of the wrist, as in kortex_description.
- ``<arm>_tcp``: the gripper's tool-centre point, ``TCP_OFFSET`` along the flange z. The jaws of the
  Robotiq 2F-85 close along the TCP x axis (our convention; it matches the simulator, where the grasp yaw
  is the direction of the closing axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from iim_lerobot.task.primitives import ARMS

# ----------------------------------------------------------------------------------------------- base poses
# The bases are 51.2 cm apart along x and stand on the table top 7 cm in from its near edge (y = -0.45), both
# facing the table (+y). Why y = -0.38 and not the edge: with the 0.15 m gripper a top-down grasp at
# z = 0.02 m needs joint 5 at about the shoulder's height, where the Gen3 6-DoF reaches about 0.72 m
# horizontally. From the edge the far corners of the image (y = +0.283) are out of reach (93 % of the image
# reachable by either arm); from y = -0.40 only the far-centre cell (0, 0.283) is missed, from y = -0.38 every
# cell of a 2 cm grid is reached by at least one arm, and the near corners each arm cannot fold down to are
# covered by the other arm (``iim-benchmark reachability``).
BASE_SEPARATION = 0.512  # m, between the two base origins along x
BASE_Y = -0.38  # m, the base origins' y: 9.7 cm in front of the image's near edge (-0.283)
BASE_Z = 0.0  # m, mounted on the table top
BASE_YAW = np.pi / 2  # rad, base x axis along world +y: the arm faces the table

BASE_XYZ: dict[str, np.ndarray] = {
    "left": np.array([-BASE_SEPARATION / 2, BASE_Y, BASE_Z]),
    "right": np.array([BASE_SEPARATION / 2, BASE_Y, BASE_Z]),
}
BASE_RPY: dict[str, np.ndarray] = {arm: np.array([0.0, 0.0, BASE_YAW]) for arm in ARMS}

# -------------------------------------------------------------------------------------------------- the arm
# Kinova Gen3 6-DoF (no vision module), from the public kortex_description numbers. Each entry is one joint
# origin (xyz in m, rpy in rad) in its parent link, parent and child as in LINK_NAMES; every joint axis is
# the child frame's z. The rpy are kortex_description's with its 3.1416 / 1.5708 written as exact pi, the
# offsets its full digits (-0.00017505, -0.061525); the rounded -0.000175 / -0.0615 differ by < 0.03 mm.
JOINT_NAMES: tuple[str, ...] = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6")
LINK_NAMES: tuple[str, ...] = (
    "base_link",
    "shoulder_link",
    "bicep_link",
    "forearm_link",
    "spherical_wrist_1_link",
    "spherical_wrist_2_link",
    "bracelet_link",
)
JOINT_ORIGINS: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
    ((0.0, 0.0, 0.15643), (np.pi, 0.0, 0.0)),
    ((0.0, 0.005375, -0.12838), (np.pi / 2, 0.0, 0.0)),
    ((0.0, -0.41, 0.0), (np.pi, 0.0, 0.0)),
    ((0.0, 0.20843, -0.006375), (np.pi / 2, 0.0, 0.0)),
    ((0.0, -0.00017505, -0.10593), (-np.pi / 2, 0.0, 0.0)),
    ((0.0, 0.10593, -0.00017505), (np.pi / 2, 0.0, 0.0)),
)
FLANGE_LINK = "end_effector_link"
# bracelet -> flange: 61.5 mm out of the wrist, z flipped so that the flange z points away from the arm.
FLANGE_ORIGIN: tuple[tuple[float, float, float], tuple[float, float, float]] = (
    (0.0, 0.0, -0.061525),
    (np.pi, 0.0, np.pi),
)

# Link masses (kg) of kortex_description, used only for the rough inertias of the URDF (kinematics ignores
# them; a dynamics simulator would want the real inertias).
LINK_MASSES: tuple[float, ...] = (1.697, 1.377, 1.262, 0.93, 0.678, 0.678, 0.364)

# ---------------------------------------------------------------------------------------------- the gripper
# Robotiq 2F-85 on its Kinova coupling. The TCP is the point midway between the finger pads, where the
# simulator closes its jaw box; the coupling plus the gripper body put it roughly 0.15 m out from the flange
# along the flange z. 0.15 m is a nominal figure, to calibrate on the real cell (touch a known point with the
# closed fingers); every consumer reads it from here.
TCP_OFFSET = 0.15  # m along the flange z
TCP_LINK = "tcp"
GRIPPER_MASS = 0.925  # kg, Robotiq 2F-85 datasheet figure, for the URDF only

# ----------------------------------------------------------------------------------------- joint limits
# Position limits (rad) of joints 2, 3, 5: +-2.24 / 2.57 / 2.09 (+-128.3 / 147.3 / 119.7 deg), just inside
# Kinova's published Gen3 ranges; kortex_description's URDF allows more (+-2.41 / 2.66 / 2.23), we keep the
# stricter figures so that a plan accepted here is accepted by the robot's own limits too.
# Joints 1, 4 and 6 are continuous on the robot. We still give them +-2 pi: a continuous joint becomes a
# (cos, sin) pair in pinocchio / placo, which has no limits for the IK to respect, lets solutions wind up
# by whole turns between calls and would make a 6-vector q impossible; +-2 pi keeps every orientation
# reachable from any start while bounding how far the cables can wind.
JOINT_LOWER = np.array([-2 * np.pi, -2.24, -2.57, -2 * np.pi, -2.09, -2 * np.pi])
JOINT_UPPER = -JOINT_LOWER
# Hardware velocity limits (rad/s): 80 deg/s on the large actuators (joints 1-3), 70 deg/s on the small ones.
VELOCITY_LIMITS = np.array([1.3963, 1.3963, 1.3963, 1.2218, 1.2218, 1.2218])
EFFORT_LIMITS = np.array([39.0, 39.0, 39.0, 9.0, 9.0, 9.0])  # N m, for the URDF
# Software cap for planned motions near a deformable bag and a person: well under the hardware limits.
MAX_JOINT_SPEED = 0.5  # rad/s

# The IK's home start: elbow up, tool straight down 0.35 m in front of the base at z = 0.25 m, the jaws
# closing along world y. Local IK from a fixed, sensible seed gives repeatable, natural solutions (the IK
# also turns joint 1 of this pose towards each target before trying random starts).
HOME_Q = np.array([0.0, 0.15, -1.82, 0.0, -1.17, 0.0])

# ------------------------------------------------------------------------------------------- the workspace
# Where the TCP may ever go (table frame, m). It is larger than the action workspace (the top-down image,
# ``iim_lerobot.task.actions.WORKSPACE_LOW/HIGH``) because the side-view poses sit 0.62 m from the bag and the
# place / lift motions leave the image; z stays 1 cm above the table top.
TCP_WORKSPACE_LOW = np.array([-0.75, -0.55, 0.01])
TCP_WORKSPACE_HIGH = np.array([0.75, 0.75, 0.95])
# m between the two TCPs. Two 2F-85s side by side (85 mm across the jaws) touch near 0.09 m, but the knot
# works close by: in action 2 the left jaws take the handle the right gripper holds, with the right gripper
# turned 90 degrees (the paper's reason for the turn), which leaves room at 0.08 m.
MIN_TCP_DISTANCE = 0.08
# ... except in the knot, whose point is that one gripper closes on the handle the other holds: knot action 1
# closes the right jaws on the rear layer of the left handle 3-8 cm from the left TCP (the whole layer lies
# within 9 cm of it). The grippers meet at right angles there (the left finger level through its ring, the
# right one coming along +y), so the bodies keep apart and the limit is the fingertips' own clearance.
KNOT_MIN_TCP_DISTANCE = 0.03


def rpy_matrix(rpy: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw to a rotation matrix (R = Rz(yaw) Ry(pitch) Rx(roll), fixed axes)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def transform(xyz: np.ndarray | tuple[float, ...], rpy: np.ndarray | tuple[float, ...]) -> np.ndarray:
    """4x4 homogeneous transform of a URDF origin."""
    T = np.eye(4)
    T[:3, :3] = rpy_matrix(tuple(rpy))
    T[:3, 3] = np.asarray(xyz, dtype=float)
    return T


def base_pose(arm: str) -> np.ndarray:
    """T_world_base of one arm (4x4)."""
    check_arm(arm)
    return transform(BASE_XYZ[arm], BASE_RPY[arm])


def check_arm(arm: str) -> None:
    """Refuse a misspelt arm name early: a silent fallback to the other arm would move the wrong robot."""
    if arm not in ARMS:
        raise ValueError(f"unknown arm {arm!r}; expected one of {ARMS}")


def prefixed(arm: str, name: str) -> str:
    """The URDF name of a per-arm link or joint (``left_joint_1``, ``right_tcp``...)."""
    return f"{arm}_{name}"


@dataclass(frozen=True)
class ArmFrames:
    """URDF names of one arm, so that callers do not assemble strings themselves."""

    arm: str

    @property
    def joints(self) -> tuple[str, ...]:
        return tuple(prefixed(self.arm, j) for j in JOINT_NAMES)

    @property
    def base(self) -> str:
        return prefixed(self.arm, LINK_NAMES[0])

    @property
    def flange(self) -> str:
        return prefixed(self.arm, FLANGE_LINK)

    @property
    def tcp(self) -> str:
        return prefixed(self.arm, TCP_LINK)


ARM_FRAMES: dict[str, ArmFrames] = {arm: ArmFrames(arm) for arm in ARMS}
