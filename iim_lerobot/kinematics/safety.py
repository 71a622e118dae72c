"""Safety checks on commanded targets, run before anything moves.

Every check here is a pure function of the targets and the limits: no robot state is read or written, so a
caller can (and must) run it on a whole motion before sending the first command. A refused check raises
``SafetyError`` whose message names the limit, the arm, the offending value and the bound, so that a log line
alone says what was refused and why.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from iim_lerobot.kinematics import frames as F
from iim_lerobot.kinematics import gripper as G


class SafetyError(ValueError):
    """A target broke a safety limit; ``limit``, ``arm``, ``value``, ``bound`` repeat the message's facts."""

    def __init__(self, limit: str, arm: str, value: object, bound: object, detail: str):
        self.limit, self.arm, self.value, self.bound, self.detail = limit, arm, value, bound, detail
        super().__init__(f"{limit}: {arm} {detail}")


def _arr(default: np.ndarray):
    return field(default_factory=lambda: np.array(default, dtype=float))


@dataclass(frozen=True, eq=False)
class SafetyLimits:
    """The limits every command is checked against. Defaults come from ``frames.py``.

    ``velocity_limits`` are the hardware limits per joint; ``max_joint_speed`` is the (lower) software cap
    for planned motions; the effective speed bound of a joint is the smaller of the two.
    """

    joint_lower: np.ndarray = _arr(F.JOINT_LOWER)
    joint_upper: np.ndarray = _arr(F.JOINT_UPPER)
    velocity_limits: np.ndarray = _arr(F.VELOCITY_LIMITS)
    max_joint_speed: float = F.MAX_JOINT_SPEED
    workspace_low: np.ndarray = _arr(F.TCP_WORKSPACE_LOW)
    workspace_high: np.ndarray = _arr(F.TCP_WORKSPACE_HIGH)
    min_tcp_distance: float = F.MIN_TCP_DISTANCE
    knot_min_tcp_distance: float = F.KNOT_MIN_TCP_DISTANCE
    table_clearance: float = G.TABLE_CLEARANCE  # m between the gripper body and the table top

    def for_knot(self) -> SafetyLimits:
        """These limits with the knot's inter-gripper distance (``frames.KNOT_MIN_TCP_DISTANCE``)."""
        return replace(self, min_tcp_distance=min(self.min_tcp_distance, self.knot_min_tcp_distance))

    @property
    def speed_bound(self) -> np.ndarray:
        """Per-joint speed bound (rad/s): min(hardware limit, software cap)."""
        return np.minimum(self.velocity_limits, self.max_joint_speed)


DEFAULT_LIMITS = SafetyLimits()
_AXES = "xyz"


def _q(arm: str, q: object) -> np.ndarray:
    F.check_arm(arm)
    v = np.asarray(q, dtype=float)
    if v.shape != (len(F.JOINT_NAMES),):
        raise SafetyError(
            "joint vector shape", arm, v.shape, (6,), f"joint target has shape {v.shape}, needs (6,)"
        )
    if not np.all(np.isfinite(v)):
        raise SafetyError(
            "finite joint targets", arm, v.tolist(), "finite", f"joint target {v.tolist()} is not finite"
        )
    return v


def _position(arm: str, target: object) -> np.ndarray:
    F.check_arm(arm)
    v = np.asarray(target, dtype=float)
    if v.shape == (4, 4):
        if not np.all(np.isfinite(v)):  # a NaN rotation would pass the body check's comparison
            raise SafetyError(
                "finite TCP targets", arm, v.tolist(), "finite", f"TCP pose {v.tolist()} is not finite"
            )
        v = v[:3, 3]
    if v.shape != (3,):
        raise SafetyError(
            "TCP target shape", arm, v.shape, "(3,) or (4, 4)", f"TCP target has shape {v.shape}"
        )
    if not np.all(np.isfinite(v)):
        raise SafetyError(
            "finite TCP targets", arm, v.tolist(), "finite", f"TCP target {v.tolist()} is not finite"
        )
    return v


def _check_joint_limits(arm: str, q: np.ndarray, limits: SafetyLimits, what: str = "target") -> None:
    for i, name in enumerate(F.JOINT_NAMES):
        if q[i] < limits.joint_lower[i] - 1e-9:
            raise SafetyError(
                "joint position limit",
                arm,
                float(q[i]),
                float(limits.joint_lower[i]),
                f"{name} {what} {q[i]:.4f} rad is below the lower bound {limits.joint_lower[i]:.4f} rad",
            )
        if q[i] > limits.joint_upper[i] + 1e-9:
            raise SafetyError(
                "joint position limit",
                arm,
                float(q[i]),
                float(limits.joint_upper[i]),
                f"{name} {what} {q[i]:.4f} rad is above the upper bound {limits.joint_upper[i]:.4f} rad",
            )


def _check_speed(
    arm: str, q0: np.ndarray, q1: np.ndarray, duration: float, limits: SafetyLimits, what: str
) -> None:
    if not duration > 0:
        raise SafetyError(
            "motion duration", arm, duration, "> 0", f"{what} duration {duration} s must be positive"
        )
    speed = np.abs(q1 - q0) / duration
    bound = limits.speed_bound
    for i, name in enumerate(F.JOINT_NAMES):
        if speed[i] > bound[i] * (1 + 1e-9):
            raise SafetyError(
                "joint speed limit",
                arm,
                float(speed[i]),
                float(bound[i]),
                f"{name} {what} needs {speed[i]:.3f} rad/s, above the bound {bound[i]:.3f} rad/s",
            )


