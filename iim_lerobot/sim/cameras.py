"""Camera rig of the bag world: the top-down C_right view, the h = 15 side-view poses of C_left and the
two wrist views of the knot stage. Poses are in the table frame (see ``iim_lerobot.actions``)."""

from __future__ import annotations

import numpy as np

from iim_lerobot.geometry.camera import CameraCalibration, from_mujoco_camera

# C_right looks straight down over 75.4 cm x 56.6 cm with the bag centred (paper, section 3.1).
TOP_FIELD = (0.754, 0.566)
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
