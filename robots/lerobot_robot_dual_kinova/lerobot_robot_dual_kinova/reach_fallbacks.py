"""Reachability fallbacks: alternatives of a macro action that the arms may execute when the action as given
is refused (IK or a safety limit), most faithful first.

The bag world's decisions (the expert's, the learned ``iim`` loop's) know nothing of the arms. Some of their
actions cannot be executed from the ready pose: typically a lift to 0.55 m above a grasp near the table's far
edge, or an insert-and-lift whose approach pose lies behind the ring, out of reach, or whose lift brings the
two TCPs closer than the minimum distance. These alternatives use only the action itself, so the robot can
apply them to any policy's action (``--robot.reach_fallbacks=true``); the ``iim_expert`` teleoperator adds
the ones that need the privileged state (carry the bag back, keep adjusting).

Whether an alternative then works is the world's (or the real bag's) call, as for any action: a turned
insertion still aims at the same point, so the finger still crosses the ring's opening there, but along
another line.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from iim_lerobot.planning.insertion import turned
from iim_lerobot.task import actions as A

# (yaw, pitch) offsets in degrees of the insertion cone searched before entering a ring from its other side,
# nearest first; 30 deg keeps the finger within the ring's opening for the loops the expert accepts.
INSERT_CONE_DEG = ((15, 0), (-15, 0), (0, 15), (0, -15), (30, 0), (-30, 0), (15, 15), (-15, 15))


def reach_alternatives(vec: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """(label, action vector) alternatives of one macro action, most faithful first:

    - p1 / p2 with a place side: the same primitive released in place (no transit to the place point);
    - p2: p1 on each of its grasp points (the right arm takes it), with the place side, then in place;
    - end: the insertion direction of one arm turned through ``INSERT_CONE_DEG`` (right, then left, at each
      offset; the aim points stay), then each ring entered from its other side (right, left, both).

    Knot actions have none: their goals are where the knot needs the grippers.
    """
    v = np.asarray(vec, dtype=np.float32)
    if v.shape != (A.ACTION_DIM,):
        raise ValueError(f"action vector must have shape ({A.ACTION_DIM},), got {v.shape}")
    kind = int(round(float(v[A.KIND])))
    out: list[tuple[str, np.ndarray]] = []

    def variant(**fields: Any) -> np.ndarray:
        w = v.copy()
        for name, value in fields.items():
            w[getattr(A, name)] = value
        return w

    place = int(round(float(v[A.PLACE])))
    if kind in (A.Primitive.P1, A.Primitive.P2) and place != 0:
        out.append(("same primitive, released in place", variant(PLACE=0)))
    if kind == A.Primitive.P2:
        for label, pt, yaw in (("right", v[A.R], v[A.THETA_R]), ("left", v[A.L], v[A.THETA_L])):
            p1 = variant(KIND=float(A.Primitive.P1), R=pt, THETA_R=yaw, L=np.zeros(3), THETA_L=0.0)
            out.append((f"p1 on the {label} grasp point", p1))
            if place != 0:
                p1s = p1.copy()
                p1s[A.PLACE] = 0.0
                out.append((f"p1 on the {label} grasp point, released in place", p1s))
    if kind == A.Primitive.END:
        # The aim point stays, so the finger still crosses the ring opening there, but the approach pose
        # (0.1 m before it) moves, often back into the arm's reach.
        for yaw_deg, tilt_deg in INSERT_CONE_DEG:
            for arm, key in (("right", "N_R"), ("left", "N_L")):
                n = turned(v[getattr(A, key)], np.radians(yaw_deg), np.radians(tilt_deg))
                out.append((f"insert the {arm} gripper turned {yaw_deg:+g} deg, pitched {tilt_deg:+g} deg",
                            variant(**{key: n})))  # fmt: skip
        # A handle ring is a loop: it can be entered from either side. The expert always enters from outside
        # the bag, which often means from the far side of the table, out of the arms' reach.
        out.append(("insert the right gripper from the other side", variant(N_R=-v[A.N_R])))
        out.append(("insert the left gripper from the other side", variant(N_L=-v[A.N_L])))
        out.append(("insert both grippers from the other side", variant(N_R=-v[A.N_R], N_L=-v[A.N_L])))
    return out


def first_accepted(
    vec: np.ndarray, refusal: Any, alternatives: list[tuple[str, np.ndarray]] | None = None
) -> tuple[str, np.ndarray] | None:
    """The first of ``alternatives`` (default ``reach_alternatives(vec)``) that ``refusal(alt)`` (a robot's
    ``refusal``: why it would refuse, or None) accepts, or None when it refuses them all."""
    for label, alt in reach_alternatives(vec) if alternatives is None else alternatives:
        if refusal(alt) is None:
            return label, alt
    return None