def check_joint_targets(
    targets: Mapping[str, object],
    limits: SafetyLimits = DEFAULT_LIMITS,
    current: Mapping[str, object] | None = None,
    duration: float | None = None,
) -> None:
    """Refuse joint targets outside the position limits and, given the current joints and a move duration,
    moves faster than the speed bound. ``targets`` / ``current`` map arm name -> (6,) joint angles (rad)."""
    for arm, q in targets.items():
        qt = _q(arm, q)
        _check_joint_limits(arm, qt, limits)
        if current is not None and duration is not None:
            if arm not in current:
                raise SafetyError(
                    "current joints", arm, None, "known", "has a target but no current joint state"
                )
            _check_speed(arm, _q(arm, current[arm]), qt, float(duration), limits, "move")


def check_joint_trajectory(
    arm: str, waypoints: object, dt: float, limits: SafetyLimits = DEFAULT_LIMITS
) -> None:
    """Refuse a joint trajectory (N, 6) sampled every ``dt`` s if any waypoint leaves the limits or any step
    is faster than the speed bound. Check the whole trajectory before sending its first point."""
    w = np.asarray(waypoints, dtype=float)
    if w.ndim != 2 or w.shape[1] != len(F.JOINT_NAMES):
        raise SafetyError("trajectory shape", arm, w.shape, "(N, 6)", f"trajectory has shape {w.shape}")
    for k in range(len(w)):
        _check_joint_limits(arm, _q(arm, w[k]), limits, what=f"waypoint {k}")
    for k in range(1, len(w)):
        _check_speed(arm, w[k - 1], w[k], float(dt), limits, f"step {k - 1}->{k}")


def _check_body_above_table(arm: str, pose: np.ndarray, limits: SafetyLimits) -> None:
    low = G.body_lowest_z(pose)
    if low < limits.table_clearance - 1e-9:
        raise SafetyError(
            "gripper body above the table",
            arm,
            low,
            limits.table_clearance,
            f"gripper body reaches z={low:.4f} m at TCP {np.round(pose[:3, 3], 4).tolist()} with tool axis "
            f"{np.round(pose[:3, 2], 3).tolist()}, below the clearance {limits.table_clearance:.4f} m",
        )


def check_tcp_targets(targets: Mapping[str, object], limits: SafetyLimits = DEFAULT_LIMITS) -> None:
    """Refuse TCP targets outside the workspace box, two TCPs closer than ``min_tcp_distance`` and, for a
    4x4 pose, a gripper body (``gripper.body_lowest_z``) lower than ``table_clearance`` above the table.
    ``targets`` maps arm name -> (3,) position or 4x4 pose in the table frame (m); a bare position has no
    orientation, so only a pose gets the body check."""
    pos = {arm: _position(arm, t) for arm, t in targets.items()}
    for arm, p in pos.items():
        for i in range(3):
            if p[i] < limits.workspace_low[i] - 1e-9:
                raise SafetyError(
                    "workspace box",
                    arm,
                    float(p[i]),
                    float(limits.workspace_low[i]),
                    f"TCP {_AXES[i]}={p[i]:.4f} m of {np.round(p, 4).tolist()} is below the box bound "
                    f"{limits.workspace_low[i]:.4f} m",
                )
            if p[i] > limits.workspace_high[i] + 1e-9:
                raise SafetyError(
                    "workspace box",
                    arm,
                    float(p[i]),
                    float(limits.workspace_high[i]),
                    f"TCP {_AXES[i]}={p[i]:.4f} m of {np.round(p, 4).tolist()} is above the box bound "
                    f"{limits.workspace_high[i]:.4f} m",
                )
        pose = np.asarray(targets[arm], dtype=float)
        if pose.shape == (4, 4):
            _check_body_above_table(arm, pose, limits)
    if len(pos) == 2:
        d = float(np.linalg.norm(pos["left"] - pos["right"]))
        if d < limits.min_tcp_distance:
            raise SafetyError(
                "minimum TCP distance",
                "left/right",
                d,
                limits.min_tcp_distance,
                f"TCPs {np.round(pos['left'], 4).tolist()} and {np.round(pos['right'], 4).tolist()} are "
                f"{d:.4f} m apart, below the minimum {limits.min_tcp_distance:.4f} m",
            )


def check_tcp_paths(paths: Mapping[str, object], limits: SafetyLimits = DEFAULT_LIMITS) -> None:
    """``check_tcp_targets`` at every sample of time-aligned TCP paths (arm -> (N, 3) positions or (N, 4, 4)
    poses): the arms must keep their distance, and the bodies off the table, during the motion, not only at
    its end."""
    arr = {}
    for arm, p in paths.items():
        a = np.asarray(p, dtype=float)
        arr[arm] = a if a.ndim == 3 and a.shape[1:] == (4, 4) else a.reshape(-1, 3)
    n = {len(a) for a in arr.values()}
    if len(n) > 1:
        raise SafetyError(
            "path alignment", "/".join(arr), sorted(n), "equal lengths", f"paths have lengths {n}"
        )
    for k in range(n.pop() if n else 0):
        try:
            check_tcp_targets({arm: a[k] for arm, a in arr.items()}, limits)
        except SafetyError as e:
            raise SafetyError(e.limit, e.arm, e.value, e.bound, f"{e.detail} (path sample {k})") from e
