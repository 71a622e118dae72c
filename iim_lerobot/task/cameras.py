"""Camera rig of the bag world: the top-down C_right view, the h = 15 side-view poses of C_left and the
two wrist views of the knot stage. Poses are in the table frame (see ``iim_lerobot.task.actions``)."""

from __future__ import annotations

import os

import numpy as np

from iim_lerobot.geometry.camera import CameraCalibration, from_mujoco_camera, load_calibrations
from iim_lerobot.task.primitives import INSERT_LIFT_HEIGHT, KNOT_OUTWARDS, knot_tcp

# C_right looks straight down over the table round the arms' workspace. The paper's field, 75.4 cm x 56.6 cm
# "with the plastic bag at the center" (section 3.1), is the workspace (``actions.WORKSPACE_LOW/HIGH``); a
# fixed camera with that field cuts off a handle on most of the expert's frames (our bag lies near flat, not
# a crumpled heap, and a pick sets it down up to a bag length from its place point), and a handle φ cannot
# see is one it cannot tell from the bottom seal (docs/results/grasps.md, "C_right's view"). So the view is
# wider than the workspace, at the same 4:3 and 160 x 120 pixels (6.9 mm per pixel against 4.7).
TOP_FIELD = (1.10, 0.825)
TOP_HEIGHT = 0.80
TOP_FOVY_DEG = float(np.degrees(2 * np.arctan(TOP_FIELD[1] / 2 / TOP_HEIGHT)))
TOP_SIZE = (120, 160)  # (height, width) the policy sees
SIDE_SIZE = (240, 320)
WRIST_SIZE = (120, 160)
SIDE_FOVY_DEG = 55.0
WRIST_FOVY_DEG = 50.0  # the knot's handles fill the view (the D435i's colour camera: 42 x 69 degrees)
NUM_SIDE_VIEWS = 15
SIDE_TARGET = np.array([0.0, 0.0, 0.10])
SIDE_RADIUS = 0.62


TOP_XYAXES = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])  # image right = table +x, image up = table +y


def top_calibration(size: tuple[int, int] = TOP_SIZE) -> CameraCalibration:
    """C_right's calibration without building a world (it never moves): what the scene's ``top`` camera
    exports, so rules that work on the top view (placement side, the expert's mask) share its geometry."""
    h, w = size
    x, y = TOP_XYAXES[:3], TOP_XYAXES[3:]
    xmat = np.stack([x, y, np.cross(x, y)], axis=1)
    return from_mujoco_camera("top", w, h, TOP_FOVY_DEG, np.array([0.0, 0.0, TOP_HEIGHT]), xmat)


def top_view_calibration(
    calibration_file: str | os.PathLike[str] | None, size: tuple[int, int]
) -> CameraCalibration:
    """The top view's camera at ``size`` (height, width): the ``top`` entry of ``calibration_file`` (a
    robot's cameras, ``geometry.camera.save_calibrations``), or C_right of the simulated scene when None.
    What φ's pixel targets, its reach mask and RP's grasp points go through."""
    if not calibration_file:
        return top_calibration(size)
    cams = load_calibrations(calibration_file)
    if "top" not in cams:
        raise ValueError(
            f"{calibration_file}: no 'top' camera (it has {sorted(cams)}): the grasp planner maps top-view "
            "pixels to table points through it; write the robot's file again with "
            "python -m lerobot_robot_dual_kinova.side_cameras"
        )
    top = cams["top"]
    if (top.height, top.width) != tuple(size):
        raise ValueError(
            f"{calibration_file}: camera 'top' is calibrated for {(top.height, top.width)} (height, width), "
            f"the top images are {tuple(size)}"
        )
    return top


