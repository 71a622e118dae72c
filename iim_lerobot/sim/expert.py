"""The scripted demonstrator: it reads the ground truth and does what the paper's human did. It always
grasps a handle (the uncovered handle point highest above the table), uses p1 for ordinary steps and p2
when both handles lie free and apart, picks the place side with the placement rule, declares the end when
the bag stands (``standing_pose``), and gives the knot goals on the handle layers the knot needs.
"""

from __future__ import annotations

import cv2
import numpy as np

from iim_lerobot.actions import (
    GOAL,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
    L,
    MacroAction,
    Primitive,
    R,
    encode,
)
from iim_lerobot.envs.state import STAGE_ADJUST, STAGE_KNOT1, STAGE_KNOT2, decode_state
from iim_lerobot.geometry.planes import ring_aim_point
from iim_lerobot.planning.placement import placement_side
from iim_lerobot.sim import cameras as rig
from iim_lerobot.sim.bag import build_bag_mesh
from iim_lerobot.sim.variants import BagParams
from iim_lerobot.sim.world import ring_geometry, standing_pose
from iim_lerobot.skeleton import KEYPOINT_INDEX, RINGS

_MESH = build_bag_mesh(BagParams())  # topology only: identical for every bag size
GRASP_BELOW = 0.01  # the fingertips close this far below the film they aim at
P2_MIN_SEPARATION = 0.12


def covered(points: np.ndarray, vertices: np.ndarray, margin: float = 0.01) -> np.ndarray:
    """True where some film triangle lies above the point (by more than ``margin``) in its vertical column."""
    tri = vertices[_MESH.triangles]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    out = np.zeros(len(points), dtype=bool)
    for i, p in enumerate(points):
        v0, v1, v2 = b[:, :2] - a[:, :2], c[:, :2] - a[:, :2], p[:2] - a[:, :2]
        den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
        ok = np.abs(den) > 1e-10
        den = np.where(ok, den, 1.0)
        s = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
        t = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
        inside = ok & (s >= 0) & (t >= 0) & (s + t <= 1)
        z = a[:, 2] + s * (b[:, 2] - a[:, 2]) + t * (c[:, 2] - a[:, 2])
        out[i] = bool(np.any(inside & (z > p[2] + margin)))
    return out


def top_mask(vertices: np.ndarray, size: tuple[int, int] = rig.TOP_SIZE) -> np.ndarray:
    """The bag's silhouette in the top-down view, rasterised from the film triangles."""
    h, w = size
    pts, _ = rig.top_calibration(size).project(vertices)
    mask = np.zeros((h, w), np.uint8)
    for t in _MESH.triangles:
        cv2.fillConvexPoly(mask, np.round((pts[t] - 0.5) * 16).astype(np.int32), 1, shift=4)  # centres
    return mask.astype(bool)


def handle_grasp(vertices: np.ndarray, handle: str) -> tuple[np.ndarray, float] | None:
    """The highest uncovered point of a handle strip, with the yaw that closes the jaws across the strip."""
    idx = _MESH.handle_vertices[handle]
    pts = vertices[idx]
    free = ~covered(pts, vertices)
    if not free.any():
        return None
    apex = np.isin(idx, _MESH.apex[handle]) & free
    # the sealed top is where a person takes a handle; else the highest free point of the strip
    pick = apex if apex.any() else free
    best = idx[pick][np.argmax(pts[pick, 2])]
    p = vertices[best]
    foot = vertices[_MESH.keypoint_vertex[KEYPOINT_INDEX[f"{handle}_ring_front_foot"]]]
    along = vertices[_MESH.apex[handle]].mean(axis=0)[:2] - foot[:2]
    yaw = float(np.arctan2(along[1], along[0]) + np.pi / 2) if np.linalg.norm(along) > 1e-3 else 0.0
    yaw = float((yaw + np.pi / 2) % np.pi - np.pi / 2)
    return np.array([p[0], p[1], max(p[2] - GRASP_BELOW, 0.004)]), yaw


def expert_action(state_vec: np.ndarray, rng: np.random.Generator | None = None) -> MacroAction:
    s = decode_state(state_vec)
    v = s.vertices
    if s.stage == STAGE_KNOT1:
        goal = v[_MESH.keypoint_vertex[KEYPOINT_INDEX["left_ring_back_mid"]]]
        return MacroAction(Primitive.KNOT1, R=np.zeros(3), goal=goal)
    if s.stage == STAGE_KNOT2:
        goal = v[_MESH.keypoint_vertex[KEYPOINT_INDEX["right_ring_front_mid"]]]
        return MacroAction(Primitive.KNOT2, R=np.zeros(3), goal=goal)
    if s.stage != STAGE_ADJUST:
        raise ValueError(f"expert: no action in stage {s.stage} (the episode is over)")
    ok, _ = standing_pose(v, _MESH)
    reachable = False
    if ok:
        rings = ring_geometry(v, _MESH)
        kp = v[_MESH.keypoint_vertex]
        aim = {h: ring_aim_point(kp[list(RINGS[h])], rings[h])[0] for h in rings}
        reachable = all(np.all((p >= WORKSPACE_LOW) & (p <= WORKSPACE_HIGH)) for p in aim.values())
    if ok and reachable:
        return MacroAction(
            Primitive.END,
            R=aim["right"],
            L=aim["left"],
            n_R=-rings["right"]["normal"],
            n_L=-rings["left"]["normal"],
        )
    grasps = {h: handle_grasp(v, h) for h in ("left", "right")}
    free = {h: g for h, g in grasps.items() if g is not None}
    place = placement_side(top_mask(v))
    # A person whose dual lifts keep failing rearranges the bag with a single-handle lift in between.
    rearrange = s.grasps >= 2 and s.grasps % 2 == 0
    apart = len(free) == 2 and np.linalg.norm(free["left"][0][:2] - free["right"][0][:2]) >= P2_MIN_SEPARATION
    if apart and not rearrange:
        r, lft = sorted(free.values(), key=lambda g: -g[0][0])  # the right arm takes the handle on the right
        return MacroAction(Primitive.P2, R=r[0], theta_R=r[1], L=lft[0], theta_L=lft[1], place=place)
    if free:
        g = max(free.values(), key=lambda g: g[0][2])
        return MacroAction(Primitive.P1, R=g[0], theta_R=g[1], place=place)
    # Both handles buried: take the top of the pile to shake the bag open (the paper's "mess").
    top = v[np.argmax(v[:, 2])]
    return MacroAction(Primitive.P1, R=np.array([top[0], top[1], top[2] - GRASP_BELOW]), place=place)


def expert_action_from_state(state: np.ndarray) -> np.ndarray:
    """Flat action vector (see ``iim_lerobot.actions``) for one ``environment_state`` row."""
    v = encode(expert_action(state))
    for sl in (R, L, GOAL):  # a bag at the edge of the view is grasped at the edge of the workspace
        v[sl] = np.clip(v[sl], WORKSPACE_LOW, WORKSPACE_HIGH)
    return v
