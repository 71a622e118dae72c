"""The ``sim`` backend of ``dual_kinova``: the MuJoCo bag world of ``iim_lerobot`` in place of the hardware.

It owns one ``PlasticBagEnv(task="full")``. A plan that passed IK and the safety checks is executed by
stepping the env once with the macro action (the world simulates the primitive with its mocap grippers); the
joint state then becomes the plan's last joints, as if the arms had followed the IK trajectories. The world's
side cameras are moved to the forward-kinematics pose of the left wrist camera at each view pose
(:func:`set_camera_pose`), so the images and ``world.calibration(name)`` show what the arm can really see.
The top camera stays the rig's fixed C_right (the action coordinates and the expert are defined through it);
the wrist cameras ride on the world's grippers.

Registry of connected sim robots
--------------------------------
LeRobot's teleoperator API gets no observation (``Teleoperator.get_action()`` takes no argument), yet the
``iim_expert`` and ``iim_click`` teleoperators need the simulated ground truth. So a connected ``DualKinova``
registers itself here under its ``id`` (``--robot.id``; ``None`` is stored as ``""``) and unregisters on
``disconnect``; a teleoperator looks it up with :func:`connected_robot` (by id, or the only one connected).
The registry is per process: ``lerobot-record`` builds the robot and the teleoperator in one process.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any, Protocol

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from iim_lerobot.task.actions import ACTION_NAMES  # noqa: E402

if TYPE_CHECKING:
    from iim_lerobot.envs.plastic_bag import PlasticBagEnv
    from iim_lerobot.geometry.camera import CameraCalibration
    from iim_lerobot.sim.world import BagWorld

    from .config_dual_kinova import DualKinovaConfig
    from .plans import Plan


# ------------------------------------------------------------------------------------------------ registry
class RobotHandle(Protocol):
    """What the teleoperators use of a connected robot (``DualKinova`` implements it)."""

    id: str | None

    def environment_state(self) -> np.ndarray: ...

    def refusal(self, action: np.ndarray) -> str | None: ...

    def top_view(self) -> tuple[np.ndarray, CameraCalibration]: ...

    def surface_point(self, uv: tuple[float, float]) -> np.ndarray | None: ...


_CONNECTED: dict[str, RobotHandle] = {}


def register(robot: RobotHandle) -> None:
    """Make a connected robot findable by the teleoperators of this process."""
    _CONNECTED[robot.id or ""] = robot


def unregister(robot: RobotHandle) -> None:
    if _CONNECTED.get(robot.id or "") is robot:
        del _CONNECTED[robot.id or ""]


def connected_robot(robot_id: str | None = None) -> RobotHandle:
    """The connected robot with that id, or (``None``) the only one; raises naming what is connected."""
    if robot_id is not None:
        if robot_id not in _CONNECTED:
            raise RuntimeError(
                f"no connected dual_kinova robot with id {robot_id!r}; connected: {sorted(_CONNECTED)}"
            )
        return _CONNECTED[robot_id]
    if len(_CONNECTED) != 1:
        raise RuntimeError(
            f"{len(_CONNECTED)} dual_kinova robots are connected ({sorted(_CONNECTED)}): connect the robot "
            "before the teleoperator, and name it with the teleoperator's robot_id when there are several"
        )
    return next(iter(_CONNECTED.values()))


# ---------------------------------------------------------------------------------------------- cameras
def set_camera_pose(world: BagWorld, name: str, position: np.ndarray, R_cam: np.ndarray) -> None:
    """Move MuJoCo camera ``name`` of the world's current model to ``position`` with rotation ``R_cam``
    (columns: camera x right, y up, z backwards, table frame), then ``mj_forward`` so that rendering and
    ``world.calibration(name)`` see the new pose. The model's other state (physics) is untouched."""
    import mujoco

    m, d = world.model, world.data
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cid < 0:
        raise KeyError(f"world has no camera {name!r}")
    # cam_pos / cam_quat are relative to the camera's body: convert from the table (world) frame.
    bid = int(m.cam_bodyid[cid])
    Rb = d.xmat[bid].reshape(3, 3)
    pb = d.xpos[bid]
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, (Rb.T @ np.asarray(R_cam, float)).reshape(-1))
    m.cam_pos[cid] = Rb.T @ (np.asarray(position, float) - pb)
    m.cam_quat[cid] = q
    m.cam_mode[cid] = mujoco.mjtCamLight.mjCAMLIGHT_FIXED
    mujoco.mj_forward(m, d)


