"""Pose helpers of the planner: tool tilts and directions, the wrist camera's pose, continuous joints.

Pure geometry in the table frame (4x4 homogeneous poses, joint vectors of one arm); nothing here solves IK.
"""

from __future__ import annotations

import numpy as np
from iim_lerobot.kinematics import frames as F
from scipy.spatial.transform import Rotation


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """3x3 rotation by ``angle`` (rad) about the unit vector ``axis``."""
    return Rotation.from_rotvec(np.asarray(axis, float) * angle).as_matrix()


def tilted(T: np.ndarray, tilt_deg: float, azimuth: float) -> np.ndarray:
    """``T`` with its tool axis tipped by ``tilt_deg`` towards the horizontal direction ``azimuth`` (rad),
    rotating about the TCP point (the grasp point stays where it is)."""
    if tilt_deg == 0.0:
        return np.array(T, dtype=float)
    d = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
    k = np.array([d[1], -d[0], 0.0])  # rotating about k by +t tips a downward tool z towards +d
    out = np.array(T, dtype=float)
    out[:3, :3] = axis_rotation(k, np.radians(tilt_deg)) @ out[:3, :3]
    return out


def along(position: np.ndarray, direction: np.ndarray, roll_deg: float = 0.0) -> np.ndarray:
    """TCP pose at ``position`` with the tool z along ``direction`` (any 3-D direction; the insertion through
    a ring), rolled by ``roll_deg`` about it. At roll 0 the jaws close horizontally when the axis is not
    vertical."""
    z = np.asarray(direction, float)
    z = z / np.linalg.norm(z)
    ref = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.95 else np.array([1.0, 0.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = axis_rotation(z, np.radians(roll_deg)) @ np.column_stack([x, y, z])
    T[:3, 3] = np.asarray(position, float)
    return T


def away_from_base(arm: str, xy: np.ndarray) -> float:
    """Azimuth (rad) of the horizontal direction from the arm's base to ``xy``."""
    d = np.asarray(xy, float)[:2] - F.BASE_XYZ[arm][:2]
    return float(np.arctan2(d[1], d[0]))


def camera_pose_from_flange(T_flange: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo camera (position, 3x3 rotation with columns x right, y up, z backwards) of a wrist camera taken
    as the flange frame (the convention of ``iim_lerobot.kinematics.reachability``: the flange z looks at the
    scene, x is the image's right). The Gen3's real camera sits a few cm off the flange: calibrate it
    there."""
    R = np.asarray(T_flange, float)[:3, :3]
    return np.asarray(T_flange, float)[:3, 3].copy(), np.column_stack([R[:, 0], -R[:, 1], -R[:, 2]])


CONTINUOUS_JOINTS = (0, 3, 5)  # joints 1, 4, 6 turn without end stops on the Gen3


def unwrap_continuous(q_goal: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """``q_goal`` with each continuous joint moved by whole turns to within pi of ``q_ref`` (same pose), when
    that stays inside the joint limits: the joint-linear path then is the short way round, the way a
    controller takes a continuous joint to an angle, so the checked path is the executed one."""
    q = np.asarray(q_goal, float).copy()
    for j in CONTINUOUS_JOINTS:
        d = (q[j] - q_ref[j] + np.pi) % (2 * np.pi) - np.pi
        if F.JOINT_LOWER[j] <= q_ref[j] + d <= F.JOINT_UPPER[j]:
            q[j] = q_ref[j] + d
    return q
