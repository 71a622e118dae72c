"""Teleoperator ``iim_expert``: the privileged simulation expert as a LeRobot teleoperator (sim robot only).

``get_action()`` reads the ground truth of the connected sim ``dual_kinova`` robot (found through the registry
of ``sim_backend``, since LeRobot's teleoperator API passes no observation) and returns the expert's macro
action (``iim_lerobot.expert.expert_action_from_state``) as a dict keyed by ``ACTION_NAMES``.

Reachability fallbacks (``fallbacks=True``, the default): the scripted expert knows nothing of the arms, and
some of its actions cannot be executed by them. When the robot would refuse the expert's action (IK or safety,
checked without moving), the teleoperator tries the stateless alternatives of ``reach_fallbacks`` (released
in place, p1 instead of p2, a cone of insertion directions, a ring entered from its other side) and then, for
an insert-and-lift, two that need the ground truth: carrying the standing bag back to the nearer placing
point by both handles (``expert.carry_back``) and finally to keep adjusting (the paper's standing pose is one
that allows a valid insert-and-lift). It returns the first one the robot accepts; whether that alternative
then works is the simulation's call, as for any action. ``last_choice`` says which was taken; when none is
accepted the expert's own action is returned and the robot refuses it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from iim_lerobot.task import actions as A
from lerobot.teleoperators.config import TeleoperatorConfig

from .reach_fallbacks import first_accepted, reach_alternatives
from .teleop_common import MacroActionTeleop


def adjusting_action(state: np.ndarray) -> np.ndarray:
    """The expert's adjusting move (p1 / p2 on the handles, placement rule) even when the bag stands: what to
    do when its insert-and-lift cannot be executed (the paper's standing pose must allow a valid
    insert-and-lift). Composed of the expert's own helpers; ``iim_lerobot.expert`` could expose it
    directly."""
    from iim_lerobot.expert import P2_MIN_SEPARATION, handle_grasp, top_mask
    from iim_lerobot.planning.placement import placement_side
    from iim_lerobot.task.primitives import GRASP_BELOW
    from iim_lerobot.task.state import decode_state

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
    """Executable-looking alternatives of an expert action, most faithful first: the stateless ones of
    ``reach_fallbacks.reach_alternatives`` and, with the state, for an unexecutable insert-and-lift, carrying
    the standing bag back and then adjusting further (each with its own stateless alternatives)."""
    v = np.asarray(vec, dtype=np.float32)
    out = reach_alternatives(v)
    if int(round(float(v[A.KIND]))) == A.Primitive.END and state is not None:
        from iim_lerobot.expert import carry_back
        from iim_lerobot.task.state import decode_state

        back = carry_back(decode_state(state).vertices)
        if back is not None:
            carry = A.encode(back)
            out.append(("carry the standing bag back by both handles", carry))
            out += [(f"carry back: {label}", alt) for label, alt in reach_alternatives(carry)]
        adjust = adjusting_action(state)
        out.append(("keep adjusting", adjust))
        out += [(f"keep adjusting: {label}", alt) for label, alt in reach_alternatives(adjust)]
    return out


def expert_action_for(robot: Any, fallbacks: bool = True) -> tuple[np.ndarray, str]:
    """(action vector, which choice) for the robot's current ground truth; ``robot`` is a connected sim
    ``DualKinova`` (anything with ``environment_state()`` and ``refusal(vec)``)."""
    from iim_lerobot.expert import expert_action_from_state

    state = robot.environment_state()
    vec = expert_action_from_state(state).astype(np.float32)
    if not fallbacks:
        return vec, "expert"
    why = robot.refusal(vec)
    if why is None:
        return vec, "expert"
    found = first_accepted(vec, robot.refusal, fallback_actions(vec, state))
    if found is not None:
        return found[1], f"fallback: {found[0]} (expert refused: {why})"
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
