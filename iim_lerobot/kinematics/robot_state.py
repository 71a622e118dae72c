"""The ``dual_kinova`` robot's ``observation.state`` layout, and the env's ``agent_pos`` computed from it.

The robot observes what its arms report: 12 joint angles and 2 gripper positions (``STATE_NAMES``). The
simulated env observes the grippers' table-frame positions and whether each holds film (``agent_pos``,
``AGENT_POS_DIM``, the env imports it from here), which is what the decision policies read (the stage, the
HKT goals). ``agent_pos_from_robot_state`` bridges the two through the forward kinematics, so that one
policy runs in the env and on the robot.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from iim_lerobot.kinematics.frames import JOINT_NAMES
from iim_lerobot.task.primitives import ARMS

JOINT_KEYS: tuple[str, ...] = tuple(f"{arm}_{j}.pos" for arm in ARMS for j in JOINT_NAMES)
GRIPPER_KEYS: tuple[str, ...] = tuple(f"{arm}_gripper.pos" for arm in ARMS)
STATE_NAMES: tuple[str, ...] = JOINT_KEYS + GRIPPER_KEYS  # the order of the robot's ``observation.state``
ROBOT_STATE_DIM = len(STATE_NAMES)
AGENT_POS_DIM = 8  # the env's agent_pos: right gripper xyz, left gripper xyz, right held, left held
# A gripper closed past half its stroke holds film: the robot closes only on film (grasp, insert-and-lift,
# knot) and opens before it goes home, so between primitives a closed gripper is a held handle.
HELD_GRIPPER_POSITION = 0.5


def agent_pos_from_robot_state(state: np.ndarray, kinematics: Any | None = None) -> np.ndarray:
    """(..., 14) robot states -> (..., 8) agent positions: right TCP xyz, left TCP xyz (table frame, m, by
    forward kinematics), right held, left held (1.0 / 0.0). ``kinematics``: a ``DualArmKinematics`` to reuse
    (building one loads the URDF)."""
    s = np.asarray(state, dtype=np.float64)
    if s.shape[-1] != ROBOT_STATE_DIM:
        raise ValueError(
            f"a dual_kinova observation.state has {ROBOT_STATE_DIM} values {STATE_NAMES}, got shape {s.shape}"
        )
    if kinematics is None:
        from iim_lerobot.kinematics.ik import DualArmKinematics

        kinematics = DualArmKinematics()
    flat = s.reshape(-1, ROBOT_STATE_DIM)
    out = np.zeros((flat.shape[0], AGENT_POS_DIM))
    n = len(JOINT_NAMES)
    for row, q in zip(out, flat, strict=True):
        for k, arm in enumerate(ARMS):
            row[3 * k : 3 * k + 3] = kinematics.fk(arm, q[n * k : n * (k + 1)])[:3, 3]
            row[6 + k] = float(q[2 * n + k] > HELD_GRIPPER_POSITION)
    return out.reshape(*s.shape[:-1], AGENT_POS_DIM)
