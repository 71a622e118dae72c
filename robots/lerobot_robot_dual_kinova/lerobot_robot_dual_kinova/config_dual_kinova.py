"""``DualKinovaConfig``: the LeRobot robot config ``dual_kinova`` (two Kinova Gen3 6-DoF arms, 2F-85
grippers).

``--robot.type=dual_kinova`` parses into this class once the plugin is imported (LeRobot imports every
installed ``lerobot_robot_*`` distribution at the start of each ``lerobot-*`` command). The device class is
found by LeRobot's naming rule: ``DualKinovaConfig`` in ``config_dual_kinova`` -> ``DualKinova`` in
``dual_kinova``.

The backend is a draccus choice, like LeRobot's own ``--robot.type`` / ``--policy.type``:
``--robot.backend.type=sim`` (the default, so ``--robot.type=dual_kinova`` alone is the simulated cell)
holds the sim's own fields (:class:`SimBackendConfig`: ``--robot.backend.bag=red``, ...), and
``--robot.backend.type=kortex`` the real arms' (:class:`KortexBackendConfig`:
``--robot.backend.right_ip=...``, ``--robot.backend.cameras=...``). What both backends use (image sizes,
planning, safety limits, refusals) stays on :class:`DualKinovaConfig`. Each field lives in one place, so a
flag that means nothing for the chosen backend is a parse error, not a silently ignored value.

Import-light on purpose: nothing here imports MuJoCo, placo or the Kortex API, so discovery stays fast.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import draccus
import numpy as np
from iim_lerobot.kinematics.frames import KNOT_MIN_TCP_DISTANCE, MIN_TCP_DISTANCE
from iim_lerobot.sim.variants import VARIANTS
from iim_lerobot.task.cameras import NUM_SIDE_VIEWS, SIDE_SIZE, SIDE_TARGET, TOP_SIZE, WRIST_SIZE
from lerobot.cameras import CameraConfig
from lerobot.robots.config import RobotConfig

if TYPE_CHECKING:
    from iim_lerobot.kinematics.safety import SafetyLimits

ON_REFUSAL = ("raise", "skip", "end_episode")

# The 15 side-view positions of the left wrist camera (table frame, m), each looking at ``SIDE_TARGET`` with
# the image upright. They are the reachable positions nearest to the rig's 15 views
# (``iim_lerobot.task.cameras.side_view_positions``): the rig's own where the left arm reaches them (0, 1,
# 11-14), otherwise the nearest reachable point on viewing spheres of radius 0.47-0.67 m around the target
# (azimuth within 120 deg, elevation within 40 deg and 10-80 deg), at least 5 cm from the views chosen before.
# The far side of the bag (rig views 3-10) is out of the left arm's reach, so those views crowd above and left
# of the bag. Regenerate with ``iim_experiments.view_search`` (``view_search.search_view_positions``) after a
# base pose or the TCP changes.
VIEW_POSITIONS: tuple[tuple[float, float, float], ...] = (
    (0.0, -0.5619, 0.362),
    (0.1932, -0.4339, 0.4985),
    (0.2013, -0.2576, 0.5669),
    (0.2977, -0.2776, 0.335),
    (0.2055, -0.1139, 0.507),
    (0.1198, -0.0211, 0.554),
    (-0.1499, 0.1303, 0.526),
    (-0.0663, 0.102, 0.554),
    (-0.1492, 0.0969, 0.5886),
    (-0.3149, 0.1746, 0.4021),
    (-0.3743, 0.1362, 0.4342),
    (-0.3537, 0.0372, 0.6079),
    (-0.5344, -0.1736, 0.362),
    (-0.353, -0.3178, 0.4985),
    (-0.1446, -0.3249, 0.6079),
)
VIEW_TARGET: tuple[float, float, float] = tuple(float(v) for v in SIDE_TARGET)


def view_subset(n: int) -> list[int]:
    """Indices of the stored views used when the robot takes ``n`` side views: spread over the 15 (as the rig
    spreads its ``n`` views round the bag), ``side_00`` .. ``side_{n-1}`` in that order."""
    if not 0 <= n <= len(VIEW_POSITIONS):
        raise ValueError(f"side_views={n} must be in 0..{len(VIEW_POSITIONS)}")
    if n == 0:
        return []
    return [int(i) for i in np.round(np.linspace(0, len(VIEW_POSITIONS) - 1, n))]


@dataclass
class DualKinovaBackendConfig(draccus.ChoiceRegistry, abc.ABC):
    """The backend of ``dual_kinova``, chosen with ``--robot.backend.type`` (``sim`` when not given).

    Each registered subclass holds only the fields its backend reads, so the flat mix of sim-only and
    Kortex-only settings cannot arise; ``type`` names the choice as ``RobotConfig.type`` does.
    """

    @property
    def type(self) -> str:
        return self.get_choice_name(self.__class__)

    @classmethod
    def default_choice_name(cls) -> str | None:
        return "sim"


@DualKinovaBackendConfig.register_subclass("sim")
@dataclass
class SimBackendConfig(DualKinovaBackendConfig):
    """``--robot.backend.type=sim``: the MuJoCo bag world of ``iim_lerobot`` in place of the arms.

    Args:
        bag: the bag variant (``white``, ``red``, ``black``, ``grey``: ``iim_lerobot.sim.variants``).
        seed: seed of the first episode; episode k is seeded ``seed + k``.
        auto_reset: when the simulated episode is over, the next ``get_observation`` starts a new one (needed
            by ``lerobot-record``, whose episodes end on time, not on the task).
    """

    bag: str = "white"
    seed: int = 0
    auto_reset: bool = True

    def __post_init__(self) -> None:
        if self.bag not in VARIANTS:
            raise ValueError(f"robot.backend.bag={self.bag!r} must be one of {sorted(VARIANTS)}")


@DualKinovaBackendConfig.register_subclass("kortex")
@dataclass
class KortexBackendConfig(DualKinovaBackendConfig):
    """``--robot.backend.type=kortex``: the two real Gen3 arms through Kinova's ``kortex_api``.

    Args:
        cameras: LeRobot camera configs keyed ``wrist_right`` and ``wrist_left`` (the two D435i), e.g.
            ``{wrist_right: {type: intelrealsense, serial_number_or_name: "...", width: 640, height: 480,
            fps: 30, use_depth: true}, wrist_left: {...}}``. The right one takes the top view, the left one
            the side views; depth of the right one gives the click teleoperator its grasp depth.
        right_ip, left_ip, port, username, password: the arms' addresses and the Kortex session (the factory
            defaults; change them on a shared network).
        action_timeout_s: how long one arm or gripper command may take before the arm is stopped.
        top_view_height: height (m) of the right wrist camera above the table centre for the top view (0.60 m
            is the highest straight-down flange pose IK reaches; the sim's top camera is fixed).
    """

    cameras: dict[str, CameraConfig] = field(default_factory=dict)
    right_ip: str = "192.168.1.10"
    left_ip: str = "192.168.1.11"
    port: int = 10000
    username: str = "admin"
    password: str = "admin"
    action_timeout_s: float = 60.0
    top_view_height: float = 0.60

    def __post_init__(self) -> None:
        missing = {"wrist_right", "wrist_left"} - set(self.cameras)
        if missing:
            raise ValueError(f"robot.backend.cameras needs {sorted(missing)} for the kortex backend")
        # RobotConfig checks this for robots whose cameras sit on the robot config itself.
        for name, cam in self.cameras.items():
            for attr in ("width", "height", "fps"):
                if getattr(cam, attr) is None:
                    raise ValueError(f"robot.backend.cameras.{name}.{attr} is required")
        if not self.action_timeout_s > 0:
            raise ValueError(f"robot.backend.action_timeout_s={self.action_timeout_s} must be positive")


@RobotConfig.register_subclass("dual_kinova")
@dataclass
class DualKinovaConfig(RobotConfig):
    """Two Kinova Gen3 6-DoF arms with Robotiq 2F-85 grippers; one ``send_action`` = one macro action.

    Backends (``backend``, see the module docstring): ``sim`` (:class:`SimBackendConfig`, the MuJoCo bag world
    of ``iim_lerobot``, no hardware) and ``kortex`` (:class:`KortexBackendConfig`, the real arms through
    Kinova's ``kortex_api``). Both consume the same plans of ``planner.py``.

    Args:
        backend: the backend and its own settings; ``SimBackendConfig()`` by default.
        on_refusal: what ``send_action`` does with an action that IK or the safety checks refuse (nothing
            moves in any case): ``raise`` (default), ``skip``: the refusal is returned and the episode goes
            on, so the policy decides again from an unchanged world (``iim`` then adjusts before it tries
            another end step; LeRobot gives a policy no other word of a refusal), or, sim only,
            ``end_episode``: the simulated episode ends as a failure, as the env does with an action that
            does not fit its stage, and the refusal is returned (a long ``lerobot-record`` run goes on).
        reach_fallbacks: when IK or the safety checks refuse an action, first try its alternatives of
            ``reach_fallbacks.reach_alternatives`` (released in place, p1 instead of p2, the insertion turned
            through a cone or entered from the ring's other side) and execute the first one the same checks
            accept; ``on_refusal`` applies when they refuse all of them. For policies that know nothing of the
            arms (the learned ``iim`` loop). Off by default: the robot executes what it is told or nothing.
            ``send_action`` returns the executed alternative's fields, ``fallback`` (its label) and
            ``refused_as_sent``; ``lerobot-record`` still records the action the policy sent.
        side_views: number of side views (0-15); fewer than 15 take a spread subset of ``VIEW_POSITIONS``.
        top_height, top_width, side_height, side_width, wrist_height, wrist_width: image sizes (pixels) of the
            observation; real camera frames are resized to them.
        view_positions: optional override of the side-view positions (list of [x, y, z], m, one per view).
        max_tilt_deg, max_carry_tilt_deg: largest tool tilt of grasp waypoints (pre-grasp, grasp) and of
            carry waypoints (lift, place, lower, retreat), see ``planner.py``.
        approach, joint_speed, tcp_speed: planning (see ``planner.py``); ``joint_speed`` above
            ``max_joint_speed`` is refused by the safety check.
        tcp_floor: lowest TCP z (m). The kinematics' default box starts at 0.01 m, but the sim's grasp
            point is the fingertips and the expert closes 4 mm above the table on flat film; 2 mm keeps
            those grasps and still refuses a TCP into the table.
        workspace_low, workspace_high: the TCP box (x, y; z from ``tcp_floor`` up), table frame, m.
        max_joint_speed: software joint speed cap (rad/s); min_tcp_distance: between the two TCPs (m);
            knot_min_tcp_distance: the same during the knot primitives, where one gripper closes on the
            handle the other holds (``iim_lerobot.kinematics.frames.KNOT_MIN_TCP_DISTANCE``).
    """

    backend: DualKinovaBackendConfig = field(default_factory=SimBackendConfig)
    on_refusal: str = "raise"
    reach_fallbacks: bool = False
    side_views: int = NUM_SIDE_VIEWS
    top_height: int = TOP_SIZE[0]
    top_width: int = TOP_SIZE[1]
    side_height: int = SIDE_SIZE[0]
    side_width: int = SIDE_SIZE[1]
    wrist_height: int = WRIST_SIZE[0]
    wrist_width: int = WRIST_SIZE[1]
    view_positions: list[list[float]] | None = None
    max_tilt_deg: float = 25.0
    max_carry_tilt_deg: float = 60.0
    approach: float = 0.10
    joint_speed: float = 0.4
    tcp_speed: float = 0.10
    tcp_floor: float = 0.002
    workspace_low: list[float] = field(default_factory=lambda: [-0.75, -0.55])
    workspace_high: list[float] = field(default_factory=lambda: [0.75, 0.75, 0.95])
    max_joint_speed: float = 0.5
    min_tcp_distance: float = MIN_TCP_DISTANCE
    knot_min_tcp_distance: float = KNOT_MIN_TCP_DISTANCE

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.backend, DualKinovaBackendConfig):
            raise TypeError(
                f"robot.backend={self.backend!r} must be a backend config: SimBackendConfig(...) or "
                "KortexBackendConfig(...) (on the command line --robot.backend.type=sim|kortex)"
            )
        view_subset(self.side_views)  # range check
        if self.on_refusal not in ON_REFUSAL:
            raise ValueError(f"robot.on_refusal={self.on_refusal!r} must be one of {ON_REFUSAL}")
        if self.on_refusal == "end_episode" and not self.is_sim:
            raise ValueError(
                "robot.on_refusal=end_episode is for the sim backend; on the real robot use 'raise' or 'skip'"
            )
        if self.view_positions is not None and len(self.view_positions) != self.side_views:
            raise ValueError(
                f"robot.view_positions has {len(self.view_positions)} entries "
                f"for side_views={self.side_views}"
            )
        if len(self.workspace_low) != 2 or len(self.workspace_high) != 3:
            raise ValueError("robot.workspace_low is [x, y] (z is tcp_floor) and workspace_high is [x, y, z]")

    @property
    def is_sim(self) -> bool:
        """The simulated backend: ground truth, kinematic arms and episodes that end on the task."""
        return isinstance(self.backend, SimBackendConfig)

    @property
    def sim(self) -> SimBackendConfig:
        """The sim backend's settings; raises when the backend is another."""
        if not isinstance(self.backend, SimBackendConfig):
            raise ValueError(f"robot.backend.type={self.backend.type} has no sim settings")
        return self.backend

    @property
    def kortex(self) -> KortexBackendConfig:
        """The Kortex backend's settings; raises when the backend is another."""
        if not isinstance(self.backend, KortexBackendConfig):
            raise ValueError(f"robot.backend.type={self.backend.type} has no kortex settings")
        return self.backend

    # --------------------------------------------------------------------------------- derived values
    @property
    def place_points(self) -> dict[int, np.ndarray]:
        """Release points of the place sides -1 / +1 (x, y, table frame): the sim world's, one source."""
        from iim_lerobot.task.primitives import PLACE_POINTS

        return {k: v.copy() for k, v in PLACE_POINTS.items()}

    def side_view_positions(self) -> np.ndarray:
        """(side_views, 3) positions of the left wrist camera for ``side_00`` .. (see ``VIEW_POSITIONS``)."""
        if self.view_positions is not None:
            return np.asarray(self.view_positions, dtype=float).reshape(-1, 3)
        return np.array([VIEW_POSITIONS[i] for i in view_subset(self.side_views)], dtype=float).reshape(-1, 3)

    def safety_limits(self) -> SafetyLimits:
        """The limits every plan is checked against: the kinematics' joint and speed limits with this config's
        box, floor, speed cap and TCP distance."""
        from iim_lerobot.kinematics.safety import SafetyLimits

        return SafetyLimits(
            max_joint_speed=float(self.max_joint_speed),
            workspace_low=np.array([*self.workspace_low, self.tcp_floor], dtype=float),
            workspace_high=np.array(self.workspace_high, dtype=float),
            min_tcp_distance=float(self.min_tcp_distance),
            knot_min_tcp_distance=float(self.knot_min_tcp_distance),
        )

    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        """Observation image key -> (height, width)."""
        from iim_lerobot.task.cameras import side_view_names

        out = {"top": (self.top_height, self.top_width)}
        out.update({n: (self.side_height, self.side_width) for n in side_view_names(self.side_views)})
        out["wrist_right"] = (self.wrist_height, self.wrist_width)
        out["wrist_left"] = (self.wrist_height, self.wrist_width)
        return out
