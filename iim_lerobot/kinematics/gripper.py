"""The gripper's shape where it can meet the table: the closed finger and the body behind it.

One model for the simulated world's insert-and-lift and for the robot's safety check, so that a motion the
simulator refuses for putting the gripper into the table is refused by ``dual_kinova`` before it moves, and
the other way round. Lengths are along the tool axis (the TCP frame's z, pointing away from the flange),
measured back from the TCP:

- the closed finger, a capsule of ``FINGER_RADIUS`` from the TCP back to ``FINGER_LENGTH``;
- the gripper body, the URDF's hull cross-section (``urdf.GRIPPER_BOX_SIZE``: 9.5 cm across the jaws' closing
  axis, 6.5 cm across the other) from the finger's root back to the flange (``frames.TCP_OFFSET``).

The finger may touch the table (a top-down grasp of film lying on it must); what keeps the TCP itself off the
table is the workspace floor (``frames.TCP_WORKSPACE_LOW``). The body must not: a finger pushed level into a
loop lying on the table has the body behind it, whose lower face is 3.25 cm below the TCP. A check of the
finger alone is not enough: with it, the paper's end step, fed the exact keypoints, lifted 17 of 100 dropped
white bags in simulation, level through loops propped open 1.4-5.2 cm above the table.
"""

from __future__ import annotations

import numpy as np

from iim_lerobot.kinematics.frames import TCP_OFFSET
from iim_lerobot.kinematics.urdf import GRIPPER_BOX_SIZE

FINGER_RADIUS = 0.008
FINGER_LENGTH = 0.09
GRIPPER_BODY_HALF_SIZE = (GRIPPER_BOX_SIZE[0] / 2, GRIPPER_BOX_SIZE[1] / 2)  # along TCP x, y
GRIPPER_BODY_HALF_THICKNESS = min(GRIPPER_BODY_HALF_SIZE)  # the thin side, as a planner rolls it to the table
GRIPPER_BODY_SPAN = (FINGER_LENGTH, TCP_OFFSET)  # m behind the TCP along the tool axis
TABLE_CLEARANCE = 0.003  # m the gripper body keeps above the table top (z = 0 of the table frame)


def body_lowest_z(pose: np.ndarray) -> float:
    """The lowest point (m, table frame) of the gripper body of a TCP pose (4x4, table frame), with the
    pose's own roll: the body's two end faces are rectangles, and the lowest corner of the lower one is the
    box's lowest point."""
    T = np.asarray(pose, float)
    if T.shape != (4, 4):
        raise ValueError(f"TCP pose has shape {T.shape}, needs (4, 4)")
    R, z = T[:3, :3], float(T[2, 3])
    spread = GRIPPER_BODY_HALF_SIZE[0] * abs(R[2, 0]) + GRIPPER_BODY_HALF_SIZE[1] * abs(R[2, 1])
    return min(z - s * float(R[2, 2]) for s in GRIPPER_BODY_SPAN) - spread


def gripper_lowest_z(tcp: np.ndarray, direction: np.ndarray) -> float:
    """The lowest point (m, table frame) of the finger and the body with the TCP at ``tcp`` and the tool
    axis along ``direction`` (any length), rolled about that axis so that the body's thin side faces the
    table (the robot's planner tries several rolls). Pointing down lifts the body behind the finger; level,
    the body reaches its half thickness below the TCP."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    up = float(np.clip(-d[2], -1.0, 1.0))  # how far a point behind the TCP rises per metre back
    across = float(np.sqrt(max(0.0, 1.0 - up * up)))
    z = float(tcp[2])
    finger = z + min(0.0, up * FINGER_LENGTH) - FINGER_RADIUS
    body = z + min(up * s for s in GRIPPER_BODY_SPAN) - GRIPPER_BODY_HALF_THICKNESS * across
    return min(finger, body)
