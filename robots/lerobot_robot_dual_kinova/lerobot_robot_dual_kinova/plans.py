"""The commands of a plan, backend-independent (shared by sim and Kortex), and IK's refusal of a waypoint.

One macro action (``task.actions``) becomes a :class:`Plan`: a list of :class:`ArmMove` (one or both
arms, joint-space samples at a uniform ``dt``), :class:`GripperMove` and :class:`Capture` commands.
``planner.PrimitivePlanner`` makes and checks plans, assembling each with a :class:`PlanBuilder`; the backends
execute them. The types live apart from the planner so that a backend needs only what it executes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from iim_lerobot.kinematics.ik import UnreachableError
from iim_lerobot.task.primitives import ARMS

if TYPE_CHECKING:
    from .planner import PrimitivePlanner

GRIPPER_OPEN, GRIPPER_CLOSED = 0.0, 1.0  # Kortex's gripper position convention: 0 open, 1 closed


class UnreachableWaypointError(UnreachableError):
    """IK cannot reach a waypoint of a plan, or its solver failed there (``IKSolverError``, then ``cause`` is
    one). ``waypoint`` names it (``<label>/<arm>``), ``arm`` the arm, ``reason`` why (the IK's residual or
    placo's message), ``tried`` what was tried; the message says all of it."""

    def __init__(self, waypoint: str, err: UnreachableError, tried: str):
        self.waypoint, self.tried, self.cause = waypoint, tried, err
        self.arm, self.target, self.q_best = err.arm, err.target, err.q_best
        self.pos_err, self.rot_err_deg = err.pos_err, err.rot_err_deg
        self.reason = err.reason
        ValueError.__init__(self, f"waypoint '{waypoint}' unreachable ({tried}): {err}")


# ------------------------------------------------------------------------------------------------ commands
@dataclass(frozen=True, eq=False)
class ArmMove:
    """One motion of one or both arms. ``trajectories[arm]`` is (N+1, 6) joint samples every ``dt`` s, time
    aligned between arms (same N); ``tcp[arm]`` the TCP pose (4x4, table frame) at the end; ``tilt_deg[arm]``
    the tool tilt chosen for that end pose (0 = as nominal). ``mode`` tells a backend how to execute it:
    ``joint`` (joint-space move to the last sample) or ``cartesian`` (straight TCP line to ``tcp``)."""

    label: str
    mode: str
    trajectories: dict[str, np.ndarray]
    dt: float
    tcp: dict[str, np.ndarray]
    tilt_deg: dict[str, float] = field(default_factory=dict)

    @property
    def targets(self) -> dict[str, np.ndarray]:
        return {arm: t[-1].copy() for arm, t in self.trajectories.items()}

    @property
    def duration(self) -> float:
        n = max(len(t) for t in self.trajectories.values()) - 1
        return float(n * self.dt)

    def summary(self) -> dict:
        return {
            "type": "move",
            "label": self.label,
            "mode": self.mode,
            "arms": list(self.trajectories),
            "duration_s": round(self.duration, 3),
            "q_target": {a: np.round(q, 5).tolist() for a, q in self.targets.items()},
            "tcp_target": {a: np.round(T[:3, 3], 4).tolist() for a, T in self.tcp.items()},
            "tilt_deg": {a: float(t) for a, t in self.tilt_deg.items()},
        }


@dataclass(frozen=True)
class GripperMove:
    """Open (0) or close (1) one gripper."""

    label: str
    arm: str
    position: float

    def summary(self) -> dict:
        return {"type": "gripper", "label": self.label, "arm": self.arm, "position": float(self.position)}


@dataclass(frozen=True)
class Capture:
    """Grab one image of an arm's wrist camera into observation key ``camera`` (the arm stands still)."""

    label: str
    arm: str
    camera: str

    def summary(self) -> dict:
        return {"type": "capture", "label": self.label, "arm": self.arm, "camera": self.camera}


Command = ArmMove | GripperMove | Capture


@dataclass(eq=False)
class Plan:
    """A checked-or-not sequence of commands from ``q_start`` to ``q_final`` (arm -> (6,) joints)."""

    kind: str
    commands: list[Command]
    q_start: dict[str, np.ndarray]
    q_final: dict[str, np.ndarray]
    gripper_start: dict[str, float]
    gripper_final: dict[str, float]
    action: np.ndarray | None = None
    checked: bool = False

    @property
    def moves(self) -> list[ArmMove]:
        return [c for c in self.commands if isinstance(c, ArmMove)]

    @property
    def labels(self) -> list[str]:
        return [c.label for c in self.commands]

    @property
    def max_tilt_deg(self) -> float:
        return max((t for m in self.moves for t in m.tilt_deg.values()), default=0.0)

    @property
    def duration(self) -> float:
        return float(sum(m.duration for m in self.moves))

    def summary(self) -> list[dict]:
        """JSON-safe description of every command, in order (what ``send_action`` returns as ``plan``)."""
        return [c.summary() for c in self.commands]


# ----------------------------------------------------------------------------------------------- assembly
class PlanBuilder:
    """Accumulates the commands of one plan while tracking the joints and grippers it leaves behind.

    ``PrimitivePlanner`` builds every plan through one of these; the moves themselves (``free_move``, straight
    lines) are the planner's, so the builder holds no motion policy of its own.
    """

    def __init__(
        self,
        planner: PrimitivePlanner,
        q_now: Mapping[str, np.ndarray],
        gripper_now: Mapping[str, float] | None,
    ):
        self.p = planner
        self.q0 = {a: np.asarray(q_now[a], float).copy() for a in ARMS}
        self.q = {a: v.copy() for a, v in self.q0.items()}
        g = dict(gripper_now or {})
        self.g0 = {a: float(g.get(a, GRIPPER_OPEN)) for a in ARMS}
        self.g = dict(self.g0)
        self.commands: list[Command] = []

    def _add(self, m: ArmMove) -> None:
        self.commands.append(m)
        for arm, traj in m.trajectories.items():
            self.q[arm] = traj[-1].copy()

    def joint(self, label: str, sol: Mapping[str, tuple[np.ndarray, np.ndarray, float]]) -> None:
        self._add(
            self.p.free_move(
                label,
                self.q,
                {a: s[0] for a, s in sol.items()},
                {a: s[1] for a, s in sol.items()},
                {a: s[2] for a, s in sol.items()},
            )
        )

    def joint_q(
        self, label: str, goals: Mapping[str, np.ndarray], tcp: Mapping[str, np.ndarray] | None = None
    ) -> None:
        tcp = dict(tcp or {a: self.p.fk(a, q) for a, q in goals.items()})
        self._add(self.p.free_move(label, self.q, goals, tcp))

    def line(self, label: str, sol: Mapping[str, tuple[np.ndarray, np.ndarray, float]]) -> None:
        """Straight line to the poses the waypoint search chose (its q only seeds the samples)."""
        self._add(
            self.p._line_move(
                label, self.q, {a: s[1] for a, s in sol.items()}, {a: s[2] for a, s in sol.items()}
            )
        )

    def line_or_free(self, label: str, sol: Mapping[str, tuple[np.ndarray, np.ndarray, float]]) -> None:
        """A straight line when IK follows it all the way, else a transit (``free_move``) to the same
        poses."""
        try:
            self.line(label, sol)
        except UnreachableError:
            self.joint(label, sol)

    def line_keep(self, label: str, positions: Mapping[str, np.ndarray]) -> None:
        """Straight line to new TCP positions keeping each tool's current orientation."""
        goals = {}
        for a, p in positions.items():
            T = self.p.fk(a, self.q[a])
            T[:3, 3] = np.asarray(p, float)
            goals[a] = T
        self._add(self.p._line_move(label, self.q, goals))

    def grip(self, label: str, arm: str, position: float) -> None:
        self.commands.append(GripperMove(label, arm, float(position)))
        self.g[arm] = float(position)

    def capture(self, label: str, arm: str, camera: str) -> None:
        self.commands.append(Capture(label, arm, camera))

    def plan(self, kind: str, action: np.ndarray | None) -> Plan:
        return Plan(kind, self.commands, self.q0, dict(self.q), self.g0, dict(self.g), action)
