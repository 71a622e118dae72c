"""The scripted demonstrator: it reads the ground truth and does what the paper's human did. It always
grasps a handle (the uncovered handle point highest above the table), uses p1 for ordinary steps and p2
when both handles lie free and apart (with a single-handle lift in between when dual lifts keep failing),
and picks the place side with the placement rule. It declares the end as soon as the bag stands upright
with both handle loops open (``standing_pose``, or the same with a loop that has flopped lower but is still
clear of the table) and a finger can reach each loop: it aims at the deepest point of each opening inside
the workspace and inserts as level as the loop allows along a path that no other film crosses. A bag that
stands where the arms cannot enter its loops is carried back towards the middle, to the nearer placing
point, by both handles when both lie free. It gives the knot goals on the handle layers the knot needs.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from iim_lerobot.geometry.planes import ring_aim_point
from iim_lerobot.kinematics.frames import KNOT_MIN_TCP_DISTANCE
from iim_lerobot.kinematics.gripper import FINGER_RADIUS, TABLE_CLEARANCE, gripper_lowest_z
from iim_lerobot.planning.insertion import insertion_direction, turned
from iim_lerobot.planning.placement import placement_side
from iim_lerobot.sim.bag import build_bag_mesh, layer_surface, layer_triangles
from iim_lerobot.sim.rings import (
    INSERT_MIN_CLEARANCE,
    ring_geometry,
    segment_film_hit,
    standing_pose,
)
from iim_lerobot.sim.state import decode_world_state
from iim_lerobot.sim.variants import BagParams
from iim_lerobot.task import cameras as rig
from iim_lerobot.task.actions import (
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
from iim_lerobot.task.primitives import (
    GRASP_BELOW,
    INSERT_APPROACH,
    INSERT_DEPTH,
    KNOT_APPROACH,
    KNOT_BACK_OFF,
    KNOT_DRAW,
    KNOT_GRASP_OFFSETS,
    PLACE_POINTS,
)
from iim_lerobot.task.skeleton import KEYPOINT_INDEX, RINGS
from iim_lerobot.task.state import STAGE_ADJUST, STAGE_KNOT1, STAGE_KNOT2

_MESH = build_bag_mesh(BagParams())  # topology only: identical for every bag size
P2_MIN_SEPARATION = 0.12
LOW_RING_MIN_Z = 0.04  # a loop that flopped lower than standing_pose's 0.10 m is still entered from the side
WORKSPACE_MARGIN = 0.002
MIN_PATH_COS = 0.4  # the finger crosses the loop's plane no flatter than this (cosine to its normal)
LEVEL_MIN_COS = 0.4  # a loop is entered level when the level direction meets its normal at least this well


def upright_open(vertices: np.ndarray) -> bool:
    """``standing_pose`` with loops allowed down to ``LOW_RING_MIN_Z``: the bottom seam on the table, the
    mouth above it, both loops open and apart. A handle that has flopped over on a standing bag is still
    entered from the side (insert-and-lift decides by executing it)."""
    return standing_pose(vertices, _MESH, min_ring_z=LOW_RING_MIN_Z)[0]


def aim_in_reach(ring: np.ndarray, plane: dict) -> tuple[np.ndarray, float]:
    """The deepest point of the ring opening (``ring_aim_point``), or, when that lies outside the workspace,
    the deepest point of the opening inside it; and its clearance (-inf when no point of the opening is in
    reach)."""
    best, deepest = ring_aim_point(ring, plane)
    lo_ws, hi_ws = WORKSPACE_LOW + WORKSPACE_MARGIN, WORKSPACE_HIGH - WORKSPACE_MARGIN
    if np.all((best >= lo_ws) & (best <= hi_ws)):
        return best, deepest
    return ring_aim_point(ring, plane, bounds=(lo_ws, hi_ws))


def film_crosses(vertices: np.ndarray, a: np.ndarray, b: np.ndarray, exclude: np.ndarray) -> bool:
    """True when the segment a->b pierces a film triangle with no vertex in ``exclude``."""
    return segment_film_hit(vertices, _MESH.triangles, a, b, exclude) is not None


def insertion_path(
    vertices: np.ndarray, handle: str, aim: np.ndarray, normal: np.ndarray
) -> np.ndarray | None:
    """The direction a careful person pushes a finger through the loop at ``aim``: as level as the loop
    allows (a steep finger dives through the mouth onto the filler and the lift leaves it behind), else the
    paper's insertion direction; turned or pitched in steps when other film (the other handle, the body)
    lies across the approach or the approach would run into the table. None when no such path exists."""
    inward = -np.asarray(normal, float)
    base = insertion_direction(normal)
    level = np.array([inward[0], inward[1], 0.0])
    if np.linalg.norm(level) >= LEVEL_MIN_COS:
        base = level / np.linalg.norm(level)
    steps = [(yaw, tilt) for yaw in (0.0, 0.3, -0.3, 0.6, -0.6) for tilt in (0.0, 0.35, -0.35, 0.7, -0.7)]
    turns = [turned(base, yaw, tilt) for yaw, tilt in steps]
    candidates = [base, *sorted([*turns, inward], key=lambda n: -float(n @ base))]
    own = _MESH.handle_vertices[handle]
    for n in candidates:
        if abs(float(n @ normal)) < MIN_PATH_COS:
            continue
        start, end = aim - INSERT_APPROACH * n, aim + INSERT_DEPTH * n
        if min(gripper_lowest_z(start, n), gripper_lowest_z(end, n)) < TABLE_CLEARANCE + 0.003:
            continue
        if not film_crosses(vertices, start, aim - FINGER_RADIUS * n, own):
            return n
    return None


def end_action(vertices: np.ndarray, require_standing: bool = True) -> tuple[MacroAction | None, bool]:
    """Insert-and-lift when the bag stands with both loops open (``standing_pose`` or ``upright_open``) and
    both can be entered from within the workspace; and whether the bag stands. ``require_standing=False``
    plans the same insertion in any pose (the benchmark's DI rate with the expert's insertion)."""
    ok, _ = standing_pose(vertices, _MESH)
    stands = ok or upright_open(vertices)
    if require_standing and not stands:
        return None, False
    rings = ring_geometry(vertices, _MESH)
    kp = vertices[_MESH.keypoint_vertex]
    aim = {}
    for h, r in rings.items():
        aim[h], clearance = aim_in_reach(kp[list(RINGS[h])], r)
        if clearance < INSERT_MIN_CLEARANCE:  # the finger does not fit: keep adjusting
            return None, stands
    # the right arm takes the ring on the table's right, so the arms never cross
    on_right, on_left = sorted(rings, key=lambda h: -aim[h][0])
    n_R = insertion_path(vertices, on_right, aim[on_right], rings[on_right]["normal"])
    n_L = insertion_path(vertices, on_left, aim[on_left], rings[on_left]["normal"])
    if n_R is None or n_L is None:
        return None, stands
    return MacroAction(Primitive.END, R=aim[on_right], L=aim[on_left], n_R=n_R, n_L=n_L), stands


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
    # the sealed top is where a person takes a handle; else the highest free point of the strip. A point
    # whose grasp would close on no film (a strip hanging steeply past the jaws) is passed over.
    foot = vertices[_MESH.keypoint_vertex[KEYPOINT_INDEX[f"{handle}_ring_front_foot"]]]
    along = vertices[_MESH.apex[handle]].mean(axis=0)[:2] - foot[:2]
    yaw = float(np.arctan2(along[1], along[0]) + np.pi / 2) if np.linalg.norm(along) > 1e-3 else 0.0
    yaw = float((yaw + np.pi / 2) % np.pi - np.pi / 2)
    for pick in (apex, free & ~apex):
        for best in idx[pick][np.argsort(-pts[pick, 2])]:
            p = vertices[best]
            grasp = np.array([p[0], p[1], grasp_height(vertices, handle, p, yaw)])
            if captures(vertices, grasp, yaw):
                return grasp, yaw
    return None


def captures(vertices: np.ndarray, grasp: np.ndarray, yaw: float) -> bool:
    """Whether a top-down grasp at ``grasp`` with ``yaw`` closes on any film (the world's capture rule)."""
    from iim_lerobot.sim.primitives import jaw_capture

    return len(jaw_capture(vertices, _MESH.triangles, grasp, yaw)) > 0


def grasp_height(vertices: np.ndarray, handle: str, p: np.ndarray, yaw: float) -> float:
    """Close ``GRASP_BELOW`` under the handle point, but keep the jaws' lower edge above any other film in
    their footprint: a handle lying on the body is taken alone, not with the body (the paper's too-deep
    failure, which lifts the bag by its side and tips the filler out)."""
    from iim_lerobot.sim.primitives import JAW_BELOW, JAW_HALF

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


KNOT_GOAL_CLEARANCE = KNOT_MIN_TCP_DISTANCE + 0.01  # m the knot motions keep from the waiting gripper


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of point(s) p (N, 3) from the segment a->b (a, b (N, 3) or (3,))."""
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(a + t[..., None] * ab - p, axis=-1)


def _approach_clearance(goals: np.ndarray, waiting: np.ndarray) -> np.ndarray:
    """Distance (m) of the ``waiting`` gripper from a knot approach to each goal (N, 3): the closing gripper
    comes ``KNOT_APPROACH`` along +y to the goal (the robot's ``pre_goal`` -> ``goal``)."""
    return _segment_distance(
        np.asarray(waiting, float), goals - KNOT_APPROACH * np.array([0.0, 1.0, 0.0]), goals
    )


def knot1_clearance(goals: np.ndarray, gripper_left: np.ndarray) -> np.ndarray:
    """How close (m) knot action 1 at each goal (N, 3) brings the two grippers: the right gripper's approach
    (``KNOT_APPROACH`` along +y), its close and draw (``KNOT_DRAW``) against the waiting left gripper, then
    the left gripper's back-off (``KNOT_BACK_OFF``) against the drawn right one."""
    g = np.atleast_2d(np.asarray(goals, float))
    gl = np.asarray(gripper_left, float)
    approach = _approach_clearance(g, gl)
    draw = _segment_distance(gl, g, g + KNOT_DRAW)
    back_off = _segment_distance(g + KNOT_DRAW, gl, gl + KNOT_BACK_OFF)
    return np.minimum(np.minimum(approach, draw), back_off)


def knot1_goal(vertices: np.ndarray, left_ring: str, gripper_left: np.ndarray) -> np.ndarray:
    """Knot action 1's goal: the point of the left handle's rear layer (its film, ``layer_surface``) nearest
    to the standard grasp point ``gripper_left + KNOT_GRASP_OFFSETS[:3]`` among those whose approach, close
    and draw keep the robot's knot limit (``KNOT_GOAL_CLEARANCE``).
    Why not the layer's back-mid keypoint: any point of the layer does for the knot, and that keypoint moves
    4.6 cm (rms) along the layer from one hang to the next, a target a wrist image cannot predict. Grasping
    the layer where it usually hangs moves the goal only as far as the layer itself hangs elsewhere (2.9 cm
    rms), which is what a wrist view can show."""
    surface = layer_surface(vertices, layer_triangles(_MESH, _MESH.handle_back[left_ring]))
    standard = np.asarray(gripper_left, float) + KNOT_GRASP_OFFSETS[:3]
    return _nearest_allowed(surface, knot1_clearance(surface, gripper_left) >= KNOT_GOAL_CLEARANCE, standard)


def _nearest_allowed(layer: np.ndarray, allowed: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The ``allowed`` point of ``layer`` (N, 3) nearest to ``target``; the nearest of all when none is."""
    cand = layer[allowed] if allowed.any() else layer
    return cand[np.argmin(np.linalg.norm(cand - target, axis=1))]


def knot2_clearance(goals: np.ndarray, gripper_right: np.ndarray) -> np.ndarray:
    """How close (m) knot action 2 at each goal (N, 3) brings the two grippers: the left gripper's approach
    (``KNOT_APPROACH`` along +y) to the goal against the right gripper, which holds still until the pull
    parts them."""
    return _approach_clearance(np.atleast_2d(np.asarray(goals, float)), gripper_right)


def knot2_goal(vertices: np.ndarray, right_ring: str, gripper_right: np.ndarray) -> np.ndarray:
    """Knot action 2's goal: the point of the right handle's front layer (its film) inside the workspace
    nearest to the standard grasp point ``gripper_right + KNOT_GRASP_OFFSETS[3:]`` among those whose
    approach keeps the robot's knot limit (``KNOT_GOAL_CLEARANCE``; see ``knot1_goal``).
    The limit matters here: the standard point lies 3.3 cm from the right TCP, and the film nearest it
    often closer, which ``dual_kinova`` refuses (``KNOT_MIN_TCP_DISTANCE``, 3 cm)."""
    surface = layer_surface(vertices, layer_triangles(_MESH, _MESH.handle_front[right_ring]))
    standard = np.asarray(gripper_right, float) + KNOT_GRASP_OFFSETS[3:]
    inside = np.all((surface >= WORKSPACE_LOW) & (surface <= WORKSPACE_HIGH), axis=1)
    allowed = inside & (knot2_clearance(surface, gripper_right) >= KNOT_GOAL_CLEARANCE)
    return _nearest_allowed(surface, allowed if allowed.any() else inside, standard)


def carry_back(vertices: np.ndarray) -> MacroAction | None:
    """A standing bag whose loops cannot be entered where it stands, carried back towards the middle by both
    handles: a dual lift from standing leaves the table straight up and sets it down at the nearer placing
    point. None unless both handles are free and apart. Also the robot's fallback when the arms cannot
    reach the insertion (``iim_expert``)."""
    free = [g for h in ("left", "right") if (g := handle_grasp(vertices, h)) is not None]
    if len(free) < 2:
        return None
    r, lft = sorted(free, key=lambda g: -g[0][0])  # the right arm takes the handle on the right
    if np.linalg.norm(r[0][:2] - lft[0][:2]) < P2_MIN_SEPARATION:
        return None
    mid = (r[0][:2] + lft[0][:2]) / 2
    back = min((PlaceSide.LEFT, PlaceSide.RIGHT), key=lambda p: np.linalg.norm(PLACE_POINTS[int(p)] - mid))
    return MacroAction(Primitive.P2, R=r[0], theta_R=r[1], L=lft[0], theta_L=lft[1], place=back)


def expert_action(state_vec: np.ndarray, rng: np.random.Generator | None = None) -> MacroAction:
    s = decode_world_state(state_vec)
    v = s.vertices
    if s.stage in (STAGE_KNOT1, STAGE_KNOT2):
        # The paper's left / right handle is the one each gripper holds, whatever the mesh calls it: the state
        # says which ring each finger entered. Guessing it from the sealed tops' distances (the fallback for a
        # state without it) misreads action-2 states where both tops hang about as far from each gripper.
        left_ring = s.hooked.get("left") or hooked_handle(v, s.gripper_left)
        if s.stage == STAGE_KNOT1:
            return MacroAction(Primitive.KNOT1, R=np.zeros(3), goal=knot1_goal(v, left_ring, s.gripper_left))
        right_ring = s.hooked.get("right") or ("right" if left_ring == "left" else "left")
        return MacroAction(Primitive.KNOT2, R=np.zeros(3), goal=knot2_goal(v, right_ring, s.gripper_right))
    if s.stage != STAGE_ADJUST:
        raise ValueError(f"expert: no action in stage {s.stage} (the episode is over)")
    end, stands = end_action(v)
    if end is not None:
        return end
    grasps = {h: handle_grasp(v, h) for h in ("left", "right")}
    free = {h: g for h, g in grasps.items() if g is not None}
    place = placement_side(top_mask(v))
    if stands and (back := carry_back(v)) is not None:
        return back
    # A person whose dual lifts keep failing rearranges the bag with a single-handle lift in between.
    rearrange = s.grasps >= 2 and s.grasps % 2 == 0
    apart = len(free) == 2 and np.linalg.norm(free["left"][0][:2] - free["right"][0][:2]) >= P2_MIN_SEPARATION
    if apart and not rearrange:
        r, lft = sorted(free.values(), key=lambda g: -g[0][0])  # the right arm takes the handle on the right
        return MacroAction(Primitive.P2, R=r[0], theta_R=r[1], L=lft[0], theta_L=lft[1], place=place)
    if free:
        g = max(free.values(), key=lambda g: g[0][2])
        return MacroAction(Primitive.P1, R=g[0], theta_R=g[1], place=place)
    return reach_back(v)


def reach_back(v: np.ndarray) -> MacroAction:
    """Both handles buried or out of reach: take the highest handle film in reach (else the film in reach
    nearest the handles, so the mouth stays up and the filler in) to shake the bag open (the paper's "mess"),
    and carry it to the placing position on the other side, back into the view and the arms' reach. Only a
    grasp that closes on film counts: a bag lying mostly beyond the workspace is taken by the part in
    reach, not by a point clipped to the workspace edge above empty table."""
    lo, hi = WORKSPACE_LOW[:2] + 0.01, WORKSPACE_HIGH[:2] - 0.01
    reach = np.flatnonzero(np.all((v[:, :2] >= lo) & (v[:, :2] <= hi), axis=1))
    all_handles = np.concatenate([_MESH.handle_vertices[h] for h in RINGS])
    handles = np.intersect1d(reach, all_handles)
    if len(handles):
        order = handles[np.argsort(-v[handles, 2])]
    elif len(reach):
        gap = np.linalg.norm(v[reach, None, :2] - v[None, all_handles, :2], axis=2).min(axis=1)
        order = reach[np.argsort(gap)]
    else:  # nothing in reach: the film nearest the workspace, which the robot cannot take either
        order = np.argsort(np.linalg.norm(v[:, :2] - np.clip(v[:, :2], lo, hi), axis=1))[:1]
    grasps = [np.array([t[0], t[1], max(t[2] - GRASP_BELOW, 0.004)]) for t in v[order]]
    grasp = next((g for g in grasps if captures(v, g, 0.0)), grasps[0])
    towards = PlaceSide.LEFT if grasp[0] > 0 else PlaceSide.RIGHT
    return MacroAction(Primitive.P1, R=grasp, place=towards)


def expert_action_from_state(state: np.ndarray) -> np.ndarray:
    """Flat action vector (see ``iim_lerobot.task.actions``) for one ``environment_state`` row."""
    v = encode(expert_action(state))
    for sl in (R, L, GOAL):  # a bag at the edge of the view is grasped at the edge of the workspace
        v[sl] = np.clip(v[sl], WORKSPACE_LOW, WORKSPACE_HIGH)
    return v


def expert_adjust(
    world, max_grasps: int, on_step: Callable[[int], None] | None = None
) -> tuple[int, MacroAction | None]:
    """The expert's adjusting loop on a ``BagWorld`` outside any env (the knot task's in-air reset, the
    PBPose generator): pick-and-place until the expert declares the end, at most ``max_grasps`` of them.
    ``on_step(k)`` runs after the k-th pick-and-place (the generator shows every state the bag passes
    through). Returns the pick-and-places executed and the end action, which is None when the expert had
    not declared the end after ``max_grasps`` or the world became unhealthy."""
    from iim_lerobot.sim.state import world_state
    from iim_lerobot.task.actions import decode
    from iim_lerobot.task.state import encode_state

    for k in range(max_grasps + 1):
        if not world.health.ok:
            return k, None
        a = decode(expert_action_from_state(encode_state(world_state(world, grasps=k))))
        if a.kind is Primitive.END:
            return k, a
        if k == max_grasps:
            break
        world.pick_and_place(a.grasps(), int(a.place))
        if on_step is not None and world.health.ok:
            on_step(k + 1)
    return max_grasps, None
