"""Teleoperator ``iim_expert``: the privileged simulation expert as a LeRobot teleoperator (sim robot only).

``get_action()`` reads the ground truth of the connected sim ``dual_kinova`` robot (found through the registry
of ``sim_backend``, since LeRobot's teleoperator API passes no observation) and returns the expert's macro
action (``iim_lerobot.sim.expert.expert_action_from_state``) as a dict keyed by ``ACTION_NAMES``.

Reachability fallbacks (``fallbacks=True``, the default): the scripted expert knows nothing of the arms, and
some of its actions cannot be executed by them (typically a lift to 0.55 m above a grasp near the far edge of
the table). When the robot would refuse the expert's action (IK or safety, checked without moving), the
teleoperator tries, in order, the same primitive released in place (no transit to a place point), then p1 on
each grasp point of a p2 (the right arm takes it; with the chosen place side, then in place), and for the
insert-and-lift a cone of insertion directions around the expert's one arm at a time (``INSERT_CONE_DEG``,
same aim point), the insertion through a ring from its other side (right, left, both), carrying the
standing bag back to the nearer placing point by both handles (``expert.carry_back``) and finally to keep
adjusting (the paper's standing pose is one that allows a valid insert-and-lift), and returns the first one
the robot accepts; whether that alternative then works is the simulation's call, as for any action.
``last_choice`` says which was taken; when none is accepted the expert's own action is returned and the robot
refuses it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from iim_lerobot import actions as A
from iim_lerobot.planning.insertion import turned
from lerobot.teleoperators.config import TeleoperatorConfig

from .teleop_common import MacroActionTeleop

# (yaw, pitch) offsets in degrees of the insertion cone searched before entering a ring from its other side,
# nearest first; 30 deg keeps the finger within the ring's opening for the loops the expert accepts.
INSERT_CONE_DEG = ((15, 0), (-15, 0), (0, 15), (0, -15), (30, 0), (-30, 0), (15, 15), (-15, 15))


def adjusting_action(state: np.ndarray) -> np.ndarray:
    """The expert's adjusting move (p1 / p2 on the handles, placement rule) even when the bag stands: what to
    do when its insert-and-lift cannot be executed (the paper's standing pose must allow a valid
    insert-and-lift). Composed of the expert's own helpers; ``iim_lerobot.sim.expert`` could expose it
    directly."""
    from iim_lerobot.envs.state import decode_state
    from iim_lerobot.planning.placement import placement_side
    from iim_lerobot.sim.expert import GRASP_BELOW, P2_MIN_SEPARATION, handle_grasp, top_mask

    v = decode_state(state).vertices
    free = {h: g for h in ("left", "right") if (g := handle_grasp(v, h)) is not None}
    place = placement_side(top_mask(v))
    if len(free) == 2 and np.linalg.norm(free["left"][0][:2] - free["right"][0][:2]) >= P2_MIN_SEPARATION:
        r, lft = sorted(free.values(), key=lambda g: -g[0][0])
        a = A.MacroAction(A.Primitive.P2, R=r[0], theta_R=r[1], L=lft[0], theta_L=lft[1], place=place)
    elif free:
        g = max(free.values(), key=lambda g: g[0][2])
        a = A.MacroAction(A.Primitive.P1, R=g[0], theta_R=g[1], place=place)
    else:
        top = v[np.argmax(v[:, 2])]
        a = A.MacroAction(A.Primitive.P1, R=np.array([top[0], top[1], top[2] - GRASP_BELOW]), place=place)
    out = A.encode(a)
    for sl in (A.R, A.L):
        out[sl] = np.clip(out[sl], A.WORKSPACE_LOW, A.WORKSPACE_HIGH)
    return out


def fallback_actions(vec: np.ndarray, state: np.ndarray | None = None) -> list[tuple[str, np.ndarray]]:
    """Executable-looking alternatives of an expert action, most faithful first (see the module docstring);
    with the state, an unexecutable insert-and-lift falls back to adjusting further."""
    v = np.asarray(vec, dtype=np.float32)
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
        # A cone of directions around the expert's: the aim point stays, so the finger still crosses the ring
        # opening there, but the approach pose (0.1 m before it) moves, often back into the arm's reach.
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
        if state is not None:
            from iim_lerobot.envs.state import decode_state
            from iim_lerobot.sim.expert import carry_back

            back = carry_back(decode_state(state).vertices)
            if back is not None:
                carry = A.encode(back)
                out.append(("carry the standing bag back by both handles", carry))
                out += [(f"carry back: {label}", alt) for label, alt in fallback_actions(carry)]
            adjust = adjusting_action(state)
            out.append(("keep adjusting", adjust))
            out += [(f"keep adjusting: {label}", alt) for label, alt in fallback_actions(adjust)]
    return out


def expert_action_for(robot: Any, fallbacks: bool = True) -> tuple[np.ndarray, str]:
    """(action vector, which choice) for the robot's current ground truth; ``robot`` is a connected sim
    ``DualKinova`` (anything with ``environment_state()`` and ``refusal(vec)``)."""
    from iim_lerobot.sim.expert import expert_action_from_state

    state = robot.environment_state()
    vec = expert_action_from_state(state).astype(np.float32)
    if not fallbacks:
        return vec, "expert"
    why = robot.refusal(vec)
    if why is None:
        return vec, "expert"
    for label, alt in fallback_actions(vec, state):
        if robot.refusal(alt) is None:
            return alt, f"fallback: {label} (expert refused: {why})"
    return vec, f"expert, refused: {why}"


@TeleoperatorConfig.register_subclass("iim_expert")
@dataclass
class IimExpertTeleopConfig(TeleoperatorConfig):
    """``--teleop.type=iim_expert``.

    Args:
        robot_id: the ``--robot.id`` of the sim robot to read (``None``: the only connected one).
        fallbacks: try the reachability fallbacks of the module docstring when the robot would refuse.
    """

    robot_id: str | None = None
    fallbacks: bool = True


class IimExpertTeleop(MacroActionTeleop):
    """The expert of the bag world as a teleoperator; see the module docstring."""

    config_class = IimExpertTeleopConfig
    name = "iim_expert"

    def __init__(self, config: IimExpertTeleopConfig):
        super().__init__(config)
        self.last_choice = ""

    def get_action(self) -> dict[str, float]:
        self.require_connected()
        from .sim_backend import connected_robot

        vec, self.last_choice = expert_action_for(
            connected_robot(self.config.robot_id), self.config.fallbacks
        )
        return self.as_action(vec)
