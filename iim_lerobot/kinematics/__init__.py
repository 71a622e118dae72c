"""Kinematics of the dual Kinova Gen3 6-DoF cell: frames, generated URDF, IK (placo), safety checks.

``frames`` holds every number (base poses, link offsets, TCP offset, limits); ``urdf`` turns them into
``dual_gen3.urdf``; ``ik.DualArmKinematics`` solves poses to joint angles and refuses what it cannot reach;
``safety`` checks targets before anything moves (with ``gripper``, the finger and body that must clear the
table, shared with the simulator); ``reachability`` maps the top-down image area.
The heavy imports (placo, pinocchio) happen only when ``ik`` is imported.
"""

from iim_lerobot.kinematics.frames import ARMS, BASE_XYZ, TCP_OFFSET, base_pose
from iim_lerobot.kinematics.safety import SafetyError, SafetyLimits, check_joint_targets, check_tcp_targets

__all__ = [
    "ARMS",
    "BASE_XYZ",
    "TCP_OFFSET",
    "base_pose",
    "SafetyError",
    "SafetyLimits",
    "check_joint_targets",
    "check_tcp_targets",
]
