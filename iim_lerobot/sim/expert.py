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
    PlaceSide,
    Primitive,
    R,
    encode,
)
from iim_lerobot.envs.state import STAGE_ADJUST, STAGE_KNOT1, STAGE_KNOT2, decode_state
from iim_lerobot.geometry.planes import ring_aim_point
from iim_lerobot.planning.insertion import insertion_direction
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
    # only points the arms may act on: a point clipped to the workspace edge grasps thin air
    lo, hi = WORKSPACE_LOW[:2] + 0.01, WORKSPACE_HIGH[:2] - 0.01
    inside = np.all((pts[:, :2] >= lo) & (pts[:, :2] <= hi), axis=1)
    free = ~covered(pts, vertices) & inside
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
    return np.array([p[0], p[1], grasp_height(vertices, handle, p, yaw)]), yaw


def grasp_height(vertices: np.ndarray, handle: str, p: np.ndarray, yaw: float) -> float:
    """Close ``GRASP_BELOW`` under the handle point, but keep the jaws' lower edge above any other film in
    their footprint: a handle lying on the body is taken alone, not with the body (the paper's too-deep
    failure, which lifts the bag by its side and tips the filler out)."""
    from iim_lerobot.sim.world import JAW_BELOW, JAW_HALF

    own = np.zeros(len(vertices), dtype=bool)
    own[_MESH.handle_vertices[handle]] = True
    rel = vertices - p
    u = np.array([np.cos(yaw), np.sin(yaw)])
    w = np.array([-u[1], u[0]])
    foot = (np.abs(rel[:, :2] @ u) <= JAW_HALF[0] + 0.01) & (np.abs(rel[:, :2] @ w) <= JAW_HALF[1] + 0.01)
    under = foot & ~own & (rel[:, 2] < -0.002)
    z = p[2] - GRASP_BELOW
    if under.any():
        z = max(z, float(vertices[under, 2].max()) + JAW_BELOW + 0.003)
    return float(max(min(z, p[2] + 0.003), 0.004))


def hooked_handle(vertices: np.ndarray, gripper: np.ndarray) -> str:
    """The handle whose sealed top is nearest the gripper: the one it holds after insert-and-lift."""
    dist = {h: float(np.linalg.norm(vertices[_MESH.apex[h]].mean(axis=0) - gripper)) for h in RINGS}
    return min(dist, key=dist.get)


def expert_action(state_vec: np.ndarray, rng: np.random.Generator | None = None) -> MacroAction:
    s = decode_state(state_vec)
    v = s.vertices
    if s.stage in (STAGE_KNOT1, STAGE_KNOT2):
        # the paper's left / right handle is the one each gripper holds, whatever the mesh calls it
        # The left gripper keeps its ring through both actions; after action 1 the right gripper holds the
        # left handle's rear layer, so its own ring is read off as the other one.
        left_ring = hooked_handle(v, s.gripper_left)
        if s.stage == STAGE_KNOT1:
            goal = v[_MESH.keypoint_vertex[KEYPOINT_INDEX[f"{left_ring}_ring_back_mid"]]]
            return MacroAction(Primitive.KNOT1, R=np.zeros(3), goal=goal)
        right_ring = "right" if left_ring == "left" else "left"
        goal = v[_MESH.keypoint_vertex[KEYPOINT_INDEX[f"{right_ring}_ring_front_mid"]]]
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
        # the right arm takes the ring on the table's right, so the arms never cross
        on_right, on_left = sorted(rings, key=lambda h: -aim[h][0])
    if ok and reachable:
        return MacroAction(
            Primitive.END,
            R=aim[on_right],
            L=aim[on_left],
            n_R=insertion_direction(rings[on_right]["normal"]),
            n_L=insertion_direction(rings[on_left]["normal"]),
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
    # Both handles buried or out of reach: take the highest film in reach (a handle if any) to shake the
    # bag open (the paper's "mess"), and carry it to the nearer placing position, back into the view.
    lo, hi = WORKSPACE_LOW[:2] + 0.01, WORKSPACE_HIGH[:2] - 0.01
    reach = np.flatnonzero(np.all((v[:, :2] >= lo) & (v[:, :2] <= hi), axis=1))
    if len(reach) == 0:
        reach = np.arange(len(v))
    all_handles = np.concatenate([_MESH.handle_vertices[h] for h in RINGS])
    handles = np.intersect1d(reach, all_handles)
    if len(handles):
        top = v[handles[np.argmax(v[handles, 2])]]
    else:  # handles out of reach: the film in reach nearest them, so the mouth stays up and the filler in
        gap = np.linalg.norm(v[reach, None, :2] - v[None, all_handles, :2], axis=2).min(axis=1)
        top = v[reach[np.argmin(gap)]]
    towards = PlaceSide.LEFT if top[0] > 0 else PlaceSide.RIGHT
    grasp = np.array([top[0], top[1], max(top[2] - GRASP_BELOW, 0.004)])
    return MacroAction(Primitive.P1, R=grasp, place=towards)


def expert_action_from_state(state: np.ndarray) -> np.ndarray:
    """Flat action vector (see ``iim_lerobot.actions``) for one ``environment_state`` row."""
    v = encode(expert_action(state))
    for sl in (R, L, GOAL):  # a bag at the edge of the view is grasped at the edge of the workspace
        v[sl] = np.clip(v[sl], WORKSPACE_LOW, WORKSPACE_HIGH)
    return v