# ---------------------------------------------------------------------------------------------- backend
class SimBackend:
    """Executes checked plans in ``PlasticBagEnv(task="full")``; see the module docstring."""

    def __init__(self, config: DualKinovaConfig):
        self.config = config
        self.sim = config.sim  # the sim's own settings (bag, seed, auto_reset)
        self.env: PlasticBagEnv | None = None
        self.cameras: dict[str, Any] = {}  # no LeRobot cameras: lerobot-record only counts them
        self.episode = -1  # index of the current episode (its seed is sim.seed + episode)
        self.seed: int | None = None
        self.done = True
        self.last_info: dict = {}
        self._obs: dict | None = None
        self._obs_posed = False
        self._posed: set[int] = set()  # ids of world models whose side cameras sit at the FK poses
        self._view_poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    # ------------------------------------------------------------------------------------ lifecycle
    @property
    def is_connected(self) -> bool:
        return self.env is not None

    @property
    def world(self) -> BagWorld:
        if self.env is None:
            raise RuntimeError("sim backend is not connected")
        return self.env.world

    def connect(self) -> None:
        from iim_lerobot.envs.plastic_bag import PlasticBagEnv

        c = self.config
        self.env = PlasticBagEnv(
            task="full",
            bag=self.sim.bag,
            render_mode="rgb_array",
            side_views=c.side_views,
            top_size=(c.top_height, c.top_width),
            side_size=(c.side_height, c.side_width),
            wrist_size=(c.wrist_height, c.wrist_width),
        )

    def disconnect(self) -> None:
        if self.env is not None:
            self.env.close()
        self.env = None

    def set_view_poses(self, poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        """Side camera name -> (position, MuJoCo camera rotation) at the arm's view poses (from FK)."""
        self._view_poses = {k: (np.array(p, float), np.array(R, float)) for k, (p, R) in poses.items()}
        self._posed.clear()
        self._pose_cameras()

    def _pose_cameras(self) -> None:
        w = self.world
        if id(w.model) in self._posed:
            return
        for name, (p, R) in self._view_poses.items():
            set_camera_pose(w, name, p, R)
        self._posed.add(id(w.model))

    # ------------------------------------------------------------------------------------- episodes
    def reset(self, seed: int | None = None, pose: str = "drop") -> None:
        """Start the next episode (seed ``sim.seed + episode`` unless given): a new random drop, or with
        ``pose="upright"`` the bag set down standing (the env's reset option)."""
        assert self.env is not None
        self.episode += 1
        self.seed = int(self.sim.seed + self.episode if seed is None else seed)
        posed_before = set(self._posed)
        obs, info = self.env.reset(seed=self.seed, options={"pose": pose})
        self._after(obs, info, id(self.world.model) in posed_before)
        self.done = False

    def _after(self, obs: dict, info: dict, rendered_posed: bool) -> None:
        self._obs, self.last_info = obs, info
        self._pose_cameras()
        # The env rendered its obs before a newly compiled model (a new filler) had its cameras moved.
        self._obs_posed = rendered_posed or not self._view_poses

    def restore(self, snapshot: Any) -> None:
        """Put the world back into a ``BagWorld.snapshot()`` of the same bag variant, in the adjusting stage
        with no grasp used: a benchmark replays a stored state through the robot's checks."""
        assert self.env is not None
        posed_before = set(self._posed)
        obs, info = self.env.restore(snapshot)
        self._after(obs, info, id(self.world.model) in posed_before)
        self.done = False

    def end_episode(self, reason: str) -> None:
        """End the episode without moving anything (a refused action, ``on_refusal=end_episode``)."""
        self.done = True
        self.last_info = {**self.last_info, "is_success": False, "refused": reason}

    def environment_state(self) -> np.ndarray:
        """The env's privileged ``environment_state`` (``iim_lerobot.task.state``) of the current state."""
        if self._obs is None:
            raise RuntimeError("sim backend has no episode yet: connect the robot first")
        return np.asarray(self._obs["environment_state"], dtype=np.float32).copy()

    # ------------------------------------------------------------------------------------- execution
    def execute(self, plan: Plan, action: np.ndarray) -> dict:
        """Step the env with the macro action of a checked plan; returns a JSON-safe summary of its info."""
        if not plan.checked:
            raise RuntimeError("refusing to execute a plan that was not safety-checked")
        if self.done:
            raise RuntimeError("the simulated episode is over: reset it (or use auto_reset) first")
        assert self.env is not None
        posed_before = set(self._posed)
        vec = np.asarray([float(action[i]) for i in range(len(ACTION_NAMES))], dtype=np.float32)
        obs, reward, terminated, truncated, info = self.env.step(vec)
        self._after(obs, info, id(self.world.model) in posed_before)
        self.done = bool(terminated or truncated)
        return {
            "reward": float(reward),
            "terminated": bool(terminated),
            "truncated": bool(truncated),
            **_json_safe(info),
        }

    # ---------------------------------------------------------------------------------------- images
    def observe(self, sweep: Plan | None, names: list[str]) -> dict[str, np.ndarray]:
        """Images of an observation. The checked sweep needs no execution here: the side cameras already sit
        at the FK poses of its views, so rendering them is what the left wrist camera would capture."""
        return self.images(names)

    def images(self, names: list[str]) -> dict[str, np.ndarray]:
        """Current images of the named cameras (HWC uint8): the env's own renders when they were taken with
        the cameras at the FK poses, otherwise fresh renders."""
        if self._obs is not None and self._obs_posed:
            px = self._obs["pixels"]
            return {n: px[n] for n in names}
        self._pose_cameras()
        return {n: self.world.render(n) for n in names}

    def top_view(self) -> tuple[np.ndarray, CameraCalibration]:
        return self.images(["top"])["top"], self.world.calibration("top")

    def surface_point(self, uv: tuple[float, float]) -> np.ndarray | None:
        """The 3-D point (table frame) seen at top-image pixel ``uv`` (continuous pixel coordinates), from
        the top camera's depth render: the film (or table) under the pixel."""
        w = self.world
        cal = w.calibration("top")
        depth = w.render("top", kind="depth")
        col = int(np.clip(np.floor(uv[0]), 0, cal.width - 1))
        row = int(np.clip(np.floor(uv[1]), 0, cal.height - 1))
        z = float(depth[row, col])
        if not np.isfinite(z) or z <= 0:
            return None
        return cal.backproject(np.array([uv], float), np.array([z]))[0]


def _json_safe(info: dict) -> dict:
    out: dict = {}
    for k, v in info.items():
        if isinstance(v, dict):
            out[k] = _json_safe(v)
        elif isinstance(v, np.ndarray):
            out[k] = v.tolist()
        elif isinstance(v, np.generic):
            out[k] = v.item()
        elif isinstance(v, list | tuple):
            out[k] = [x.item() if isinstance(x, np.generic) else x for x in v]
        else:
            out[k] = v
    return out
