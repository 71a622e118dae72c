"""Geometry of the primitives, shared by the simulated world, the robot's planner, the expert and the
policies: lift and release heights, the place points, the insertion and the knot's motions, the home pose.

Everything here is in the table frame of ``iim_lerobot.task.actions`` (metres, z up). The simulator
executes these motions with mocap grippers and the robot plans them through IK; both read them here.
"""

from __future__ import annotations

import numpy as np

# One order of the two arms for every per-arm vector of the project (the action's R fields come before L's,
# and the robot's joint state lists the right arm first).
ARMS: tuple[str, ...] = ("right", "left")

MAX_GRASPS = 10  # the paper's budget of pick-and-place steps before the end step
# What a top-down grasp holds (``sim.primitives.held_class``): handle film only, body film, the bottom seal
# among it (the bag goes up upside down), or nothing.
HELD_CLASSES: tuple[str, ...] = ("handle", "body", "bottom", "nothing")

LIFT_HEIGHT = 0.55  # p1 / p2 lift height (paper)
RELEASE_HEIGHT = 0.45  # gripper height at the place point before opening: the bag bottom just above the table
RELEASE_HEIGHT_P2 = 0.25  # lowest p2 set-down height: it stops earlier, when the filler rests on the table
SET_DOWN_SPEED = 0.25  # m/s
# The left / right placing positions are fixed points of the table frame (the paper's Figure 4): a bag
# carried there is re-centred in the view, which keeps repeated pick-and-places from walking it off the
# table. "stay" releases in situ, above the grasp point.
PLACE_POINTS = {-1: np.array([-0.15, 0.0]), 1: np.array([0.15, 0.0])}
GRASP_BELOW = 0.01  # m: the fingertips close this far below the film they aim at

INSERT_APPROACH = 0.10  # m, start of the insertion before the ring centre (paper)
INSERT_DEPTH = 0.05  # m, how far past the ring centre the gripper goes
INSERT_SPACING = 0.25  # m, gripper distance while lifting (paper)
# The knot's working height: the paper's 0.5 m. The longest bag (black, stretched by adjusting) hangs with
# its lowest film well above the table from there once both loops hang on the fingers.
INSERT_LIFT_HEIGHT = 0.50  # m
KNOT_POINT = (0.0, 0.0)  # table xy under the midpoint of the two grippers after insert-and-lift
# The knot pose: on the way up from the insertion each finger turns level, its tip pointing outwards (away
# from the other gripper), whatever side its loop was entered from. A finger whose tip points down would let
# the loop slide off; and one pose for every bag keeps the loops INSERT_DEPTH inward of the two TCPs, so the
# knot goals relative to the grippers vary little from bag to bag.
KNOT_OUTWARDS = {"right": np.array([1.0, 0.0, 0.0]), "left": np.array([-1.0, 0.0, 0.0])}  # finger tips
# The knot's motions: the approach before a knot goal (the planner's pre_goal, along +y), knot 1's draw of
# the right gripper and back-off of the left one, and how far each gripper pulls outwards in knot 2.
KNOT_APPROACH = 0.06  # m
KNOT_DRAW = np.array([0.06, 0.0, 0.02])
KNOT_BACK_OFF = np.array([-0.06, -0.08, 0.0])
KNOT_PULL = 0.08  # m

# The knot's standard grasp points: where the wanted layer hangs on average relative to the gripper that
# holds its handle (knot action 1: the left handle's rear layer, from the left TCP in the knot pose; action 2:
# the right handle's front layer, from the right TCP after action 1), as (x, y, z) for action 1 then action 2.
# The mean of the expert's layer mid keypoints over in-air starts at the knot height. The expert aims at the
# film point nearest to them; HKT's fixed program (the paper's hard-coded knot) goes to exactly these points.
KNOT_GRASP_OFFSETS = (0.044, -0.002, -0.023, -0.025, 0.001, -0.022)

# Where the grippers wait between primitives, outside the top camera's view.
HOME = {"right": np.array([0.45, -0.45, 0.65]), "left": np.array([-0.45, -0.45, 0.65])}


def knot_tcp(arm: str, knot_action: int, lift_height: float = INSERT_LIFT_HEIGHT) -> np.ndarray:
    """Where ``arm``'s TCP is when knot action ``knot_action`` (1 or 2) looks through its wrist camera: the
    insert-and-lift's end above ``KNOT_POINT``, and for the left arm at action 2 that point after knot
    action 1's back-off."""
    if arm not in KNOT_OUTWARDS or knot_action not in (1, 2):
        raise ValueError(f"knot_tcp: arm must be 'right' or 'left' and knot_action 1 or 2, got {arm!r}, "
                         f"{knot_action!r}")  # fmt: skip
    kx, ky = KNOT_POINT
    tcp = np.array([kx + KNOT_OUTWARDS[arm][0] * INSERT_SPACING / 2, ky, lift_height])
    return tcp + KNOT_BACK_OFF if (arm == "left" and knot_action == 2) else tcp
