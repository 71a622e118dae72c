"""The cameras of the ``dual_kinova`` robot: where the left wrist camera is at each view pose, as the
calibrations the decision policy triangulates with, and the right wrist camera at the top-view pose, which
φ and RP map pixels to table points through (``--policy.calibration_file``).

The robot's view poses are not the simulated rig's (only 6 of its 15 are reachable by the left arm, see
``config_dual_kinova.VIEW_POSITIONS``), so the ``iim`` loop must not use ``task.cameras.side_calibrations``
on the robot: its triangulated skeleton and its SfM grasp depth both read the cameras' poses. Each
calibration here is the forward kinematics of the view joints (the flange frame is the OpenCV camera frame,
as ``poses.camera_pose_from_flange`` and the kortex top view take it) with the simulated wrist camera's
field of view (sim) or the D435i's nominal one (kortex: calibrate the real camera's intrinsics and its offset
from the flange before trusting a triangulation). The simulated top camera is the scene's fixed C_right
(``task.cameras.top_calibration``); the real one is the right wrist camera at ``top_view_height``, which sees
a smaller, nearer field than the simulated C_right, so a φ trained in the sim does not carry over as it is.

    python -m lerobot_robot_dual_kinova.side_cameras --out outputs/dual_kinova_side_cameras.json
    lerobot-record --robot.type=dual_kinova ... --policy.path=<iim bundle> \\
        --policy.calibration_file=outputs/dual_kinova_side_cameras.json
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from iim_lerobot.geometry.camera import CameraCalibration, intrinsics_from_fovy, save_calibrations
from iim_lerobot.task.cameras import SIDE_FOVY_DEG, side_view_names, top_calibration

from .config_dual_kinova import VIEW_TARGET, DualKinovaConfig, KortexBackendConfig

D435I_COLOR_VFOV_DEG = 42.0  # nominal vertical field of view of the D435i colour camera


def side_fovy_deg(backend: str) -> float:
    """Vertical field of view of the left wrist camera: the simulated one's, or the D435i's nominal one."""
    return SIDE_FOVY_DEG if backend == "sim" else D435I_COLOR_VFOV_DEG


def view_calibrations(
    kinematics: Any,
    view_q: Sequence[np.ndarray],
    size: tuple[int, int],
    fovy_deg: float,
    names: Sequence[str] | None = None,
) -> dict[str, CameraCalibration]:
    """``side_XX`` -> calibration of the left wrist camera at each view's joints (``kinematics``: anything
    with ``fk(arm, q, frame="flange")``; ``size``: (height, width) of the side images)."""
    h, w = size
    names = list(side_view_names(len(view_q)) if names is None else names)
    if len(names) != len(view_q):
        raise ValueError(f"{len(names)} camera names for {len(view_q)} view poses")
    K = intrinsics_from_fovy(w, h, fovy_deg)
    return {
        n: CameraCalibration(
            n, w, h, K, kinematics.fk("left", np.asarray(q, float), frame="flange"), np.zeros(5)
        )
        for n, q in zip(names, view_q, strict=True)
    }


def robot_side_calibrations(
    config: DualKinovaConfig, backend: str | None = None
) -> dict[str, CameraCalibration]:
    """The side cameras of a robot with this config, without connecting it (the view joints are solved from
    ``config.side_view_positions()`` exactly as ``DualKinova.connect`` solves them). ``backend`` (``sim`` or
    ``kortex``, default the config's) picks the camera's field of view, so the real robot's file can be
    written without the Kortex settings a ``KortexBackendConfig`` requires."""
    from iim_lerobot.kinematics.ik import DualArmKinematics

    from .view_search import view_joints

    kin = DualArmKinematics()
    view_q = view_joints(kin, config.side_view_positions(), np.array(VIEW_TARGET))
    size = (config.side_height, config.side_width)
    return view_calibrations(kin, view_q, size, side_fovy_deg(backend or config.backend.type))


def top_view_pose(kinematics: Any, height: float) -> np.ndarray:
    """The right wrist camera's top-view pose (flange frame): straight down at the table centre from
    ``height``."""
    return kinematics.look_at((0.0, 0.0, float(height)), (0.0, 0.0, 0.0))


def top_view_camera(kinematics: Any, top_q: np.ndarray, size: tuple[int, int]) -> CameraCalibration:
    """The real right wrist camera (a D435i, nominal intrinsics) at the top-view joints ``top_q``: FK of
    the flange, the OpenCV camera frame of a look-at pose."""
    h, w = size
    T = kinematics.fk("right", np.asarray(top_q, float), frame="flange")
    return CameraCalibration("top", w, h, intrinsics_from_fovy(w, h, D435I_COLOR_VFOV_DEG), T, np.zeros(5))


def robot_top_calibration(config: DualKinovaConfig, backend: str | None = None) -> CameraCalibration:
    """The top view's camera of a robot with this config, without connecting it: the simulated scene's
    fixed C_right (sim), or the right wrist camera at the top-view pose that ``KortexBackend`` solves
    (``top_view_height``; kortex)."""
    size = (config.top_height, config.top_width)
    if (backend or config.backend.type) == "sim":
        return top_calibration(size)
    from iim_lerobot.kinematics.ik import DualArmKinematics

    kin = DualArmKinematics()
    height = float(getattr(config.backend, "top_view_height", KortexBackendConfig.top_view_height))
    q = kin.solve("right", top_view_pose(kin, height), frame="flange")
    return top_view_camera(kin, q, size)


def main(argv: list[str] | None = None) -> int:
    d = DualKinovaConfig()
    ap = argparse.ArgumentParser(prog="python -m lerobot_robot_dual_kinova.side_cameras", description=__doc__)
    ap.add_argument("--out", required=True, help="calibration JSON to write (iim-camera-v1)")
    ap.add_argument("--backend", default=d.backend.type, choices=["sim", "kortex"], help="whose wrist camera")
    ap.add_argument("--side-views", type=int, default=d.side_views)
    ap.add_argument("--side-height", type=int, default=d.side_height)
    ap.add_argument("--side-width", type=int, default=d.side_width)
    ap.add_argument("--top-height", type=int, default=d.top_height)
    ap.add_argument("--top-width", type=int, default=d.top_width)
    args = ap.parse_args(argv)
    cfg = DualKinovaConfig(
        side_views=args.side_views,
        side_height=args.side_height,
        side_width=args.side_width,
        top_height=args.top_height,
        top_width=args.top_width,
    )
    cams = {**robot_side_calibrations(cfg, args.backend), "top": robot_top_calibration(cfg, args.backend)}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    save_calibrations(args.out, cams)
    n = len(cams) - 1
    print(f"wrote {n} side cameras and the top camera of dual_kinova ({args.backend}) to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
