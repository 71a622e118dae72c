"""``PrimitivePlanner``: the macro actions sequenced into arm and gripper commands (a ``plans.Plan``), the
same for sim and Kortex.

Every joint target comes from the IK of ``iim_lerobot.kinematics`` and the geometry mirrors the simulated
primitives of ``iim_lerobot.sim.world`` (lift height, release heights, place points, insertion distances are
imported from there: one source of truth).

``PrimitivePlanner.plan`` raises :class:`UnreachableWaypointError` (a ``UnreachableError`` naming the
waypoint, the arm and the reason) when IK cannot reach a waypoint or placo's QP fails there
(``IKSolverError``, e.g. an infeasible QP); ``PrimitivePlanner.check`` raises ``SafetyError`` (naming the
limit and the waypoint) when a target or any sample of any trajectory breaks the safety limits. Both run
before the first command is sent, so a refused action moves nothing.

Waypoints of each primitive (arm moves are ``joint`` = linear in joint space, or ``cartesian`` = IK samples
every ``CARTESIAN_STEP`` along a straight TCP line, orientation slerped):

- p1 (right arm) / p2 (both arms at once): open, ``pre_grasp`` (joint, ``approach`` above the grasp, tool
  down), ``grasp`` (cartesian descent), close, ``lift`` (cartesian, to ``LIFT_HEIGHT``), ``place`` (joint, at
  the lift height above the place point; p2 shifts both grippers so that their midpoint goes there), ``lower``
  (cartesian, to the release height; for p2 the lowest set-down height ``RELEASE_HEIGHT_P2``: the world stops
  lowering earlier when the filler rests on the table, a real robot would stop on the wrist force), open,
  ``retreat`` (cartesian, ``approach`` up), ``ready`` (joint).
- end (both): close (the closed gripper is a finger), ``insert_approach`` (joint, ``INSERT_APPROACH`` before
  the ring centre, tool z along the insertion direction), ``insert`` (cartesian, ``INSERT_DEPTH`` past the
  centre), ``rise`` (cartesian, 5 cm up), ``insert_lift`` (cartesian, ``INSERT_SPACING`` apart at
  ``INSERT_LIFT_HEIGHT`` above ``KNOT_POINT``, the finger turned level pointing outwards, the world's knot
  pose, or pointing up: a finger whose tip points down would let the handle slide off on the real robot).
- knot 1: right opens, ``pre_goal`` (joint, ``KNOT_APPROACH`` before the goal), ``goal`` (cartesian), close,
  ``draw`` (cartesian), then the left arm ``back_off`` (cartesian) -- the world's knot proxy moves.
- knot 2: right ``rotate`` (joint, 90 deg about the tool axis), left opens, ``pre_goal``, ``goal``, close,
  ``pull`` (both apart).

Orientation decisions (``decisions`` in the README):

- A straight-down TCP at the 0.55 m lift height is out of reach of both arms (joint 5). Every top-down
  waypoint therefore takes the smallest tilt of the tool axis, in ``TILT_STEP_DEG`` steps up to
  ``max_tilt_deg`` (25 deg by default), that IK reaches, trying the direction away from the arm's base first
  (that brings the wrist closer to the base). Grasps at table height are reached at 0 deg; the tilt of every
  waypoint is reported in the plan (``ArmMove.tilt_deg``) and so in what ``send_action`` returns.
- Insertion and knot approaches keep the tool axis on the required direction and search the roll about it
  (a closed 2F-85 is a finger; its roll does not matter to the bag).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from iim_lerobot.kinematics.gripper import body_lowest_z
from iim_lerobot.kinematics.ik import DualArmKinematics, UnreachableError
from iim_lerobot.kinematics.safety import (
    DEFAULT_LIMITS,
    SafetyError,
    SafetyLimits,
    check_joint_targets,
    check_joint_trajectory,
    check_tcp_paths,
)
from iim_lerobot.task import actions as A
from iim_lerobot.task.primitives import (
    ARMS,
    INSERT_APPROACH,
    INSERT_DEPTH,
    INSERT_LIFT_HEIGHT,
    INSERT_SPACING,
    KNOT_APPROACH,
    KNOT_BACK_OFF,
    KNOT_DRAW,
    KNOT_OUTWARDS,
    KNOT_POINT,
    KNOT_PULL,
    LIFT_HEIGHT,
    PLACE_POINTS,
    RELEASE_HEIGHT,
    RELEASE_HEIGHT_P2,
)
from scipy.spatial.transform import Rotation, Slerp

from .plans import GRIPPER_CLOSED, GRIPPER_OPEN, ArmMove, Plan, PlanBuilder, UnreachableWaypointError
from .poses import along, away_from_base, axis_rotation, tilted, unwrap_continuous

# Where each arm waits: tool down 40 cm above the table, just outside the top image (|x| > 0.377 m) so that it
# neither hides the bag from C_right nor stands in the left arm's side-view sweep.
READY_TCP: dict[str, tuple[float, float, float]] = {
    "right": (0.42, -0.25, 0.40),
    "left": (-0.42, -0.25, 0.40),
}
APPROACH = 0.10  # m above a grasp (pre-grasp) and above a release (retreat)
HOME_PART = 0.05  # m each gripper backs away from the other before going home from close by (the knot)
INSERT_RISE = 0.05  # m, the world's rise after the insertion, before the lift
CARTESIAN_STEP = 0.01  # m between IK samples on straight TCP segments
TILT_STEP_DEG = 5.0
MAX_TILT_DEG = 25.0  # grasp waypoints (pre-grasp, grasp): the jaws still close round the grasp point
MAX_CARRY_TILT_DEG = 60.0  # carry waypoints (lift, place, lower, retreat): the held bag hangs from the jaws
TILT_AZIMUTHS_DEG = (0.0, 45.0, -45.0, 90.0, -90.0, 180.0)  # relative to "away from the base", tried in order
JOINT_SPEED = 0.4  # rad/s planned, under the 0.5 rad/s software cap of the safety limits
TCP_SPEED = 0.10  # m/s planned along straight segments
DT = 0.05  # s between trajectory samples of joint moves
ROLLS_DEG = (0.0, 30.0, -30.0, 60.0, -60.0, 90.0, -90.0, 120.0, -120.0, 150.0, -150.0, 180.0)
# Finger pitch (deg above the horizontal) tried for the insert-and-lift end pose, in order: a closed gripper
# through a handle ring holds it only while its tip does not point down.
LIFT_PITCHES_DEG = (0.0, 10.0, 20.0, 30.0, -10.0)
KNOT_YAWS_DEG = (0.0, 30.0, -30.0, 60.0, -60.0)  # approach directions of a knot goal around +y


# ------------------------------------------------------------------------------------------------ planner
class PrimitivePlanner:
    """Plans macro actions and view sweeps through IK and checks them against the safety limits.

    Args:
        kin: the IK model (one is built when None).
        limits: the safety limits every plan is checked against.
        joint_speed: planned joint speed (rad/s); a value above the limits' speed bound is refused by
            ``check``.
        tcp_speed: planned TCP speed on straight segments (m/s).
        max_tilt_deg: largest tool tilt a top-down waypoint may take (see the module docstring).
        approach: pre-grasp / retreat height above the grasp / release point (m).
        dt: sample period of joint moves (s).
    """

    def __init__(
        self,
        kin: DualArmKinematics | None = None,
        limits: SafetyLimits = DEFAULT_LIMITS,
        joint_speed: float = JOINT_SPEED,
        tcp_speed: float = TCP_SPEED,
        max_tilt_deg: float = MAX_TILT_DEG,
        max_carry_tilt_deg: float = MAX_CARRY_TILT_DEG,
        approach: float = APPROACH,
        dt: float = DT,
    ):
        self.kin = kin if kin is not None else DualArmKinematics()
        self.limits = limits
        self.joint_speed, self.tcp_speed = float(joint_speed), float(tcp_speed)
        self.max_tilt_deg, self.max_carry_tilt_deg = float(max_tilt_deg), float(max_carry_tilt_deg)
        self.approach, self.dt = float(approach), float(dt)
        if not (self.joint_speed > 0 and self.tcp_speed > 0 and self.dt > 0):
            raise ValueError("joint_speed, tcp_speed and dt must be positive")
        self.ready_q: dict[str, np.ndarray] = {}
        for arm in ARMS:
            T = self.kin.top_down(*READY_TCP[arm], 0.0 if arm == "right" else np.pi)
            self.ready_q[arm] = self._solve("ready", arm, T, None)

    # -------------------------------------------------------------------------------------- kinematics
    def fk(self, arm: str, q: np.ndarray, frame: str = "tcp") -> np.ndarray:
        return self.kin.fk(arm, np.asarray(q, float), frame=frame)

    def _solve(
        self, label: str, arm: str, T: np.ndarray, q_seed: np.ndarray | None, frame: str = "tcp"
    ) -> np.ndarray:
        try:
            return self.kin.solve(arm, T, q_init=q_seed, frame=frame)
        except UnreachableError as e:
            raise UnreachableWaypointError(f"{label}/{arm}", e, "nominal pose") from e

    def _solve_first(
        self,
        label: str,
        arm: str,
        candidates: Sequence[tuple[np.ndarray, float]],
        q_seed: np.ndarray | None,
        tried: str,
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """The first (pose, tilt) candidate IK reaches: (q, pose, tilt). Raises naming the waypoint."""
        first: UnreachableError | None = None
        for T, tilt in candidates:
            try:
                return self.kin.solve(arm, T, q_init=q_seed), T, tilt
            except UnreachableError as e:
                first = first or e
        assert first is not None
        raise UnreachableWaypointError(f"{label}/{arm}", first, tried)

    def solve_top_down(
        self,
        label: str,
        arm: str,
        xyz: np.ndarray,
        yaw: float,
        q_seed: np.ndarray | None,
        max_tilt_deg: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """Smallest tilt (<= ``max_tilt_deg``, default the grasp limit) of a top-down pose that IK reaches,
        in ``TILT_STEP_DEG`` steps, away from the base first."""
        limit = self.max_tilt_deg if max_tilt_deg is None else float(max_tilt_deg)
        T0 = self.kin.top_down(*np.asarray(xyz, float), yaw)
        az0 = away_from_base(arm, np.asarray(xyz, float))
        cands: list[tuple[np.ndarray, float]] = [(T0, 0.0)]
        for k in range(1, int(np.floor(limit / TILT_STEP_DEG + 1e-9)) + 1):
            tilt = k * TILT_STEP_DEG
            cands += [(tilted(T0, tilt, az0 + np.radians(daz)), tilt) for daz in TILT_AZIMUTHS_DEG]
        return self._solve_first(label, arm, cands, q_seed, f"tilt 0..{limit:g} deg")

    def solve_carry(
        self, label: str, arm: str, xyz: np.ndarray, yaw: float, q_seed: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """``solve_top_down`` with the carry tilt limit (the gripper holds the bag)."""
        return self.solve_top_down(label, arm, xyz, yaw, q_seed, self.max_carry_tilt_deg)

    def solve_along(
        self, label: str, arm: str, xyz: np.ndarray, direction: np.ndarray, q_seed: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """Tool z along ``direction`` at ``xyz``; the roll about it is searched (reported as tilt 0)."""
        cands = [(along(xyz, direction, r), 0.0) for r in ROLLS_DEG]
        # rolls that keep the gripper body off the table first (a level finger low over the table needs
        # the body's thin side down); if none does, the plan's check names the limit
        cands.sort(key=lambda c: body_lowest_z(c[0]) < self.limits.table_clearance)
        return self._solve_first(
            label, arm, cands, q_seed, f"rolls {list(ROLLS_DEG)} deg about the tool axis"
        )

    # ------------------------------------------------------------------------------------- trajectories
    def _joint_move(
        self,
        label: str,
        q_now: Mapping[str, np.ndarray],
        goals: Mapping[str, np.ndarray],
        tcp: Mapping[str, np.ndarray],
        tilt: Mapping[str, float] | None = None,
    ) -> ArmMove:
        goals = {a: unwrap_continuous(goals[a], q_now[a]) for a in goals}
        dq = max(float(np.max(np.abs(np.asarray(goals[a]) - q_now[a]))) for a in goals)
        n = max(1, int(np.ceil(dq / self.joint_speed / self.dt - 1e-9)))
        s = np.linspace(0.0, 1.0, n + 1)[:, None]
        traj = {a: q_now[a] + s * (np.asarray(goals[a], float) - q_now[a]) for a in goals}
        return ArmMove(
            label, "joint", traj, self.dt, {a: np.array(T) for a, T in tcp.items()}, dict(tilt or {})
        )

    def _line_move(
        self,
        label: str,
        q_now: Mapping[str, np.ndarray],
        goals: Mapping[str, np.ndarray],
        tilt: Mapping[str, float] | None = None,
    ) -> ArmMove:
        """Straight TCP lines from the current poses to ``goals`` (arm -> 4x4), IK every CARTESIAN_STEP with
        the orientation slerped; one uniform dt keeps every arm's joints and TCP under the planned speeds."""
        start = {a: self.fk(a, q_now[a]) for a in goals}
        length = {a: float(np.linalg.norm(goals[a][:3, 3] - start[a][:3, 3])) for a in goals}
        n = max(1, int(np.ceil(max(length.values()) / CARTESIAN_STEP)))
        traj: dict[str, np.ndarray] = {}
        for a, T1 in goals.items():
            T0 = start[a]
            slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))
            q = np.asarray(q_now[a], float)
            rows = [q.copy()]
            for k in range(1, n + 1):
                s = k / n
                T = np.eye(4)
                T[:3, :3] = slerp([s]).as_matrix()[0]
                T[:3, 3] = T0[:3, 3] + s * (T1[:3, 3] - T0[:3, 3])
                try:
                    q = self.kin.solve(a, T, q_init=q)
                except UnreachableError as e:
                    raise UnreachableWaypointError(f"{label}/{a}", e, f"straight line, sample {k}/{n}") from e
                rows.append(q)
            traj[a] = np.array(rows)
        step_q = max(float(np.max(np.abs(np.diff(t, axis=0)))) for t in traj.values())
        dt = max(step_q / self.joint_speed, max(length.values()) / n / self.tcp_speed, 1e-3)
        return ArmMove(
            label, "cartesian", traj, dt, {a: np.array(T) for a, T in goals.items()}, dict(tilt or {})
        )

    # ------------------------------------------------------------------------------------------- plans
    def plan(
        self,
        action: np.ndarray | A.MacroAction,
        q_now: Mapping[str, np.ndarray],
        gripper_now: Mapping[str, float] | None = None,
    ) -> Plan:
        """Plan one macro action from the current joints. Raises ``ValueError`` for a malformed action and
        ``UnreachableWaypointError`` for a waypoint IK cannot reach. Call :meth:`check` before executing."""
        a = action if isinstance(action, A.MacroAction) else A.decode(np.asarray(action, float))
        b = PlanBuilder(self, q_now, gripper_now)
        if a.kind in (A.Primitive.P1, A.Primitive.P2):
            self._pick_and_place(b, a)
        elif a.kind is A.Primitive.END:
            self._insert_and_lift(b, a)
        else:
            self._knot(b, a)
        vec = action.copy() if isinstance(action, np.ndarray) else A.encode(a)
        return b.plan(a.kind.name.lower(), vec)

    def _pick_and_place(self, b: PlanBuilder, a: A.MacroAction) -> None:
        arms = ("right",) if a.kind is A.Primitive.P1 else ("right", "left")
        grasp = {"right": (np.asarray(a.R, float), a.theta_R), "left": (np.asarray(a.L, float), a.theta_L)}
        for arm in arms:
            b.grip("open", arm, GRIPPER_OPEN)
        pre, pts, yaws = {}, {}, {}
        for arm in arms:
            p, yaw = grasp[arm]
            pts[arm], yaws[arm] = p, yaw
            pre[arm] = self.solve_top_down("pre_grasp", arm, p + [0, 0, self.approach], yaw, b.q[arm])
        b.joint("pre_grasp", pre)
        b.line(
            "grasp", {arm: self.solve_top_down("grasp", arm, pts[arm], yaws[arm], b.q[arm]) for arm in arms}
        )
        for arm in arms:
            b.grip("close", arm, GRIPPER_CLOSED)
        up = {arm: np.array([pts[arm][0], pts[arm][1], LIFT_HEIGHT]) for arm in arms}
        b.line("lift", {arm: self.solve_carry("lift", arm, up[arm], yaws[arm], b.q[arm]) for arm in arms})
        shift = np.zeros(3)
        if int(a.place) != 0:
            mid = np.mean([up[arm][:2] for arm in arms], axis=0)
            shift[:2] = PLACE_POINTS[int(a.place)] - mid
            b.joint(
                "place",
                {arm: self.solve_carry("place", arm, up[arm] + shift, yaws[arm], b.q[arm]) for arm in arms},
            )
        z_rel = RELEASE_HEIGHT_P2 if len(arms) == 2 else RELEASE_HEIGHT
        low = {arm: np.array([*(up[arm] + shift)[:2], z_rel]) for arm in arms}
        b.line("lower", {arm: self.solve_carry("lower", arm, low[arm], yaws[arm], b.q[arm]) for arm in arms})
        for arm in arms:
            b.grip("release", arm, GRIPPER_OPEN)
        b.line(
            "retreat",
            {
                arm: self.solve_carry("retreat", arm, low[arm] + [0, 0, self.approach], yaws[arm], b.q[arm])
                for arm in arms
            },
        )
        b.joint_q("ready", {arm: self.ready_q[arm] for arm in arms})

    def _insert_and_lift(self, b: PlanBuilder, a: A.MacroAction) -> None:
        rings = {"right": (np.asarray(a.R, float), np.asarray(a.n_R, float)),
                 "left": (np.asarray(a.L, float), np.asarray(a.n_L, float))}  # fmt: skip
        for arm in ARMS:
            b.grip("close", arm, GRIPPER_CLOSED)  # the closed gripper goes through the ring like a finger
        start = {arm: c - INSERT_APPROACH * n for arm, (c, n) in rings.items()}
        end = {arm: c + INSERT_DEPTH * n for arm, (c, n) in rings.items()}
        b.joint(
            "insert_approach",
            {
                arm: self.solve_along("insert_approach", arm, start[arm], rings[arm][1], b.q[arm])
                for arm in ARMS
            },
        )
        b.line_keep("insert", {arm: end[arm] for arm in ARMS})
        b.line_keep("rise", {arm: end[arm] + [0, 0, INSERT_RISE] for arm in ARMS})
        side = {"right": 1.0, "left": -1.0}
        kx, ky = KNOT_POINT  # the world lifts the bag to the knotting point above the table centre
        top = {arm: np.array([kx + side[arm] * INSERT_SPACING / 2, ky, INSERT_LIFT_HEIGHT]) for arm in ARMS}
        lift = {}
        for arm in ARMS:
            n_h = KNOT_OUTWARDS[arm]  # the world's knot pose: level, pointing outwards
            cands = []
            for pitch in LIFT_PITCHES_DEG:  # the finger level or pointing up keeps the handle on it
                d = n_h * np.cos(np.radians(pitch)) + [0, 0, np.sin(np.radians(pitch))]
                cands += [(along(top[arm], d, r), abs(pitch)) for r in ROLLS_DEG]
            lift[arm] = self._solve_first(
                "insert_lift", arm, cands, b.q[arm], f"finger pitch {LIFT_PITCHES_DEG} deg"
            )
        b.line_or_free("insert_lift", lift)

    def _knot(self, b: PlanBuilder, a: A.MacroAction) -> None:
        goal = np.asarray(a.goal, float)
        if a.kind is A.Primitive.KNOT1:
            arm = "right"
        else:
            arm = "left"
            T = self.fk("right", b.q["right"])
            # 90 deg about the tool axis
            T[:3, :3] = T[:3, :3] @ axis_rotation(np.array([0.0, 0.0, 1.0]), np.pi / 2)
            b.joint(
                "rotate", {"right": self._solve_first("rotate", "right", [(T, 0.0)], b.q["right"], "nominal")}
            )
        b.grip("open", arm, GRIPPER_OPEN)
        cands = []
        for yaw in KNOT_YAWS_DEG:
            d = np.array([-np.sin(np.radians(yaw)), np.cos(np.radians(yaw)), 0.0])  # +y turned by yaw
            cands += [(along(goal - KNOT_APPROACH * d, d, r), 0.0) for r in ROLLS_DEG]
        q, T, _ = self._solve_first("pre_goal", arm, cands, b.q[arm], "approach yaws and rolls")
        b.joint_q("pre_goal", {arm: q}, {arm: T})
        b.line_keep("goal", {arm: goal})
        b.grip("close", arm, GRIPPER_CLOSED)
        if a.kind is A.Primitive.KNOT1:
            b.line_keep("draw", {"right": goal + KNOT_DRAW})
            left = self.fk("left", b.q["left"])[:3, 3]
            b.line_keep("back_off", {"left": left + KNOT_BACK_OFF})
        else:
            pr, pl = self.fk("right", b.q["right"])[:3, 3], self.fk("left", b.q["left"])[:3, 3]
            b.line_keep("pull", {"right": pr + [KNOT_PULL, 0, 0], "left": pl - [KNOT_PULL, 0, 0]})

    def plan_home(
        self, q_now: Mapping[str, np.ndarray], gripper_now: Mapping[str, float] | None = None
    ) -> Plan:
        """Open both grippers and bring both arms to the ready pose (before an episode)."""
        b = PlanBuilder(self, q_now, gripper_now)
        for arm in ARMS:
            b.grip("open", arm, GRIPPER_OPEN)
        tcp = {arm: self.fk(arm, b.q[arm])[:3, 3] for arm in ARMS}
        gap = tcp["right"] - tcp["left"]
        if float(np.linalg.norm(gap)) < self.limits.min_tcp_distance + HOME_PART:
            # after the knot the grippers sit a few cm apart: part them in a straight line first
            u = gap / max(float(np.linalg.norm(gap)), 1e-9)
            b.line_keep("part", {"right": tcp["right"] + HOME_PART * u, "left": tcp["left"] - HOME_PART * u})
        # one arm at a time, along a straight line where IK follows it: a joint move from a lift or knot
        # pose can swing the wrist above the workspace box or the jaws across the other arm's
        for arm in ARMS:
            q = self.ready_q[arm]
            if np.max(np.abs(b.q[arm] - q)) > 1e-6:
                b.line_or_free("ready", {arm: (q, self.fk(arm, q), 0.0)})
        return b.plan("home", None)

    def plan_views(
        self,
        q_now: Mapping[str, np.ndarray],
        view_q: Sequence[np.ndarray],
        cameras: Sequence[str],
        gripper_now: Mapping[str, float] | None = None,
        top: np.ndarray | None = None,
    ) -> Plan:
        """The observation sweep: (optionally the right arm to the ``top`` view joints and back), then the
        left arm through every view (a ``Capture`` at each) and back to its ready pose."""
        b = PlanBuilder(self, q_now, gripper_now)
        if top is not None:
            b.joint_q("top_view", {"right": np.asarray(top, float)})
            b.capture("top", "right", "top")
            b.joint_q("ready", {"right": self.ready_q["right"]})
        for k, (q, cam) in enumerate(zip(view_q, cameras, strict=True)):
            b.joint_q(f"view_{k:02d}", {"left": np.asarray(q, float)})
            b.capture(cam, "left", cam)
        b.joint_q("ready", {"left": self.ready_q["left"]})
        return b.plan("observe", None)

    # -------------------------------------------------------------------------------------------- check
    def check(self, plan: Plan) -> Plan:
        """Refuse the plan (``SafetyError`` naming the limit and the waypoint) unless every target and every
        trajectory sample respects the joint limits, the speed bound, the workspace box and the minimum TCP
        distance (the idle arm counted where it stands), and each move starts where the arm is."""
        q = {a: np.asarray(v, float) for a, v in plan.q_start.items()}
        limits = self.limits_for(plan)
        for m in plan.moves:
            try:
                self.check_move(m, q, limits)
            except SafetyError as e:
                raise SafetyError(
                    e.limit, e.arm, e.value, e.bound, f"{e.detail} (waypoint '{m.label}')"
                ) from e
            for arm, traj in m.trajectories.items():
                q[arm] = traj[-1]
        plan.checked = True
        return plan

    def limits_for(self, plan: Plan) -> SafetyLimits:
        """The knot primitives, and the way home from a knot that left the grippers closer than the usual
        limit, are checked with the knot's inter-gripper distance (``SafetyLimits.for_knot``); everything
        else with the planner's limits."""
        if plan.kind.startswith("knot"):
            return self.limits.for_knot()
        if plan.kind == "home" and all(arm in plan.q_start for arm in ARMS):
            tcp = [self.fk(arm, plan.q_start[arm])[:3, 3] for arm in ARMS]
            if float(np.linalg.norm(tcp[0] - tcp[1])) < self.limits.min_tcp_distance:
                return self.limits.for_knot()
        return self.limits

    def check_move(self, m: ArmMove, q: Mapping[str, np.ndarray], limits: SafetyLimits | None = None) -> None:
        """The checks of :meth:`check` for one move, from the joints ``q`` of both arms (``limits``: the
        planner's own unless given, e.g. the knot's)."""
        limits = self.limits if limits is None else limits
        for arm, traj in m.trajectories.items():
            if np.max(np.abs(traj[0] - q[arm])) > 1e-6:
                raise SafetyError(
                    "trajectory continuity",
                    arm,
                    traj[0].tolist(),
                    np.asarray(q[arm]).tolist(),
                    "trajectory does not start at the arm's current joints",
                )
            check_joint_targets({arm: traj[-1]}, limits)
            check_joint_trajectory(arm, traj, m.dt, limits)
        n = len(next(iter(m.trajectories.values())))
        paths = {}
        for arm in ARMS:
            if arm in m.trajectories:
                paths[arm] = np.array([self.fk(arm, qk) for qk in m.trajectories[arm]])
            else:
                paths[arm] = np.repeat(self.fk(arm, q[arm])[None], n, axis=0)
        check_tcp_paths(paths, limits)

    def free_move(
        self,
        label: str,
        q_now: Mapping[str, np.ndarray],
        goals: Mapping[str, np.ndarray],
        tcp: Mapping[str, np.ndarray],
        tilt: Mapping[str, float] | None = None,
    ) -> ArmMove:
        """A transit: linear in joint space, unless that path leaves the workspace box or brings the TCPs
        too close (joint-space arcs can swing the wrist behind the base); then a straight TCP line to the same
        poses when IK follows it. Whatever is returned is checked again with the whole plan."""
        m = self._joint_move(label, q_now, goals, tcp, tilt)
        try:
            self.check_move(m, q_now)
            return m
        except SafetyError:
            pass
        try:
            line = self._line_move(label, q_now, {a: np.asarray(tcp[a]) for a in goals}, tilt)
            self.check_move(line, q_now)
            return line
        except (SafetyError, UnreachableError):
            return m  # the plan's check refuses it, naming the limit of the joint-space path
