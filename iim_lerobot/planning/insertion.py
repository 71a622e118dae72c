"""The end step: where and along which direction each gripper enters its handle ring (paper, section 3.3,
"the normal of the TLS plane of each handle ring is the insertion direction"). Shared by the expert, which
reads the rings off the simulated mesh, and the learned loop, which reads them off a triangulated skeleton.
"""

from __future__ import annotations

import numpy as np

from iim_lerobot.geometry.planes import fit_ring_plane, ring_aim_point
from iim_lerobot.task.actions import WORKSPACE_HIGH, WORKSPACE_LOW, MacroAction, Primitive
from iim_lerobot.task.skeleton import BODY, NUM_KEYPOINTS, RINGS

MAX_INSERT_TILT_DEG = 45.0
# How the learned end step orients each insertion. "tls": the paper's TLS-plane normal. "ring_axis": the
# horizontal line through the two ring centres, each ring entered from its outer side; it keeps the TLS
# plane's deepest point as the aim. Why the choice: a learned skeleton's rings come out collapsed towards a
# line (middle singular value 10-40 mm, the true rings' 30-80 mm), which fixes a ring's centre far better
# than its plane: at the expert's end states their TLS normals were 20-90 degrees off, the ring axis 10-60.
# From exact keypoints the TLS normal is the better one (README, "Table 1 in simulation"). "sightline": along
# a side camera's ray through each ring's opening (``planning.sightline``); it needs the side views, so
# ``end_action_from_skeleton`` plans only the first two (``SKELETON_NORMALS``).
SKELETON_NORMALS = ("tls", "ring_axis")
INSERT_NORMALS = (*SKELETON_NORMALS, "sightline")


def insertion_direction(outward_normal: np.ndarray) -> np.ndarray:
    """Into the ring along its normal, levelled to the horizontal when the normal is within
    ``MAX_INSERT_TILT_DEG`` of it: the path through the ring opening crosses it at the same aim point, a
    level finger stays clear of the table, and the arms reach level tool poses far more often (see
    ``iim_lerobot/kinematics/reachability.py``) than ones pointing down across the table."""
    n = -np.asarray(outward_normal, dtype=float)
    flat = np.array([n[0], n[1], 0.0])
    norm = float(np.linalg.norm(flat))
    if norm > np.cos(np.radians(MAX_INSERT_TILT_DEG)):
        return flat / norm
    return n


def turned(n: np.ndarray, yaw: float = 0.0, tilt: float = 0.0) -> np.ndarray:
    """Unit ``n`` turned by ``yaw`` (rad) about the vertical, then pitched ``tilt`` (rad) further down
    (negative: up): the neighbours of an insertion direction that still pass through the same aim point."""
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.array([c * n[0] - s * n[1], s * n[0] + c * n[1], n[2]], dtype=float)
    hor = float(np.linalg.norm(m[:2]))
    if tilt and hor > 1e-6:
        el = np.arctan2(m[2], hor) - tilt
        m = np.array([m[0] / hor * np.cos(el), m[1] / hor * np.cos(el), np.sin(el)])
    return m / np.linalg.norm(m)


def end_action_from_skeleton(points19: np.ndarray, normal: str = "tls") -> tuple[MacroAction | None, str]:
    """Insert-and-lift from a 3-D skeleton (19, 3) in the table frame: each ring's TLS plane, its normal
    turned away from the body, the deepest point of its opening as the aim; the right arm takes the ring
    on the table's right (larger x) so the arms never cross. ``normal`` (one of ``SKELETON_NORMALS``) picks
    the insertion direction: the TLS normal (the paper; default) or the ring axis (see there).

    Returns the action, or None and the reason when a ring has fewer than 3 finite points, a degenerate
    plane, or an aim point outside the workspace."""
    if normal not in SKELETON_NORMALS:
        raise ValueError(
            f"end_action_from_skeleton: normal={normal!r} must be one of {SKELETON_NORMALS} (the skeleton "
            "alone; 'sightline' also needs the side views: planning.sightline.end_action_from_sight_lines)"
        )
    pts = np.asarray(points19, dtype=float)
    if pts.shape != (NUM_KEYPOINTS, 3):
        raise ValueError(f"end_action_from_skeleton: points19 must be ({NUM_KEYPOINTS}, 3), got {pts.shape}")
    body = pts[list(BODY)]
    body = body[np.all(np.isfinite(body), axis=1)]
    if len(body) == 0:
        return None, "no finite body keypoint to orient the ring normals"
    away = body.mean(axis=0)
    aims, normals, centres = {}, {}, {}
    for name, idx in RINGS.items():
        ring = pts[list(idx)]
        ring = ring[np.all(np.isfinite(ring), axis=1)]
        if len(ring) < 3:
            return None, f"{name} ring: only {len(ring)} finite keypoints (3 needed for a plane)"
        plane = fit_ring_plane(ring, away_from=away)
        aims[name], _ = ring_aim_point(ring, plane)
        normals[name], centres[name] = plane["normal"], plane["centre"]
        if not np.all((aims[name] >= WORKSPACE_LOW) & (aims[name] <= WORKSPACE_HIGH)):
            return None, f"{name} ring aim point {np.round(aims[name], 3).tolist()} is outside the workspace"
    if normal == "ring_axis":
        axis = centres["left"] - centres["right"]
        axis[2] = 0.0
        if np.linalg.norm(axis) < 0.05:
            return None, f"ring centres {np.linalg.norm(axis) * 100:.1f} cm apart: no axis to insert along"
        axis /= np.linalg.norm(axis)
        normals = {"left": axis, "right": -axis}  # outward: away from the other ring
    on_right, on_left = sorted(aims, key=lambda h: -aims[h][0])
    act = MacroAction(
        Primitive.END,
        R=aims[on_right],
        L=aims[on_left],
        n_R=insertion_direction(normals[on_right]),
        n_L=insertion_direction(normals[on_left]),
    )
    return act, "ok"
