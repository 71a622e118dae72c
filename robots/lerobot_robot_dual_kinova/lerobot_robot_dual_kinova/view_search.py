"""The side-view poses of the left wrist camera: the reachable look-at positions nearest to the rig's views,
and the IK of stored view positions.

``config_dual_kinova.VIEW_POSITIONS`` holds the result of :func:`search_view_positions` for the rig's 15
views; ``iim-experiments``' ``view_search`` command (``iim_experiments.view_search``) prints it again after a
base pose or the TCP changes. The robot solves :func:`view_joints` of the stored positions when it connects.
"""

from __future__ import annotations

import numpy as np
from iim_lerobot.kinematics.ik import DualArmKinematics, UnreachableError

from .plans import UnreachableWaypointError


def view_candidates(
    position: np.ndarray, target: np.ndarray, max_azimuth_deg: float = 120.0, max_elevation_deg: float = 40.0
) -> np.ndarray:
    """Positions on nearby viewing spheres around ``target`` (radius -0.15..+0.05 m, azimuth within
    ``max_azimuth_deg``, elevation within ``max_elevation_deg`` and 10..80 deg, 5 deg steps), sorted by
    distance from ``position`` (the rig's view), nearest first."""
    rel = np.asarray(position, float) - np.asarray(target, float)
    r0 = float(np.linalg.norm(rel))
    el0 = float(np.arcsin(rel[2] / r0))
    az0 = float(np.arctan2(rel[1], rel[0]))
    d_el = np.radians(np.arange(-max_elevation_deg, max_elevation_deg + 1e-9, 5.0))
    d_az = np.radians(np.arange(-max_azimuth_deg, max_azimuth_deg + 1e-9, 5.0))
    r = np.array([r0, r0 - 0.05, r0 - 0.10, r0 - 0.15, r0 + 0.05])[:, None, None]
    el = np.clip(el0 + d_el, np.radians(10.0), np.radians(80.0))[None, :, None]
    az = (az0 + d_az)[None, None, :]
    xyz = np.stack(
        np.broadcast_arrays(r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)), -1
    )
    pts = np.unique(np.round(xyz.reshape(-1, 3) + target, 6), axis=0)
    return pts[np.argsort(np.linalg.norm(pts - position, axis=1), kind="stable")]


def search_view_positions(
    kin: DualArmKinematics,
    rig_positions: np.ndarray,
    target: np.ndarray,
    min_separation: float = 0.05,
    arm: str = "left",
) -> tuple[np.ndarray, list[np.ndarray]]:
    """For each rig view, the nearest position (``view_candidates``) whose look-at pose (wrist camera =
    flange, image upright) IK reaches, at least ``min_separation`` from the views already chosen (so two
    unreachable rig views do not collapse onto one). Returns (positions (h, 3), joints per view)."""
    chosen: list[np.ndarray] = []
    qs: list[np.ndarray] = []
    q_prev = None
    for i, p in enumerate(np.asarray(rig_positions, float)):
        for c in view_candidates(p, target):
            if any(np.linalg.norm(c - o) < min_separation for o in chosen):
                continue
            q = kin.reachable(arm, kin.look_at(c, target), q_init=q_prev, frame="flange")
            if q is not None:
                chosen.append(c)
                qs.append(q)
                q_prev = q
                break
        else:
            raise RuntimeError(f"no reachable view pose near rig view {i} at {np.round(p, 3).tolist()}")
    return np.array(chosen), qs


def view_joints(
    kin: DualArmKinematics, positions: np.ndarray, target: np.ndarray, arm: str = "left"
) -> list[np.ndarray]:
    """IK of given view positions (look-at poses, flange frame); raises ``UnreachableWaypointError``."""
    out: list[np.ndarray] = []
    q_prev = None
    for i, p in enumerate(np.asarray(positions, float)):
        try:
            q_prev = kin.solve(arm, kin.look_at(p, target), q_init=q_prev, frame="flange")
        except UnreachableError as e:
            raise UnreachableWaypointError(f"view_{i:02d}/{arm}", e, "look-at pose") from e
        out.append(q_prev)
    return out
