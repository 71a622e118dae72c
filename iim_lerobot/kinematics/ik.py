"""Forward and inverse kinematics of the two Gen3 arms with placo, on the generated ``dual_gen3.urdf``.

IK is local (placo's QP with the joint limits as hard constraints, iterated to convergence), so it is run
from a few starts: the caller's ``q_init`` (or the home pose), then seeded random configurations. A pose
that no start reaches within the tolerance raises ``UnreachableError`` with the residual: the caller must
decide what to do with an unreachable grasp, the solver never returns a silent best effort.

placo reports a failed QP step (an infeasible QP, NaN in its solution) as a ``RuntimeError`` whose message
starts with ``QPError``. One start that fails so is abandoned and the next start is tried; when every start
fails in the solver the target is refused with ``IKSolverError``, an ``UnreachableError`` whose ``reason`` is
placo's message, so that every caller that handles an unreachable target handles a failed solver too.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import placo

from iim_lerobot.kinematics import frames as F
from iim_lerobot.kinematics.safety import DEFAULT_LIMITS, SafetyLimits, check_joint_targets
from iim_lerobot.kinematics.urdf import URDF_PATH

POS_TOL = 1e-3  # m
ROT_TOL_DEG = 1.0


class UnreachableError(ValueError):
    """No IK start reached the target. ``arm``, ``target`` (4x4), ``pos_err`` (m), ``rot_err_deg``, ``q_best``
    (the closest configuration found) and ``reason`` (why, in words) are kept for logs and planners."""

    arm: str
    target: np.ndarray
    q_best: np.ndarray
    pos_err: float
    rot_err_deg: float
    reason: str

    def __init__(
        self,
        arm: str,
        target: np.ndarray,
        pos_err: float,
        rot_err_deg: float,
        q_best: np.ndarray,
        starts: int,
        position_only: bool,
        pos_tol: float,
        rot_tol_deg: float,
        solver_failures: int = 0,
    ):
        self.arm, self.target, self.q_best = arm, np.array(target), np.array(q_best)
        self.pos_err, self.rot_err_deg = float(pos_err), float(rot_err_deg)
        p = np.round(self.target[:3, 3], 4).tolist()
        if position_only:
            what = f"{pos_err:.4f} m off (tolerance {pos_tol:.4f} m, position only)"
        else:
            z = np.round(self.target[:3, 2], 3).tolist()
            what = (
                f"{pos_err:.4f} m and {rot_err_deg:.2f} deg off "
                f"(tolerance {pos_tol:.4f} m / {rot_tol_deg:.2f} deg; tool z {z})"
            )
        self.reason = f"the best of {starts} IK starts is {what}"
        if solver_failures:
            self.reason += f"; placo's QP failed from {solver_failures} of them"
        super().__init__(f"{arm} arm cannot reach target position {p} m: {self.reason}")


class IKSolverError(UnreachableError):
    """placo's QP failed (``QPError``: an infeasible QP, NaN in its solution) from every IK start, so the
    target is refused like an unreachable one. ``reason`` is placo's message; ``q_best`` the joints the
    failing step started from, ``pos_err`` / ``rot_err_deg`` their residual."""

    def __init__(
        self,
        arm: str,
        target: np.ndarray,
        reason: str,
        q_start: np.ndarray,
        pos_err: float,
        rot_err_deg: float,
        starts: int = 1,
    ):
        self.arm, self.target, self.q_best = arm, np.array(target), np.array(q_start)
        self.pos_err, self.rot_err_deg = float(pos_err), float(rot_err_deg)
        self.reason = reason
        p = np.round(self.target[:3, 3], 4).tolist()
        ValueError.__init__(
            self,
            f"{arm} arm cannot reach target position {p} m: the IK solver failed from all {starts} starts "
            f"(first: {reason})",
        )


@dataclass(frozen=True)
class IKResult:
    """One IK attempt: the joints and how far their TCP is from the target."""

    q: np.ndarray
    pos_err: float
    rot_err_deg: float
    iterations: int

    def ok(self, pos_tol: float, rot_tol_deg: float, position_only: bool = False) -> bool:
        return self.pos_err <= pos_tol and (position_only or self.rot_err_deg <= rot_tol_deg)


def _rot_err_deg(R_target: np.ndarray, R: np.ndarray) -> float:
    c = (np.trace(R_target.T @ R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _unit(v: np.ndarray | tuple[float, ...], what: str) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v)
    if not n > 1e-9:
        raise ValueError(f"{what} {v.tolist()} has no direction")
    return v / n


class DualArmKinematics:
    """FK / IK of both arms of the cell. One placo model holds both arms; one arm's IK masks the other's.

    ``pos_tol`` / ``rot_tol_deg`` decide what counts as reached; ``restarts`` is how many seeded random starts
    follow ``q_init`` and the home pose before a target is declared unreachable.
    """

    def __init__(
        self,
        urdf_path: Path | str = URDF_PATH,
        pos_tol: float = POS_TOL,
        rot_tol_deg: float = ROT_TOL_DEG,
        max_iter: int = 60,
        restarts: int = 6,
        seed: int = 0,
    ):
        self.robot = placo.RobotWrapper(str(urdf_path), placo.Flags.ignore_collisions)
        self.robot.set_T_world_fbase(np.eye(4))
        self.pos_tol, self.rot_tol_deg = pos_tol, rot_tol_deg
        self.max_iter, self.restarts, self.seed = max_iter, restarts, seed
        self._idx = {
            arm: np.array([self.robot.get_joint_offset(j) for j in F.ARM_FRAMES[arm].joints])
            for arm in F.ARMS
        }
        self._solvers: dict[tuple[tuple[str, ...], bool, str], tuple[placo.KinematicsSolver, dict]] = {}
        self.q = {arm: F.HOME_Q.copy() for arm in F.ARMS}  # the last configuration written to the model
        for arm in F.ARMS:
            self._set_q(arm, F.HOME_Q)
        self.robot.update_kinematics()

    # ------------------------------------------------------------------------------------------- poses
    @staticmethod
    def top_down(x: float, y: float, z: float, yaw: float) -> np.ndarray:
        """TCP pose of a top-down grasp: tool z straight down, jaws closing along (cos yaw, sin yaw, 0)."""
        c, s = np.cos(yaw), np.sin(yaw)
        T = np.eye(4)
        T[:3, :3] = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
        T[:3, 3] = (x, y, z)
        return T

    @staticmethod
    def horizontal(
        position: np.ndarray | tuple[float, ...], direction: np.ndarray | tuple[float, ...], roll: float = 0.0
    ) -> np.ndarray:
        """TCP pose with the tool z along a horizontal ``direction`` (its vertical part is dropped), e.g. the
        insertion through a handle ring. At ``roll`` 0 the jaws close horizontally (tool y is world up)."""
        d = np.asarray(direction, dtype=float).copy()
        d[2] = 0.0
        z = _unit(d, "horizontal direction")
        x = np.cross([0.0, 0.0, 1.0], z)
        y = np.cross(z, x)
        c, s = np.cos(roll), np.sin(roll)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([c * x + s * y, -s * x + c * y, z])
        T[:3, 3] = np.asarray(position, dtype=float)
        return T

    @staticmethod
    def look_at(
        position: np.ndarray | tuple[float, ...], target: np.ndarray | tuple[float, ...]
    ) -> np.ndarray:
        """Pose at ``position`` whose z looks at ``target`` with x horizontal (a wrist camera's view pose)."""
        p = np.asarray(position, dtype=float)
        z = _unit(np.asarray(target, dtype=float) - p, "view direction")
        x = np.cross(z, [0.0, 0.0, 1.0])
        if np.linalg.norm(x) < 1e-6:  # looking straight up or down
            x = np.array([1.0, 0.0, 0.0])
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
        T[:3, 3] = p
        return T

    # ---------------------------------------------------------------------------------------------- FK
    def _set_q(self, arm: str, q: np.ndarray) -> None:
        state_q = self.robot.state.q
        state_q[self._idx[arm]] = q
        self.robot.state.q = state_q
        self.q[arm] = np.array(q, dtype=float)

    def _get_q(self, arm: str) -> np.ndarray:
        return np.array(self.robot.state.q[self._idx[arm]])

    def _frame(self, arm: str, frame: str) -> str:
        if frame not in ("tcp", "flange"):
            raise ValueError(f"frame must be 'tcp' or 'flange', got {frame!r}")
        return F.ARM_FRAMES[arm].tcp if frame == "tcp" else F.ARM_FRAMES[arm].flange

    def fk(self, arm: str, q: np.ndarray | list[float], frame: str = "tcp") -> np.ndarray:
        """T_world_tcp (4x4, table frame) of one arm at joints q (6,); ``frame='flange'``: the tool plate."""
        F.check_arm(arm)
        q = np.asarray(q, dtype=float)
        if q.shape != (6,):
            raise ValueError(f"{arm} joint vector must have shape (6,), got {q.shape}")
        self._set_q(arm, q)
        self.robot.update_kinematics()
        return np.array(self.robot.get_T_world_frame(self._frame(arm, frame)))

    # ---------------------------------------------------------------------------------------------- IK
    def _solver(
        self, arms: tuple[str, ...], position_only: bool, frame: str
    ) -> tuple[placo.KinematicsSolver, dict]:
        key = (arms, position_only, frame)
        if key not in self._solvers:
            solver = placo.KinematicsSolver(self.robot)
            solver.mask_fbase(True)
            solver.enable_joint_limits(True)
            solver.enable_velocity_limits(False)
            for other in F.ARMS:
                if other not in arms:
                    for j in F.ARM_FRAMES[other].joints:
                        solver.mask_dof(j)
            tasks = {}
            for arm in arms:
                name = self._frame(arm, frame)
                if position_only:
                    tasks[arm] = solver.add_position_task(name, np.zeros(3))
                    tasks[arm].configure(f"{name}_position", "soft", 1.0)
                else:
                    tasks[arm] = solver.add_frame_task(name, np.eye(4))
                    # Orientation (rad) weighs less than position (m): the QP then walks the TCP into
                    # place first and turns the tool on the way, which converges more often from far starts.
                    tasks[arm].configure(name, "soft", 1.0, 0.1)
            solver.add_regularization_task(1e-6)
            self._solvers[key] = (solver, tasks)
        return self._solvers[key]

    def _set_targets(self, tasks: dict, targets: Mapping[str, np.ndarray], position_only: bool) -> None:
        for arm, T in targets.items():
            if position_only:
                tasks[arm].target_world = np.asarray(T)[:3, 3].copy()
            else:
                tasks[arm].T_world_frame = np.asarray(T)

    def _errors(self, arm: str, T: np.ndarray, frame: str) -> tuple[float, float]:
        cur = self.robot.get_T_world_frame(self._frame(arm, frame))
        return float(np.linalg.norm(cur[:3, 3] - T[:3, 3])), _rot_err_deg(T[:3, :3], cur[:3, :3])

    def _iterate(
        self, targets: Mapping[str, np.ndarray], q0: Mapping[str, np.ndarray], position_only: bool, frame: str
    ) -> dict[str, IKResult]:
        """Run placo from q0 until every target is met (tightly) or the step stalls. Raises ``IKSolverError``
        (naming the first arm of ``targets``) when placo's QP fails."""
        arms = tuple(a for a in F.ARMS if a in targets)
        solver, tasks = self._solver(arms, position_only, frame)
        self._set_targets(tasks, targets, position_only)
        for arm in arms:
            self._set_q(arm, np.clip(q0[arm], F.JOINT_LOWER, F.JOINT_UPPER))
        # placo keeps the joint limits as hard constraints on the masked arm too, whose joints the QP holds
        # still: a masked arm 1e-9 rad outside them (left there by ``fk`` of such joints, e.g. read from the
        # robot) makes every QP infeasible. Its pose does not enter this IK, so it is clipped as well.
        for arm in F.ARMS:
            if arm not in arms:
                self._set_q(arm, np.clip(self.q[arm], F.JOINT_LOWER, F.JOINT_UPPER))
        self.robot.update_kinematics()
        it = 0
        errs = {arm: self._errors(arm, targets[arm], frame) for arm in arms}
        best, since_best = np.inf, 0
        for it in range(1, self.max_iter + 1):  # noqa: B007 - the count is reported
            q_before = np.array(self.robot.state.q)
            try:
                solver.solve(True)
            except RuntimeError as e:  # placo's QPError (solve takes no argument of ours to get wrong)
                raise self._failed(arms, targets, q_before, errs, str(e)) from e
            if not np.all(np.isfinite(self.robot.state.q)):
                raise self._failed(arms, targets, q_before, errs, "placo returned non-finite joints")
            self.robot.update_kinematics()
            errs = {arm: self._errors(arm, targets[arm], frame) for arm in arms}
            if all(e[0] < 1e-6 and (position_only or e[1] < 1e-4) for e in errs.values()):
                break  # converged tightly
            if np.max(np.abs(np.array(self.robot.state.q) - q_before)) < 1e-7:
                break  # stalled: a joint limit or the workspace boundary holds the TCP off the target
            cost = sum(e[0] + (0.0 if position_only else np.radians(e[1]) * 0.1) for e in errs.values())
            best, since_best = (cost, 0) if cost < best * (1 - 1e-3) else (best, since_best + 1)
            if since_best >= 6:
                break  # creeping along a limit without real progress: let the next start try
        out = {}
        for arm in arms:
            q = self._get_q(arm)
            self.q[arm] = q
            out[arm] = IKResult(q, errs[arm][0], errs[arm][1], it)
        return out

    def _failed(
        self,
        arms: tuple[str, ...],
        targets: Mapping[str, np.ndarray],
        q_before: np.ndarray,
        errs: Mapping[str, tuple[float, float]],
        reason: str,
    ) -> IKSolverError:
        """Put the model back at the joints a failed QP step started from (placo may have written NaN) and
        return the refusal of the first arm's target."""
        self.robot.state.q = q_before
        for arm in arms:
            self.q[arm] = self._get_q(arm)
        self.robot.update_kinematics()
        arm = arms[0]
        return IKSolverError(arm, targets[arm], reason, self.q[arm], *errs[arm])

    def _starts(self, arm: str, T: np.ndarray, q_init: np.ndarray | None) -> list[np.ndarray]:
        """IK starts, most natural first: the caller's q_init, the home pose with joint 1 turned towards the
        target, the home pose, then seeded random configurations."""
        starts = [np.asarray(q_init, dtype=float)] if q_init is not None else []
        p_base = np.linalg.inv(F.base_pose(arm)) @ np.append(T[:3, 3], 1.0)
        aimed = F.HOME_Q.copy()
        # Joint 1 turns clockwise seen from above (its z axis points down), hence the minus.
        aimed[0] = -np.arctan2(p_base[1], p_base[0])
        starts += [aimed, F.HOME_Q.copy()]
        # Random starts: continuous joints within +-pi (enough for any orientation), the others in range.
        rng = np.random.default_rng(self.seed)
        lo = np.maximum(F.JOINT_LOWER, -np.pi)
        hi = np.minimum(F.JOINT_UPPER, np.pi)
        starts += [rng.uniform(lo, hi) for _ in range(self.restarts)]
        return starts

    def _check_target(self, arm: str, T: np.ndarray) -> np.ndarray:
        F.check_arm(arm)
        T = np.asarray(T, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"{arm} target must be a finite 4x4 pose, got shape {T.shape}")
        return T

    @staticmethod
    def _check_q_init(arm: str, q_init: object) -> np.ndarray | None:
        if q_init is None:
            return None
        q = np.asarray(q_init, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ValueError(f"{arm} q_init must be 6 finite joint angles, got {q.tolist()}")
        return q

    def solve(
        self,
        arm: str,
        T_target: np.ndarray,
        q_init: np.ndarray | None = None,
        position_only: bool = False,
        frame: str = "tcp",
    ) -> np.ndarray:
        """Joints (6,) that put the arm's TCP (or flange) at ``T_target`` (4x4, table frame) within the
        tolerance, inside the joint limits. Raises ``UnreachableError`` naming the arm and the residual, or
        ``IKSolverError`` with placo's message when its QP fails from every start."""
        T = self._check_target(arm, T_target)
        best: IKResult | None = None
        failures: list[IKSolverError] = []
        starts = self._starts(arm, T, self._check_q_init(arm, q_init))
        for q0 in starts:
            try:
                r = self._iterate({arm: T}, {arm: q0}, position_only, frame)[arm]
            except IKSolverError as e:
                failures.append(e)
                continue
            if r.ok(self.pos_tol, self.rot_tol_deg, position_only):
                return r.q
            if (
                best is None
                or r.pos_err + np.radians(r.rot_err_deg) * 0.1
                < best.pos_err + np.radians(best.rot_err_deg) * 0.1
            ):
                best = r
        if best is None:
            e = failures[0]
            raise IKSolverError(arm, T, e.reason, e.q_best, e.pos_err, e.rot_err_deg, len(starts)) from e
        raise UnreachableError(
            arm,
            T,
            best.pos_err,
            best.rot_err_deg,
            best.q,
            len(starts),
            position_only,
            self.pos_tol,
            self.rot_tol_deg,
            len(failures),
        )

    def reachable(
        self,
        arm: str,
        T_target: np.ndarray,
        q_init: np.ndarray | None = None,
        position_only: bool = False,
        frame: str = "tcp",
    ) -> np.ndarray | None:
        """``solve`` for planners and maps: the joints, or None when the target is unreachable."""
        try:
            return self.solve(arm, T_target, q_init=q_init, position_only=position_only, frame=frame)
        except UnreachableError:
            return None

    def solve_top_down(
        self,
        arm: str,
        xyz: np.ndarray | tuple[float, float, float],
        yaw: float,
        q_init: np.ndarray | None = None,
    ) -> np.ndarray:
        """Joints for a top-down grasp at ``xyz`` with jaw yaw ``yaw`` (rad). Joint 6 spans +-2 pi, so every
        yaw is available wherever the position is; the symmetric yaw + pi needs no separate try."""
        x, y, z = (float(v) for v in xyz)
        return self.solve(arm, self.top_down(x, y, z, yaw), q_init=q_init)

    def solve_both(
        self,
        targets: Mapping[str, np.ndarray],
        q_init: Mapping[str, np.ndarray] | None = None,
        position_only: bool = False,
        frame: str = "tcp",
    ) -> dict[str, np.ndarray]:
        """Joints of both arms for simultaneous targets (arm -> 4x4), e.g. the p2 grasp or the lift of
        insert-and-lift. One QP moves both arms (the place for future coupling tasks); an arm that fails
        there is retried alone from its other starts. Raises ``UnreachableError`` for the first arm (left,
        then right) that no start reaches, so a dual motion is refused as a whole."""
        T = {arm: self._check_target(arm, t) for arm, t in targets.items()}
        q_init = {arm: self._check_q_init(arm, q) for arm, q in (q_init or {}).items()}
        q0 = {arm: q if (q := q_init.get(arm)) is not None else F.HOME_Q for arm in T}
        try:
            res: dict[str, IKResult] = self._iterate(T, q0, position_only, frame)
        except IKSolverError:
            res = {}  # the joint QP failed: each arm from its own starts
        out = {}
        for arm in F.ARMS:
            if arm not in T:
                continue
            if arm in res and res[arm].ok(self.pos_tol, self.rot_tol_deg, position_only):
                out[arm] = res[arm].q
            else:
                out[arm] = self.solve(
                    arm, T[arm], q_init=q_init.get(arm), position_only=position_only, frame=frame
                )
        return out

    # ------------------------------------------------------------------------------------- trajectories
    def trajectory(
        self,
        arm: str,
        q_start: np.ndarray,
        q_goal: np.ndarray,
        max_joint_speed: float | None = None,
        dt: float = 0.02,
        limits: SafetyLimits = DEFAULT_LIMITS,
    ) -> np.ndarray:
        """Joint waypoints (N+1, 6) from q_start to q_goal, linear in joint space, one per ``dt`` s, timed so
        that no joint exceeds min(max_joint_speed, limits.max_joint_speed, its hardware limit): the slowest
        joint sets the duration and all joints arrive together. Both ends are checked against the joint limits
        first (``SafetyError``); a linear path between two in-limit points stays within the limits."""
        return joint_trajectory(arm, q_start, q_goal, max_joint_speed, dt, limits)


def joint_trajectory(
    arm: str,
    q_start: np.ndarray,
    q_goal: np.ndarray,
    max_joint_speed: float | None = None,
    dt: float = 0.02,
    limits: SafetyLimits = DEFAULT_LIMITS,
) -> np.ndarray:
    """Module-level ``DualArmKinematics.trajectory`` (it needs no model)."""
    F.check_arm(arm)
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    q0, q1 = np.asarray(q_start, dtype=float), np.asarray(q_goal, dtype=float)
    check_joint_targets({arm: q0}, limits)
    check_joint_targets({arm: q1}, limits)
    # A caller may only slow down: the bound never exceeds the safety limits' own speed bound.
    cap = (
        limits.max_joint_speed
        if max_joint_speed is None
        else min(float(max_joint_speed), limits.max_joint_speed)
    )
    if not cap > 0:
        raise ValueError(f"max_joint_speed must be positive, got {max_joint_speed}")
    bound = np.minimum(limits.velocity_limits, cap)
    duration = float(np.max(np.abs(q1 - q0) / bound))
    n = max(1, int(np.ceil(duration / dt - 1e-9)))
    s = np.linspace(0.0, 1.0, n + 1)[:, None]
    return q0 + s * (q1 - q0)
