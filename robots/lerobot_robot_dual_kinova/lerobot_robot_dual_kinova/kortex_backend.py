"""The ``kortex`` backend of ``dual_kinova``: the two real Gen3 arms through Kinova's ``kortex_api``.

Thin on purpose: it executes the plans of ``planner.py`` (already IK-solved and safety-checked) command by
command and adds nothing to them.

- ``ArmMove`` ``joint``: ``ReachJointAngles`` to the move's last sample (speed-constrained at the planned
  joint speed); ``cartesian``: ``ReachPose`` of the TCP to the move's end pose, straight, at the planned TCP
  speed. A move of both arms starts both actions, then waits for both.
- ``GripperMove``: ``SendGripperCommand`` in position mode, then waits until the measured position settles.
- ``Capture``: one frame of the arm's wrist camera (LeRobot's RealSense camera), resized to the observation
  size.
- Every action waits on Kortex's action notifications (``ACTION_END`` / ``ACTION_ABORT``) with
  ``config.backend.action_timeout_s``; a timeout or an abort stops both arms and raises. ``disconnect`` stops
  both arms.

What must hold on the robot (checked where possible): the Kortex tool transform is our TCP (z =
``frames.TCP_OFFSET`` along the flange; set it in Kinova's Web App), and the arms' base poses are those of
``iim_lerobot.kinematics.frames``. ``is_calibrated`` compares the TCP pose that Kortex reports with our FK of
the measured joints (``CALIBRATION_TOL_M``); ``calibrate`` raises with what differs. Kortex's pose angles are
taken as extrinsic x-y-z Euler angles in degrees (``theta_x``, ``theta_y``, ``theta_z``), and a continuous
joint is assumed to take the short way to a target (the planner keeps every joint move within pi of its start
so the checked path is that short way); verify both on the robot before the first plan at full speed.

``kortex_api`` is not on PyPI: it is imported lazily, and its absence raises an ``ImportError`` that says how
to install it (:data:`KORTEX_INSTALL`).
"""

from __future__ import annotations

import importlib
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from iim_lerobot.kinematics import frames as F
from iim_lerobot.task.primitives import ARMS
from scipy.spatial.transform import Rotation

from .plans import ArmMove, Capture, GripperMove, Plan
from .side_cameras import top_view_camera, top_view_pose

if TYPE_CHECKING:
    from iim_lerobot.geometry.camera import CameraCalibration

    from .config_dual_kinova import DualKinovaConfig
    from .planner import PrimitivePlanner

KORTEX_INSTALL = (
    "Kinova's kortex_api is not on PyPI. Download its Python wheel (kortex_api-<version>-py3-none-any.whl, "
    "e.g. 2.6.0.post3) from the download linked in the README / releases of "
    "https://github.com/Kinovarobotics/kortex (Kinova's artifactory: "
    "https://artifactory.kinovaapps.com/artifactory/generic-public/kortex/API/), then install it into this "
    "environment: `pip install --no-deps kortex_api-2.6.0.post3-py3-none-any.whl` and "
    "`pip install protobuf==3.20.3` (the wheel needs the old protobuf; use a separate venv if another "
    "package needs a newer one)."
)
CALIBRATION_TOL_M = 0.01  # m between Kortex's reported TCP and our FK of the measured joints
GRIPPER_SETTLE_S = 0.1
GRIPPER_TOL = 0.02


def import_kortex() -> dict[str, Any]:
    """The kortex_api modules the backend uses; raises ``ImportError`` with :data:`KORTEX_INSTALL`."""
    names = {
        "TCPTransport": "kortex_api.TCPTransport",
        "RouterClient": "kortex_api.RouterClient",
        "SessionManager": "kortex_api.SessionManager",
        "BaseClientRpc": "kortex_api.autogen.client_stubs.BaseClientRpc",
        "BaseCyclicClientRpc": "kortex_api.autogen.client_stubs.BaseCyclicClientRpc",
        "Base_pb2": "kortex_api.autogen.messages.Base_pb2",
        "Session_pb2": "kortex_api.autogen.messages.Session_pb2",
    }
    try:
        return {k: importlib.import_module(m) for k, m in names.items()}
    except ImportError as e:
        raise ImportError(f"{KORTEX_INSTALL} (import failed: {e})") from e


