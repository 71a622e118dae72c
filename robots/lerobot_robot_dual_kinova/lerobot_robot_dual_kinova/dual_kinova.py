"""``DualKinova``: the LeRobot ``Robot`` of the two Kinova Gen3 arms (``--robot.type=dual_kinova``).

One ``send_action`` executes one macro action (``iim_lerobot.task.actions``): the whole primitive is planned
through IK (``planner.py``), every waypoint and every joint-trajectory sample is checked against the safety
limits (joint limits, speed, workspace box, minimum TCP distance), and only then does anything move. A refused
action moves nothing and raises ``UnreachableWaypointError`` (IK, or placo's QP failing: the waypoint, arm and
reason are named) or ``SafetyError`` (a limit, named in the message); with ``on_refusal=skip`` it returns the
refusal and the episode goes on, with ``on_refusal=end_episode`` (sim only) it ends the simulated episode
instead and says why. With ``reach_fallbacks=true`` a refused action's alternatives (``reach_fallbacks.py``)
are tried first, through the same checks.

Observation (``observation_features``): the 12 joint angles (rad) ``right_joint_1.pos`` ..
``left_joint_6.pos``, the 2 gripper positions ``right_gripper.pos`` / ``left_gripper.pos`` (0 open .. 1
closed), the ``top`` image (C_right, straight down), ``side_00`` .. ``side_{h-1}`` (C_left at the view poses;
the left arm visits them in ``get_observation`` whenever both arms are parked, as on the real robot) and
``wrist_right`` / ``wrist_left``.
"""

from __future__ import annotations

import logging
from functools import cached_property
from typing import Any

import numpy as np
from iim_lerobot.geometry.camera import CameraCalibration
from iim_lerobot.kinematics.frames import JOINT_NAMES
from iim_lerobot.kinematics.ik import UnreachableError
from iim_lerobot.kinematics.robot_state import STATE_NAMES
from iim_lerobot.kinematics.safety import SafetyError
from iim_lerobot.task.actions import ACTION_DIM, ACTION_NAMES
from iim_lerobot.task.cameras import side_view_names
from iim_lerobot.task.primitives import ARMS
from lerobot.processor import RobotAction, RobotObservation
from lerobot.robots.robot import Robot
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from .config_dual_kinova import VIEW_TARGET, DualKinovaConfig
from .planner import PrimitivePlanner
from .plans import GRIPPER_OPEN, Plan
from .poses import camera_pose_from_flange
from .reach_fallbacks import first_accepted
from .side_cameras import side_fovy_deg, view_calibrations
from .sim_backend import register, unregister
from .view_search import view_joints

logger = logging.getLogger(__name__)

PARKED_TOL = 1e-3  # rad: an arm this close to its ready joints counts as parked