def in_top_view(points: np.ndarray, size: tuple[int, int] = TOP_SIZE) -> np.ndarray:
    """(N,) bool: which points (N, 3), table frame, C_right's image shows (their pixel inside the image, in
    front of the camera). A grasp φ cannot see is one it cannot choose: a handle outside this view is out of
    the learned loop's reach, though not of the privileged expert's."""
    calib = top_calibration(size)
    uv, _ = calib.project(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    return calib.in_image(uv)  # a point behind the camera projects to NaN, outside


def top_view_coverage(vertices: np.ndarray, handle_vertices: dict[str, np.ndarray]) -> dict:
    """What C_right's image shows of a bag: the share of its film ``vertices`` in view (``film``) and, per
    handle (``handle_vertices``: the mesh's index sets), whether all of it is (``handles``)."""
    seen = in_top_view(vertices)
    return {
        "film": round(float(seen.mean()), 3),
        "handles": {side: bool(seen[v].all()) for side, v in handle_vertices.items()},
    }


def side_calibrations(
    size: tuple[int, int] = SIDE_SIZE, h: int = NUM_SIDE_VIEWS
) -> dict[str, CameraCalibration]:
    """The h fixed side cameras of the simulated scene (``side_00`` ...), without building a world: what
    ``BagWorld.calibration`` exports for them, for policies that triangulate or reconstruct from the views."""
    out = {}
    for name, pos in zip(side_view_names(h), side_view_positions(h), strict=True):
        xy = look_at_xyaxes(pos, SIDE_TARGET)
        x, y = xy[:3], xy[3:]
        xmat = np.stack([x, y, np.cross(x, y)], axis=1)
        out[name] = from_mujoco_camera(name, size[1], size[0], SIDE_FOVY_DEG, pos, xmat)
    return out


def side_view_positions(h: int = NUM_SIDE_VIEWS) -> np.ndarray:
    """Widely separated viewpoints: azimuths spread round the bag, elevations cycling 25/40/55 degrees."""
    az = np.radians(-90 + np.arange(h) * 360.0 / h)
    el = np.radians(np.array([25.0, 40.0, 55.0])[np.arange(h) % 3])
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    return SIDE_TARGET + SIDE_RADIUS * d


def look_at_xyaxes(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """MuJoCo ``xyaxes`` (camera x right, y up, looking along -z) of a camera at pos looking at target."""
    fwd = target - pos
    fwd = fwd / np.linalg.norm(fwd)
    x = np.cross(fwd, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(x, fwd)
    return np.concatenate([x, y])


def side_view_names(h: int = NUM_SIDE_VIEWS) -> list[str]:
    return [f"side_{i:02d}" for i in range(h)]


# The wrist cameras are fixed in their gripper's frame, as a camera on a wrist is, and mounted for the knot.
# In the knot pose the right one looks from in front of the left loop, level with it, at knot action 1's goal
# (its rear layer); the left one, which backs off after action 1, looks down from above its own palm at where
# the right handle then hangs (action 2's goal). A mount in front of and above its own TCP shows the goal's
# pixel hidden by a palm far more often.
# Offsets from the TCP in the knot pose: (inwards, towards the other gripper; +y; up), m.
WRIST_EYE = {"right": (0.12, -0.20, 0.03), "left": (0.12, -0.04, 0.20)}
WRIST_LOOK_AT = {"right": (0.205, 0.0, -0.03), "left": (0.14, 0.09, 0.0)}


def _knot_view(arm: str) -> tuple[np.ndarray, np.ndarray]:
    """``arm``'s wrist camera in the knot pose: its eye's offset from the TCP and its world_from_camera
    rotation (MuJoCo's camera axes: x right, y up, looking along -z)."""
    inward = -KNOT_OUTWARDS[arm]

    def knot_frame(rel: tuple[float, float, float]) -> np.ndarray:
        return rel[0] * inward + np.array([0.0, rel[1], rel[2]])

    eye, target = knot_frame(WRIST_EYE[arm]), knot_frame(WRIST_LOOK_AT[arm])
    back = (eye - target) / np.linalg.norm(eye - target)  # a MuJoCo camera looks along its -z
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    return eye, np.stack([right, np.cross(back, right), back], axis=1)


def wrist_camera_mount(arm: str) -> tuple[np.ndarray, np.ndarray]:
    """Position and quaternion (w, x, y, z) of ``arm``'s wrist camera in its gripper's frame: the view that
    ``WRIST_EYE`` and ``WRIST_LOOK_AT`` give in the knot pose."""
    # scipy only here, where the scene is built: the plugins read this module at start-up
    from scipy.spatial.transform import Rotation

    from iim_lerobot.geometry.rotations import quat_from_minus_z, quat_matrix

    eye, world_from_cam = _knot_view(arm)
    world_from_gripper = quat_matrix(quat_from_minus_z(KNOT_OUTWARDS[arm]))
    rot = Rotation.from_matrix(world_from_gripper.T @ world_from_cam)
    return world_from_gripper.T @ eye, rot.as_quat(scalar_first=True)


def knot_wrist_calibrations(
    size: tuple[int, int] = WRIST_SIZE, lift_height: float = INSERT_LIFT_HEIGHT
) -> dict[str, CameraCalibration]:
    """The two wrist cameras where the knot primitives read them, without building a world: ``wrist_right``
    at knot action 1 and ``wrist_left`` at knot action 2 (the grippers stand in the same knot pose for every
    bag, and each camera is fixed in its gripper's frame). What ``BagWorld.calibration`` exports then."""
    h, w = size
    out = {}
    for arm, k in (("right", 1), ("left", 2)):
        eye, world_from_cam = _knot_view(arm)
        name = f"wrist_{arm}"
        out[name] = from_mujoco_camera(name, w, h, WRIST_FOVY_DEG, knot_tcp(arm, k, lift_height) + eye,
                                       world_from_cam.ravel())  # fmt: skip
    return out