# ---------------------------------------------------------------------------------------------- one arm
class ArmClient(Protocol):
    """What the backend needs of one arm; :class:`KortexArm` is the real one, tests pass a recording fake.
    Angles in rad, positions in m, poses in the arm's base frame (x, y, z m, theta_x/y/z deg)."""

    arm: str

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def joint_angles(self) -> np.ndarray: ...

    def gripper_position(self) -> float: ...

    def tool_pose(self) -> np.ndarray: ...

    def start_joint_move(self, q: np.ndarray, speed: float) -> None: ...

    def start_cartesian_move(self, pose: np.ndarray, speed: float) -> None: ...

    def wait_action(self, timeout: float) -> None: ...

    def set_gripper(self, position: float, timeout: float) -> None: ...

    def stop(self) -> None: ...


def wrap_pi(q: np.ndarray) -> np.ndarray:
    """Angles to (-pi, pi] (Kortex reports degrees in [0, 360))."""
    return (np.asarray(q, float) + np.pi) % (2 * np.pi) - np.pi


class KortexArm:
    """One Gen3 over ``kortex_api`` (TCP session, BaseClient actions, BaseCyclic feedback)."""

    def __init__(self, arm: str, ip: str, config: DualKinovaConfig):
        self.arm, self.ip, self.config = arm, ip, config
        self.kortex = config.kortex  # the session settings (port, username, password)
        self.k = import_kortex()
        self._transport = self._router = self._session = self.base = self.cyclic = None
        self._event = threading.Event()
        self._outcome: str | None = None
        self._handle = None

    def connect(self) -> None:
        k, c = self.k, self.kortex
        self._transport = k["TCPTransport"].TCPTransport()
        self._router = k["RouterClient"].RouterClient(self._transport, lambda e: None)
        self._transport.connect(self.ip, c.port)
        info = k["Session_pb2"].CreateSessionInfo()
        info.username, info.password = c.username, c.password
        info.session_inactivity_timeout = 60000  # ms
        info.connection_inactivity_timeout = 2000  # ms
        self._session = k["SessionManager"].SessionManager(self._router)
        self._session.CreateSession(info)
        self.base = k["BaseClientRpc"].BaseClient(self._router)
        self.cyclic = k["BaseCyclicClientRpc"].BaseCyclicClient(self._router)
        mode = k["Base_pb2"].ServoingModeInformation()
        mode.servoing_mode = k["Base_pb2"].SINGLE_LEVEL_SERVOING
        self.base.SetServoingMode(mode)
        self._handle = self.base.OnNotificationActionTopic(
            self._on_action, k["Base_pb2"].NotificationOptions()
        )

    def _on_action(self, notification: Any) -> None:
        b = self.k["Base_pb2"]
        if notification.action_event == b.ACTION_END:
            self._outcome = "end"
            self._event.set()
        elif notification.action_event == b.ACTION_ABORT:
            self._outcome = "abort"
            self._event.set()

    def disconnect(self) -> None:
        try:
            if self.base is not None:
                self.base.Stop()
                if self._handle is not None:
                    self.base.Unsubscribe(self._handle)
            if self._session is not None:
                self._session.CloseSession()
        finally:
            if self._transport is not None:
                self._transport.disconnect()
            self._transport = self._router = self._session = self.base = self.cyclic = None

    def joint_angles(self) -> np.ndarray:
        angles = self.base.GetMeasuredJointAngles().joint_angles
        return wrap_pi(np.radians([a.value for a in angles][: len(F.JOINT_NAMES)]))

    def gripper_position(self) -> float:
        b = self.k["Base_pb2"]
        req = b.GripperRequest()
        req.mode = b.GRIPPER_POSITION
        return float(self.base.GetMeasuredGripperMovement(req).finger[0].value)

    def tool_pose(self) -> np.ndarray:
        f = self.cyclic.RefreshFeedback().base
        return np.array(
            [f.tool_pose_x, f.tool_pose_y, f.tool_pose_z, f.tool_pose_theta_x, f.tool_pose_theta_y,
             f.tool_pose_theta_z]
        )  # fmt: skip

    def _execute(self, action: Any) -> None:
        self._event.clear()
        self._outcome = None
        self.base.ExecuteAction(action)

    def start_joint_move(self, q: np.ndarray, speed: float) -> None:
        b = self.k["Base_pb2"]
        action = b.Action()
        action.name = f"iim {self.arm} joints"
        deg = np.degrees(np.asarray(q, float)) % 360.0
        for i, v in enumerate(deg):
            ja = action.reach_joint_angles.joint_angles.joint_angles.add()
            ja.joint_identifier, ja.value = i, float(v)
        action.reach_joint_angles.constraint.type = b.JOINT_CONSTRAINT_SPEED
        action.reach_joint_angles.constraint.value = float(np.degrees(speed))
        self._execute(action)

    def start_cartesian_move(self, pose: np.ndarray, speed: float) -> None:
        b = self.k["Base_pb2"]
        action = b.Action()
        action.name = f"iim {self.arm} pose"
        t = action.reach_pose.target_pose
        t.x, t.y, t.z, t.theta_x, t.theta_y, t.theta_z = (float(v) for v in pose)
        action.reach_pose.constraint.speed.translation = float(speed)
        action.reach_pose.constraint.speed.orientation = 30.0  # deg/s
        self._execute(action)

    def wait_action(self, timeout: float) -> None:
        if not self._event.wait(timeout):
            self.stop()
            raise TimeoutError(f"{self.arm} arm: action did not end within {timeout:.0f} s; arm stopped")
        if self._outcome == "abort":
            raise RuntimeError(f"{self.arm} arm: Kortex aborted the action (see the Web App for the fault)")

    def set_gripper(self, position: float, timeout: float) -> None:
        b = self.k["Base_pb2"]
        cmd = b.GripperCommand()
        cmd.mode = b.GRIPPER_POSITION
        finger = cmd.gripper.finger.add()
        finger.finger_identifier, finger.value = 1, float(position)
        self.base.SendGripperCommand(cmd)
        t0, last = time.monotonic(), None
        while time.monotonic() - t0 < timeout:
            time.sleep(GRIPPER_SETTLE_S)
            now = self.gripper_position()
            # Closing on film stops short of the target: settled (no more motion) counts as done.
            if abs(now - position) < GRIPPER_TOL or (last is not None and abs(now - last) < 1e-3):
                return
            last = now
        self.stop()
        raise TimeoutError(f"{self.arm} gripper did not settle within {timeout:.0f} s")

    def stop(self) -> None:
        if self.base is not None:
            self.base.Stop()