class DualKinova(Robot):
    """Two Gen3 arms, backend ``sim`` (MuJoCo bag world) or ``kortex`` (hardware); see the module
    docstring."""

    config_class = DualKinovaConfig
    name = "dual_kinova"

    def __init__(self, config: DualKinovaConfig):
        super().__init__(config)
        self.config = config
        if config.is_sim:
            from .sim_backend import SimBackend

            self.backend: Any = SimBackend(config)
        else:
            from .kortex_backend import KortexBackend

            self.backend = KortexBackend(config)
        self.cameras = self.backend.cameras  # lerobot-record sizes its image writer by len(robot.cameras)
        self.planner: PrimitivePlanner | None = None
        self.q: dict[str, np.ndarray] = {}
        self.gripper: dict[str, float] = {}
        self.view_q: list[np.ndarray] = []
        self.top_q: np.ndarray | None = None
        self.last_plan: Plan | None = None
        self._connected = False
        self._plan_cache: tuple[bytes, Plan] | None = None
        self._sweep_cache: tuple[bytes, Plan] | None = None

    # -------------------------------------------------------------------------------------- features
    @property
    def side_cameras(self) -> list[str]:
        return side_view_names(self.config.side_views)

    @cached_property
    def observation_features(self) -> dict[str, type | tuple]:
        feats: dict[str, type | tuple] = {k: float for k in STATE_NAMES}
        for name, (h, w) in self.config.camera_sizes().items():
            feats[name] = (h, w, 3)
        return feats

    @cached_property
    def action_features(self) -> dict[str, type]:
        return {k: float for k in ACTION_NAMES}

    # ------------------------------------------------------------------------------------ connection
    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_calibrated(self) -> bool:
        return self.backend.is_calibrated() if hasattr(self.backend, "is_calibrated") else True

    def calibrate(self) -> None:
        """Nothing to calibrate in sim; on the real robot, checks the Kortex tool frame against our FK."""
        if hasattr(self.backend, "calibrate"):
            self.backend.calibrate()

    def configure(self) -> None:
        """No runtime configuration: speeds and limits are part of every plan."""

    def connect(self, calibrate: bool = True) -> None:
        if self._connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected")
        c = self.config
        self.planner = PrimitivePlanner(
            limits=c.safety_limits(),
            joint_speed=c.joint_speed,
            tcp_speed=c.tcp_speed,
            max_tilt_deg=c.max_tilt_deg,
            max_carry_tilt_deg=c.max_carry_tilt_deg,
            approach=c.approach,
        )
        self.view_q = view_joints(self.planner.kin, c.side_view_positions(), np.array(VIEW_TARGET))
        self.backend.connect()
        try:
            if c.is_sim:
                # Side cameras go where the left wrist camera really is at each view (FK), not the rig's.
                self.backend.set_view_poses(
                    {
                        name: camera_pose_from_flange(self.planner.fk("left", q, frame="flange"))
                        for name, q in zip(self.side_cameras, self.view_q, strict=True)
                    }
                )
                self.q = {a: v.copy() for a, v in self.planner.ready_q.items()}
                self.gripper = dict.fromkeys(ARMS, GRIPPER_OPEN)
                self.backend.reset()
            else:
                self.top_q = self.backend.top_view_joints(self.planner)
                self.q, self.gripper = self.backend.joint_state()
                if calibrate and not self.backend.is_calibrated():
                    self.backend.calibrate()
                self._run(self.planner.check(self.planner.plan_home(self.q, self.gripper)))
        except BaseException:
            self.backend.disconnect()  # a half-connected robot would leave sessions open and arms powered
            raise
        self._connected = True
        register(self)

    def disconnect(self) -> None:
        if not self._connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        unregister(self)
        self.backend.disconnect()
        self._connected = False

    def _require(self) -> PrimitivePlanner:
        if not self._connected or self.planner is None:
            raise DeviceNotConnectedError(f"{self} is not connected. Run `.connect()` first.")
        return self.planner

    # ---------------------------------------------------------------------------------------- episodes
    def reset_episode(self, seed: int | None = None, pose: str = "drop") -> None:
        """Bring both arms home (open, ready: a checked plan) and, in sim, drop a new bag (seed ``seed`` or
        ``config.backend.seed + episode``; ``pose="upright"`` sets it down standing). On the real robot a
        person resets the bag."""
        planner = self._require()
        try:
            self._run(planner.check(planner.plan_home(self.q, self.gripper)))
        except (SafetyError, UnreachableError) as e:
            if not self.config.is_sim:
                raise  # a real arm that cannot go home safely waits for a person to jog it
            # The simulated arms are kinematic and the next episode drops a new bag: a way home the
            # checks refuse (a joint move from a knot pose can swing the wrist above the box) is logged,
            # and the arms are put at their ready pose directly.
            logger.warning("the way home is refused (%s); the sim puts both arms at their ready pose", e)
            self._put_at_ready()
        if self.config.is_sim:
            self.backend.reset(seed, pose)

    def restore_world(self, snapshot: Any) -> None:
        """Sim only: the arms at their ready pose (open) and the world put back into ``snapshot`` (a
        ``BagWorld.snapshot()`` of this robot's bag variant), adjusting: for benchmarks that send a planned
        action from a stored state through this robot's checks."""
        self._require()
        if not self.config.is_sim:
            raise RuntimeError("restore_world is for the sim backend: a real bag is not restored")
        self._put_at_ready()
        self.backend.restore(snapshot)

    def _put_at_ready(self) -> None:
        """Sim only: the kinematic arms at their ready pose, open, without a plan."""
        self.q = {arm: self._require().ready_q[arm].copy() for arm in self.q}
        self.gripper = dict.fromkeys(self.gripper, GRIPPER_OPEN)
        self._plan_cache = None

    @property
    def episode_over(self) -> bool:
        """Sim: the simulated episode has ended (task done, failed, or an action refused)."""
        return bool(getattr(self.backend, "done", False))

    def environment_state(self) -> np.ndarray:
        """Sim only: the privileged ``environment_state`` of the bag world (the expert reads it)."""
        self._require()
        if not self.config.is_sim:
            raise NotImplementedError(
                "environment_state is ground truth of the simulator; the real robot has none"
            )
        return self.backend.environment_state()

    # ------------------------------------------------------------------------------------ observation
    def _parked(self) -> bool:
        p = self._require()
        return all(np.max(np.abs(self.q[a] - p.ready_q[a])) < PARKED_TOL for a in ARMS)

    def _key(self, *parts: np.ndarray) -> bytes:
        return b"".join(np.round(np.asarray(x, float), 6).tobytes() for x in parts)

    def _sweep(self) -> Plan | None:
        """The checked observation sweep from the current state, or None when the arms are not parked (the
        knot stage: the grippers hold the bag, the left arm cannot go and look)."""
        planner = self._require()
        if not self._parked():
            return None
        key = self._key(*(self.q[a] for a in ARMS), [self.gripper[a] for a in ARMS])
        if self._sweep_cache is None or self._sweep_cache[0] != key:
            plan = planner.plan_views(self.q, self.view_q, self.side_cameras, self.gripper, top=self.top_q)
            self._sweep_cache = (key, planner.check(plan))
        return self._sweep_cache[1]

    def get_observation(self) -> RobotObservation:
        self._require()
        if self.config.is_sim and self.backend.done and self.config.sim.auto_reset:
            self.reset_episode()
        sweep = self._sweep()
        images = self.backend.observe(sweep, list(self.config.camera_sizes()))
        if sweep is not None:
            self._take_state(sweep)
        obs: dict[str, Any] = {}
        for arm in ARMS:
            for j, name in enumerate(JOINT_NAMES):
                obs[f"{arm}_{name}.pos"] = float(self.q[arm][j])
            obs[f"{arm}_gripper.pos"] = float(self.gripper[arm])
        obs.update(images)
        return obs

    # ---------------------------------------------------------------------------------------- actions
    @staticmethod
    def action_vector(action: RobotAction | np.ndarray) -> np.ndarray:
        """The flat macro-action vector of an action dict (keys ``ACTION_NAMES``) or of a vector."""
        if isinstance(action, dict):
            missing = [k for k in ACTION_NAMES if k not in action]
            if missing:
                raise ValueError(f"action is missing fields {missing}")
            vec = np.array([float(action[k]) for k in ACTION_NAMES], dtype=np.float64)
        else:
            vec = np.asarray(action, dtype=np.float64).reshape(-1)
        if vec.shape != (ACTION_DIM,):
            raise ValueError(f"action must have {ACTION_DIM} fields, got {vec.shape}")
        return vec

    def plan_action(self, action: RobotAction | np.ndarray) -> Plan:
        """Plan and safety-check one macro action from the current state without moving anything; raises
        ``UnreachableWaypointError`` / ``SafetyError`` / ``ValueError`` exactly as ``send_action`` would."""
        planner = self._require()
        vec = self.action_vector(action)
        key = self._key(vec, *(self.q[a] for a in ARMS), [self.gripper[a] for a in ARMS])
        if self._plan_cache is not None and self._plan_cache[0] == key:
            return self._plan_cache[1]
        plan = planner.check(planner.plan(vec, self.q, self.gripper))
        self._plan_cache = (key, plan)
        return plan

    def refusal(self, action: RobotAction | np.ndarray) -> str | None:
        """Why the robot would refuse the action now (``None`` when it would execute it)."""
        try:
            self.plan_action(action)
        except (UnreachableError, SafetyError, ValueError) as e:
            return f"{type(e).__name__}: {e}"
        return None

    def send_action(self, action: RobotAction) -> RobotAction:
        """Plan, check, then execute one macro action. Returns the action fields as executed plus ``plan``
        (every command with its joint targets, TCP targets and tool tilts), ``max_tilt_deg``,
        ``planned_duration_s`` and ``result`` (sim: the env's step info; kortex: the executed commands)."""
        self._require()
        vec = self.action_vector(action)
        chosen: dict[str, str] = {}
        try:
            plan = self.plan_action(vec)
        except (UnreachableError, SafetyError) as e:
            reason = f"{type(e).__name__}: {e}"
            found = first_accepted(vec, self.refusal) if self.config.reach_fallbacks else None
            if found is None:
                logger.warning("dual_kinova refused the action: %s", reason)
                if self.config.on_refusal == "raise":
                    raise
                if self.config.on_refusal == "end_episode" and self.config.is_sim:
                    self.backend.end_episode(reason)
                return {**{k: float(vec[i]) for i, k in enumerate(ACTION_NAMES)}, "refused": reason}
            logger.warning("dual_kinova refused the action (%s); executing a fallback: %s", reason, found[0])
            vec = found[1].astype(np.float64)
            plan = self.plan_action(vec)
            chosen = {"fallback": found[0], "refused_as_sent": reason}
        result = self._run(plan, vec)
        return {
            **{k: float(vec[i]) for i, k in enumerate(ACTION_NAMES)},
            **chosen,
            "plan": plan.summary(),
            "max_tilt_deg": plan.max_tilt_deg,
            "planned_duration_s": plan.duration,
            "result": result,
        }

    def _run(self, plan: Plan, vec: np.ndarray | None = None) -> dict:
        """Execute a checked plan on the backend and take over the joint state it leaves."""
        if not plan.checked:
            raise RuntimeError("internal error: an unchecked plan reached execution")
        if self.config.is_sim:
            # Parking the arms between episodes (no action vector) moves no simulated film.
            result = {} if vec is None else self.backend.execute(plan, vec)
        else:
            result = self.backend.execute(plan)
        if vec is not None:
            self.last_plan = plan
        self._take_state(plan)
        return result

    def _take_state(self, plan: Plan) -> None:
        if self.config.is_sim:
            self.q = {a: np.asarray(v, float).copy() for a, v in plan.q_final.items()}
            self.gripper = dict(plan.gripper_final)
        else:
            self.q, self.gripper = self.backend.joint_state()
        self._plan_cache = None

    def side_calibrations(self) -> dict[str, CameraCalibration]:
        """``side_XX`` -> the left wrist camera's calibration at each view pose (``side_cameras.py``): what
        a policy that triangulates the side views must use on this robot (``--policy.calibration_file``)."""
        planner = self._require()
        size = (self.config.side_height, self.config.side_width)
        fovy = side_fovy_deg(self.config.backend.type)
        return view_calibrations(planner, self.view_q, size, fovy, self.side_cameras)

    # ---------------------------------------------------------------------------------- click support
    def top_view(self) -> tuple[np.ndarray, Any]:
        """(top image, its ``CameraCalibration``) for the click teleoperator."""
        self._require()
        return self.backend.top_view()

    def surface_point(self, uv: tuple[float, float]) -> np.ndarray | None:
        """The 3-D point seen at top-image pixel ``uv`` (sim: depth render; kortex: the D435i depth), or
        None."""
        self._require()
        return self.backend.surface_point(uv)