# ---------------------------------------------------------------------------------------------- backend
def tcp_to_base_pose(arm: str, T_tcp: np.ndarray) -> np.ndarray:
    """Table-frame TCP pose (4x4) -> Kortex target pose in the arm's base frame (x, y, z m, extrinsic xyz
    deg)."""
    T = np.linalg.inv(F.base_pose(arm)) @ np.asarray(T_tcp, float)
    return np.concatenate([T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)])


def base_pose_to_tcp(arm: str, pose: np.ndarray) -> np.ndarray:
    """Inverse of :func:`tcp_to_base_pose`."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", np.asarray(pose, float)[3:], degrees=True).as_matrix()
    T[:3, 3] = np.asarray(pose, float)[:3]
    return F.base_pose(arm) @ T


class KortexBackend:
    """Executes checked plans on the two arms; see the module docstring.

    ``client_factory(arm, ip)`` builds one :class:`ArmClient` (default: :class:`KortexArm`, which needs
    ``kortex_api``); ``camera_factory(configs)`` builds the LeRobot cameras (default:
    ``lerobot.cameras.utils.make_cameras_from_configs``). Tests pass fakes for both.
    """

    def __init__(
        self,
        config: DualKinovaConfig,
        client_factory: Callable[[str, str], ArmClient] | None = None,
        camera_factory: Callable[[dict], dict] | None = None,
    ):
        self.config = config
        self.kortex = config.kortex  # the Kortex backend's own settings (addresses, cameras, timeouts)
        self.client_factory = client_factory
        if camera_factory is None:
            from lerobot.cameras.utils import make_cameras_from_configs

            camera_factory = make_cameras_from_configs
        self.cameras: dict[str, Any] = camera_factory(dict(self.kortex.cameras))
        self.clients: dict[str, ArmClient] = {}
        self._captures: dict[str, np.ndarray] = {}
        self._top_depth: np.ndarray | None = None
        self._top_q: np.ndarray | None = None
        self._kin: Any = None
        self.executed: list[dict] = []

    # ------------------------------------------------------------------------------------ lifecycle
    @property
    def is_connected(self) -> bool:
        return bool(self.clients)

    def connect(self) -> None:
        factory = self.client_factory
        if factory is None:
            import_kortex()  # fail before touching any arm, with the install instructions

            def factory(arm: str, ip: str) -> ArmClient:
                return KortexArm(arm, ip, self.config)

        ips = {"right": self.kortex.right_ip, "left": self.kortex.left_ip}
        try:
            for arm in ARMS:
                client = factory(arm, ips[arm])
                client.connect()
                self.clients[arm] = client
            for cam in self.cameras.values():
                cam.connect()
        except BaseException:
            self.disconnect()
            raise

    def disconnect(self) -> None:
        """Stop both arms, then close the sessions and the cameras (errors of one do not skip the others)."""
        errors = []
        for client in self.clients.values():
            try:
                client.stop()
            except Exception as e:  # noqa: BLE001 - keep stopping / closing the rest
                errors.append(e)
        for client in self.clients.values():
            try:
                client.disconnect()
            except Exception as e:  # noqa: BLE001
                errors.append(e)
        for cam in self.cameras.values():
            try:
                if getattr(cam, "is_connected", False):
                    cam.disconnect()
            except Exception as e:  # noqa: BLE001
                errors.append(e)
        self.clients = {}
        if errors:
            raise RuntimeError(f"errors while disconnecting: {errors}")

    def joint_state(self) -> tuple[dict[str, np.ndarray], dict[str, float]]:
        q = {arm: np.asarray(self.clients[arm].joint_angles(), float) for arm in ARMS}
        g = {arm: float(self.clients[arm].gripper_position()) for arm in ARMS}
        return q, g

    def top_view_joints(self, planner: PrimitivePlanner) -> np.ndarray:
        """Joints of the right arm for the top view: the wrist camera (flange) looking straight down at the
        table centre from ``config.backend.top_view_height``."""
        self._kin = planner.kin
        T = top_view_pose(planner.kin, self.kortex.top_view_height)
        self._top_q = planner.kin.solve("right", T, q_init=planner.ready_q["right"], frame="flange")
        return self._top_q

    # ----------------------------------------------------------------------------------- calibration
    def calibration_errors(self) -> dict[str, float]:
        """Per arm: distance (m) between Kortex's reported TCP and our FK of the measured joints."""
        if self._kin is None:
            from iim_lerobot.kinematics.ik import DualArmKinematics

            self._kin = DualArmKinematics()
        q, _ = self.joint_state()
        out = {}
        for arm in ARMS:
            reported = base_pose_to_tcp(arm, self.clients[arm].tool_pose())[:3, 3]
            out[arm] = float(np.linalg.norm(reported - self._kin.fk(arm, q[arm])[:3, 3]))
        return out

    def is_calibrated(self) -> bool:
        return all(e <= CALIBRATION_TOL_M for e in self.calibration_errors().values())

    def calibrate(self) -> None:
        errs = self.calibration_errors()
        bad = {a: round(e, 4) for a, e in errs.items() if e > CALIBRATION_TOL_M}
        if bad:
            raise RuntimeError(
                f"Kortex TCP and our FK differ by {bad} m (tolerance {CALIBRATION_TOL_M} m): set the tool "
                f"transform to z = {F.TCP_OFFSET} m in Kinova's Web App and check the base poses in "
                "iim_lerobot/kinematics/frames.py"
            )

    # ------------------------------------------------------------------------------------- execution
    def _wait(self, arms: list[str]) -> None:
        try:
            for arm in arms:
                self.clients[arm].wait_action(self.kortex.action_timeout_s)
        except BaseException:
            for client in self.clients.values():
                client.stop()
            raise

    def execute(self, plan: Plan, action: np.ndarray | None = None) -> dict:
        """Run a checked plan command by command; returns the executed command summaries."""
        if not plan.checked:
            raise RuntimeError("refusing to execute a plan that was not safety-checked")
        if not self.clients:
            raise RuntimeError("kortex backend is not connected")
        done: list[dict] = []
        for cmd in plan.commands:
            if isinstance(cmd, ArmMove):
                arms = list(cmd.trajectories)
                for arm in arms:
                    if cmd.mode == "joint":
                        self.clients[arm].start_joint_move(cmd.trajectories[arm][-1], self.config.joint_speed)
                    else:
                        self.clients[arm].start_cartesian_move(
                            tcp_to_base_pose(arm, cmd.tcp[arm]), self.config.tcp_speed
                        )
                self._wait(arms)
            elif isinstance(cmd, GripperMove):
                try:
                    self.clients[cmd.arm].set_gripper(cmd.position, self.kortex.action_timeout_s)
                except BaseException:
                    for client in self.clients.values():
                        client.stop()
                    raise
            elif isinstance(cmd, Capture):
                self._captures[cmd.camera] = self._read(f"wrist_{cmd.arm}", cmd.camera)
                if cmd.camera == "top" and getattr(
                    self.kortex.cameras.get("wrist_right"), "use_depth", False
                ):
                    self._top_depth = (
                        np.asarray(self.cameras["wrist_right"].read_depth(), dtype=float) / 1000.0
                    )
            done.append(cmd.summary())
        self.executed.extend(done)
        return {"executed": done}

    # ---------------------------------------------------------------------------------------- images
    def _size(self, name: str) -> tuple[int, int]:
        return self.config.camera_sizes()[name]

    def _read(self, camera: str, key: str) -> np.ndarray:
        import cv2

        frame = np.asarray(self.cameras[camera].read())
        h, w = self._size(key)
        if frame.shape[:2] != (h, w):
            frame = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
        return frame.astype(np.uint8)

    def observe(self, sweep: Plan | None, names: list[str]) -> dict[str, np.ndarray]:
        """Run the sweep (captures top and side views) when given, then read both wrist cameras now. Views
        that could not be taken (the knot stage) repeat the last capture, or are black before the first."""
        if sweep is not None:
            self.execute(sweep)
        out = {}
        for name in names:
            if name in ("wrist_right", "wrist_left"):
                out[name] = self._read(name, name)
            else:
                h, w = self._size(name)
                out[name] = self._captures.get(name, np.zeros((h, w, 3), np.uint8))
        return out

    def top_view(self) -> tuple[np.ndarray, CameraCalibration]:
        """The last top image and its nominal calibration: FK of the top-view joints (the flange frame is the
        OpenCV camera frame of a look-at pose) and a D435i's nominal field of view."""
        if self._top_q is None or self._kin is None:
            raise RuntimeError("no top view yet: connect the robot first")
        h, w = self._size("top")
        cal = top_view_camera(self._kin, self._top_q, (h, w))
        return self._captures.get("top", np.zeros((h, w, 3), np.uint8)), cal

    def surface_point(self, uv: tuple[float, float]) -> np.ndarray | None:
        """Table point under top-image pixel ``uv`` from the D435i depth of the last top view (None without
        depth: enable ``use_depth`` on the wrist_right camera)."""
        if self._top_depth is None:
            return None
        _, cal = self.top_view()
        d = self._top_depth
        col = int(np.clip(uv[0] * d.shape[1] / cal.width, 0, d.shape[1] - 1))
        row = int(np.clip(uv[1] * d.shape[0] / cal.height, 0, d.shape[0] - 1))
        z = float(d[row, col])
        if not z > 0:
            return None
        return cal.backproject(np.array([uv], float), np.array([z]))[0]
