"""The physics of the bag world's primitives, as a mixin of ``BagWorld``: the gripper motions, the top-down
grasp's capture rule and the hold constraints, pick-and-place (p1, p2), insert-and-lift and the knot proxy.
What is simulated and what is a rule is stated in ``iim_lerobot.sim.world``. The methods use the world's
model, data, mesh, ids and state read-outs (``BagWorld``)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from iim_lerobot.geometry.rotations import quat_from_minus_z, quat_matrix, slerp  # noqa: E402
from iim_lerobot.kinematics.gripper import FINGER_RADIUS, TABLE_CLEARANCE, gripper_lowest_z  # noqa: E402
from iim_lerobot.sim.bag import BagMesh, layer_surface, layer_triangles  # noqa: E402
from iim_lerobot.sim.rings import INSERT_MIN_CLEARANCE, aimed_ring, kp_vertices, segment_film_hit  # noqa: E402
from iim_lerobot.sim.scene import FILM_RADIUS, POOL  # noqa: E402
from iim_lerobot.task.primitives import (  # noqa: E402
    ARMS,
    HOME,
    INSERT_APPROACH,
    INSERT_DEPTH,
    INSERT_LIFT_HEIGHT,
    KNOT_BACK_OFF,
    KNOT_DRAW,
    KNOT_OUTWARDS,
    KNOT_PULL,
    LIFT_HEIGHT,
    PLACE_POINTS,
    RELEASE_HEIGHT,
    SET_DOWN_SPEED,
    knot_tcp,
)
from iim_lerobot.task.skeleton import RINGS  # noqa: E402

JAW_HALF = np.array([0.04, 0.011])  # closing axis, pad width (m)
JAW_BELOW, JAW_ABOVE = 0.005, 0.035
FILLER_RESTS = 0.004  # m: p2's set-down takes a filler whose lowest point is this low as resting on the table
KNOT_TOLERANCE = 0.025  # m
# After the pull the bag must still hang: its lowest film above this (film resting on the table sits at
# its 3 mm radius; a long bag hanging from the knot height just clears the table, so 2 cm would fail held
# bags)
KNOT_HELD_MIN_Z = 0.008


def jaw_capture(vertices: np.ndarray, triangles: np.ndarray, point: np.ndarray, yaw: float) -> np.ndarray:
    """The top-down grasp's capture rule: the vertices of every film triangle that has a sample point (its
    corners, edge midpoints and centroid) inside the closed jaw box at ``point`` with ``yaw`` (``JAW_HALF``
    across and along, ``JAW_BELOW`` under the fingertips to ``JAW_ABOVE`` over them). The world holds what
    it returns; the expert asks it before choosing a grasp, so it never closes on thin air."""
    v, tri = np.asarray(vertices), np.asarray(triangles)
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    samples = np.stack([a, b, c, (a + b) / 2, (b + c) / 2, (c + a) / 2, (a + b + c) / 3], axis=1)
    rel = samples - np.asarray(point, float)
    u = np.array([np.cos(yaw), np.sin(yaw)])
    w = np.array([-u[1], u[0]])
    along, across = rel[..., :2] @ u, rel[..., :2] @ w
    inside = (
        (np.abs(along) <= JAW_HALF[0])
        & (np.abs(across) <= JAW_HALF[1])
        & (rel[..., 2] >= -JAW_BELOW)
        & (rel[..., 2] <= JAW_ABOVE)
    )
    return np.unique(tri[inside.any(axis=1)])


def held_class(mesh: BagMesh, held: np.ndarray) -> str:
    """What a grasp holding the vertices ``held`` holds, one of ``HELD_CLASSES``: ``nothing``; ``bottom``,
    the bottom seal among them (the bag goes up upside down and the filler falls out of the open mouth);
    ``handle``, handle film only (what the expert takes); else ``body``."""
    if not len(held):
        return "nothing"
    if np.isin(held, mesh.bottom).any():
        return "bottom"
    handles = np.concatenate([mesh.handle_vertices["left"], mesh.handle_vertices["right"]])
    return "handle" if np.isin(held, handles).all() else "body"


def knot_layer_vertices(mesh: BagMesh, handle: str, layer: str) -> np.ndarray:
    """The vertex indices of ``handle``'s ``layer`` ("back" or "front")."""
    return (mesh.handle_back if layer == "back" else mesh.handle_front)[handle]


def knot_layer_film(mesh: BagMesh, vertices: np.ndarray, handle: str, layer: str) -> np.ndarray:
    """Points spread over the film of ``handle``'s ``layer`` ("back" or "front") at ``vertices``
    (``layer_surface``): what a gripper closing there holds, not only the layer's 9 vertices 4 cm apart."""
    return layer_surface(vertices, layer_triangles(mesh, knot_layer_vertices(mesh, handle, layer)))


def knot_goal_check(
    mesh: BagMesh, vertices: np.ndarray, hooked: dict[str, str | None], action: int, goal: np.ndarray
) -> tuple[bool, float, float]:
    """Whether knot action ``action`` (1 or 2) closing at ``goal`` holds the layer it needs, in the state
    ``vertices`` (V, 3) with the rings ``hooked`` by each finger: (ok, distance to the wanted layer's film,
    distance to the other layer's film). Action 1 wants the back layer of the handle the left finger is in,
    action 2 the front layer of the right finger's; ok when the wanted film is within KNOT_TOLERANCE and
    nearer than the other layer's. A function of the state alone, so a goal can be judged offline on a
    recorded ``environment_state`` (``iim-benchmark knot-view``) exactly as the world judges it."""
    if action not in (1, 2):
        raise ValueError(f"knot_goal_check: action must be 1 or 2, got {action}")
    goal = np.asarray(goal, float)
    holder, want, other = ("left", "back", "front") if action == 1 else ("right", "front", "back")
    # "the left handle" is the one the left gripper hooked (the handles' own names do not matter here)
    handle = hooked.get(holder) or holder

    d_want = float(np.linalg.norm(knot_layer_film(mesh, vertices, handle, want) - goal, axis=1).min())
    d_other = float(np.linalg.norm(knot_layer_film(mesh, vertices, handle, other) - goal, axis=1).min())
    return bool(d_want <= KNOT_TOLERANCE and d_want <= d_other), d_want, d_other


class WorldPrimitives:
    """The primitives of ``BagWorld`` (which inherits them): they move the mocap grippers, tie film to them
    and step the world's physics."""

    # ----------------------------------------------------------------- gripper motion
    def _move(
        self, targets: dict[str, np.ndarray], speed: float, min_time: float = 0.15, during=None
    ) -> None:
        """Move the grippers to ``targets`` on a smooth-step profile; ``during(s)``, when given, is called
        with the progress s in [0, 1] before every physics step."""
        d = self.data
        start = {a: d.mocap_pos[self.mocap[a]].copy() for a in targets}
        dist = max(np.linalg.norm(targets[a] - start[a]) for a in targets)
        T = max(min_time, dist / speed)
        t0 = d.time

        def ctrl(t):
            s = np.clip((t - t0) / T, 0, 1)
            s = s * s * (3 - 2 * s)
            for a in targets:
                d.mocap_pos[self.mocap[a]] = start[a] + (targets[a] - start[a]) * s
            if during is not None:
                during(s)

        self.step_time(T, ctrl)

    def _hang_on_fingers(self, hang: dict[str, tuple[float, np.ndarray]], turn: dict | None = None):
        """A ``_move`` callback for the hooked loops of insert-and-lift. ``hang[arm]`` is (distance from the
        finger tip to where the path crossed the ring, the held vertices' offsets from the loop's sealed
        top). Without ``turn`` the held film slides over the move from where it was taken to hang on the
        finger there (the sealed top resting on the finger's upper side); with ``turn`` (arm -> quaternion)
        the gripper turns to that orientation over the move and the loop stays hung on the same point of
        the finger."""
        m, d = self.model, self.data
        q0, q1, o0 = {}, {}, {}
        for arm in hang:
            q0[arm] = d.mocap_quat[self.mocap[arm]].copy()
            q1[arm] = np.asarray(turn[arm], float) if turn is not None else q0[arm]
            e0, k = self.eq0[arm], len(self.held[arm])
            o0[arm] = m.eq_data[e0 : e0 + k, 0:3] @ quat_matrix(q0[arm]).T  # world offsets from the gripper
        up = np.array([0.0, 0.0, FINGER_RADIUS + FILM_RADIUS])

        def during(s: float) -> None:
            for arm, (tip_to_ring, rel) in hang.items():
                q = slerp(q0[arm], q1[arm], s)
                Rg = quat_matrix(q)
                rest = Rg @ np.array([0.0, 0.0, tip_to_ring]) + up + rel
                off = o0[arm] + s * (rest - o0[arm]) if turn is None else rest
                d.mocap_quat[self.mocap[arm]] = q
                e0 = self.eq0[arm]
                m.eq_data[e0 : e0 + len(rel), 0:3] = off @ Rg

        return during

    def _wait_still(self, max_time: float, speed: float = 0.05) -> None:
        t0 = self.data.time
        while self.data.time - t0 < max_time and not self.health.unstable:
            self.step_time(0.05)
            if np.abs(self.data.qvel[self.filler_dadr : self.filler_dadr + 3]).max() < speed:
                break

    def _lower_until_filler_rests(self, arms: tuple[str, ...], speed: float, z_min: float) -> None:
        d, dt = self.data, 0.02
        while not self.health.unstable:
            if self.filler_bottom_z() < FILLER_RESTS:
                return
            z = d.mocap_pos[self.mocap[arms[0]]][2]
            if z <= z_min:
                return
            for a in arms:
                d.mocap_pos[self.mocap[a]][2] = max(z_min, z - speed * dt)
            self.step_time(dt)

    # ----------------------------------------------------------------- grasping (capture rule)
    def jaw_capture(self, point: np.ndarray, yaw: float) -> np.ndarray:
        """Vertices of every film triangle with a sample point inside the closed jaw box (``jaw_capture``)."""
        return jaw_capture(self.vertices, self.mesh.triangles, point, yaw)

    def _hold(self, arm: str, verts: np.ndarray) -> None:
        m, d = self.model, self.data
        verts = np.asarray(verts, dtype=int)
        if len(verts) > POOL:  # keep those nearest the fingertips: the jaw squeezes them first
            gp = d.mocap_pos[self.mocap[arm]]
            verts = verts[np.argsort(np.linalg.norm(self.vertices[verts] - gp, axis=1))[:POOL]]
        q = d.mocap_quat[self.mocap[arm]]
        Rg = np.zeros(9)
        mujoco.mju_quat2Mat(Rg, q)
        Rg = Rg.reshape(3, 3)
        gp = d.mocap_pos[self.mocap[arm]]
        vp = self.vertices
        for k in range(POOL):
            e = self.eq0[arm] + k
            if k < len(verts):
                m.eq_obj2id[e] = self.vert_body[verts[k]]
                m.eq_data[e, 0:3] = Rg.T @ (vp[verts[k]] - gp)  # anchor in the gripper frame
                m.eq_data[e, 3:6] = 0.0  # at the vertex itself
                d.eq_active[e] = 1
            else:
                d.eq_active[e] = 0
        self.held[arm] = verts

    def _release(self, arm: str) -> None:
        e0 = self.eq0[arm]
        self.data.eq_active[e0 : e0 + POOL] = 0
        self.held[arm] = np.zeros(0, dtype=int)

    def _park(self, arms=ARMS) -> None:
        for a in arms:
            self._release(a)
            self.model.geom_contype[self.finger[a]] = self.model.geom_conaffinity[self.finger[a]] = 0
            self.data.mocap_pos[self.mocap[a]] = HOME[a]
            self.data.mocap_quat[self.mocap[a]] = (1, 0, 0, 0)

    def pick_and_place(self, grasps: dict[str, tuple[np.ndarray, float]], place: int) -> dict:
        """p1 (one entry, ``right``) or p2 (``right`` and ``left``): top-down grasp at each (point, yaw),
        lift to 0.55 m, go to the left / stay / right place point, lower to the release height, open."""
        d = self.data
        held = {}
        for arm, (pt, yaw) in grasps.items():
            pt = np.asarray(pt, dtype=float)
            d.mocap_pos[self.mocap[arm]] = pt
            d.mocap_quat[self.mocap[arm]] = Rotation.from_euler("z", yaw).as_quat(scalar_first=True)
            verts = self.jaw_capture(pt, yaw)
            held[arm] = verts
            self._hold(arm, verts)
        mujoco.mj_forward(self.model, d)
        up = {a: np.array([*d.mocap_pos[self.mocap[a]][:2], LIFT_HEIGHT]) for a in grasps}
        self._move(up, speed=1.0)
        if self.vertices[:, 2].min() > 0.03 and self.filler_bottom_z() < 0.01:
            # the whole bag is in the air but the filler stayed on the table: it is no longer in the bag
            self.health.filler_out = True
            self.health.notes.append("filler left the bag (it stayed on the table when the bag was lifted)")
        # p1 carries its gripper to the place point, p2 the midpoint of its two grippers (their spacing kept)
        mid = np.mean([up[a][:2] for a in grasps], axis=0)
        shift = np.zeros(3)
        if place != 0:
            shift[:2] = PLACE_POINTS[place] - mid
        self._move({a: up[a] + shift for a in grasps}, speed=0.8)
        if len(grasps) == 2:
            # p2 sets the bag down the way a person does: let it stop swinging, lower it slowly until the
            # filler rests on the table (on the robot: the wrist force drops), then open.
            self._wait_still(max_time=1.0)
            self._lower_until_filler_rests(tuple(grasps), speed=SET_DOWN_SPEED, z_min=self.p2_floor)
            self.step_time(0.15)
        else:
            self.step_time(0.2)
            self._move({a: np.array([*(up[a] + shift)[:2], RELEASE_HEIGHT]) for a in grasps}, speed=0.6)
        # where the bag was when the jaws opened: a bag let go in the air falls the rest of the way
        released = {
            "gripper_z": float(np.mean([d.mocap_pos[self.mocap[a]][2] for a in grasps])),
            "filler_bottom_z": self.filler_bottom_z(),
            "film_min_z": float(self.vertices[:, 2].min()),
        }
        self._park(tuple(grasps))
        settle = self.settle(max_time=2.0)
        handle = set(np.concatenate([self.mesh.handle_vertices["left"], self.mesh.handle_vertices["right"]]))
        return {
            "held_vertices": {a: int(len(v)) for a, v in held.items()},
            "missed": {a: bool(len(v) == 0) for a, v in held.items()},
            "held_handle": {a: bool(len(set(v) & handle) > 0) for a, v in held.items()},
            "held_body": {a: bool(len(set(v) - handle) > 2) for a, v in held.items()},
            "held": {a: held_class(self.mesh, v) for a, v in held.items()},
            "settle_time": settle,
            "released": released,
        }

    # ----------------------------------------------------------------- insert and lift (physical)
    def insert_and_lift(
        self, rings: dict[str, tuple[np.ndarray, np.ndarray]], lift_height: float = INSERT_LIFT_HEIGHT
    ) -> dict:
        """Each arm maps to (ring centre c, insertion direction n). The closed gripper starts 0.1 m before c
        (at c - 0.1 n) and travels along n to c + INSERT_DEPTH n. It is on the ring when its path crosses the
        plane of the six simulated ring points inside the ring polygon (``INSERT_MIN_CLEARANCE`` from its
        rim: the opening admits the finger) and no other film lies across the path (a ring flattened
        under the body, or a path that misses it, fails here); the ring's top film is then tied to the
        finger, and slides onto it during the first 5 cm of the lift (the loop hangs on the finger where
        the path crossed it, at any height of the loop the finger entered); on the way up the finger
        turns level, pointing outwards (the knot pose, see ``KNOT_POINT``). Both grippers then go 0.25 m
        apart and lift to ``lift_height`` in simulation, and the result is read off: success when the whole
        bag and its filler hang clear of the table on both grippers. The default is ``INSERT_LIFT_HEIGHT``
        (the paper's 0.5 m, see there)."""
        from iim_lerobot.geometry.planes import fit_ring_plane, point_in_polygon

        d = self.data
        info: dict = {"success": False, "reason": ""}
        kp = self.keypoints_3d()
        hooked: dict[str, str] = {}
        hang: dict[str, tuple[float, np.ndarray]] = {}
        level: dict[str, np.ndarray] = {}
        for arm, (c, n) in rings.items():
            n = np.asarray(n, float) / np.linalg.norm(n)
            c = np.asarray(c, float)
            start, end = c - INSERT_APPROACH * n, c + INSERT_DEPTH * n
            for name, p in (("start", start), ("end", end)):
                low = gripper_lowest_z(p, n)  # the finger or the body behind it, whichever is lower
                if low < TABLE_CLEARANCE:
                    info["reason"] = (
                        f"{arm} gripper body meets the table at the insertion {name} (TCP z={p[2]:.3f} m, "
                        f"gripper down to z={low:.3f} m)"
                    )
                    return info
            # Each gripper hooks the ring it is aimed at, whichever handle that is (a bag standing turned
            # round presents its "left" handle to the right arm).
            handle = aimed_ring(kp, c)
            ring = kp[list(RINGS[handle])]
            plane = fit_ring_plane(ring)
            denom = float(np.dot(end - start, plane["normal"]))
            if abs(denom) < 1e-9:
                info["reason"] = f"{arm} insertion runs parallel to the ring plane"
                return info
            t = float(np.dot(plane["centre"] - start, plane["normal"]) / denom)
            if not 0.0 <= t <= 1.0:
                info["reason"] = f"{arm} insertion path does not reach the ring plane"
                return info
            crossing = start + t * (end - start)
            margin = point_in_polygon(crossing, ring, plane)
            if margin < INSERT_MIN_CLEARANCE:
                info["reason"] = f"{arm} gripper misses the ring opening (clearance {margin * 1000:.0f} mm)"
                return info
            # The closed gripper is a blunt finger: film other than the ring's own strip lying across its
            # path (a handle under the body, the other handle interleaved) is pushed along, not entered.
            # Only the approach counts: past the crossing the finger is inside the loop.
            own = self.mesh.handle_vertices[handle]
            hit = self.film_on_segment(start, crossing - FINGER_RADIUS * n, exclude=own)
            if hit is not None:
                info["reason"] = f"{arm} insertion path is blocked by the film at {np.round(hit, 3).tolist()}"
                return info
            d.mocap_quat[self.mocap[arm]] = quat_from_minus_z(n)
            d.mocap_pos[self.mocap[arm]] = end
            top = np.concatenate(
                [self.mesh.apex[handle], kp_vertices(self.mesh, handle, ("front_top", "back_top"))]
            )
            self._hold(arm, top)
            hooked[arm] = handle
            # A lifted loop hangs on the finger: its sealed top comes to rest on the finger where the path
            # crossed the ring, whatever height of the loop the finger entered at.
            held = self.vertices[self.held[arm]]
            rel = held - self.vertices[self.mesh.apex[handle]].mean(axis=0)
            hang[arm] = (float(np.linalg.norm(end - crossing)), rel)
            level[arm] = quat_from_minus_z(KNOT_OUTWARDS[arm])
        if len(set(hooked.values())) < len(hooked):
            info["reason"] = "both grippers aimed at the same ring"
            return info
        self.hooked = hooked
        mujoco.mj_forward(self.model, d)
        rise = {a: self.gripper_pos(a) + np.array([0, 0, 0.05]) for a in rings}
        self._move(rise, speed=0.3, min_time=0.5, during=self._hang_on_fingers(hang))
        # The bag is lifted to the knotting point above the table centre, where both arms reach and the
        # knot goals lie inside the workspace wherever on the table the bag stood.
        top_pos = {a: knot_tcp(a, 1, lift_height) for a in rings}
        self._move(top_pos, speed=0.4, during=self._hang_on_fingers(hang, turn=level))
        self.step_time(0.6)
        self.check_health()
        v = self.vertices
        fz = float(self.filler_pose()[2])
        clear = float(v[:, 2].min())
        info.update(bag_min_z=clear, filler_z=fz)
        if self.health.unstable:
            info["reason"] = "simulation unstable"
        elif clear < 0.02:
            info["reason"] = f"bag still touches the table (lowest film point {clear:.3f} m)"
        elif self.health.filler_out or fz < 0.03:
            info["reason"] = "filler fell out"
        else:
            info["success"] = True
        return info

    def film_on_segment(self, a: np.ndarray, b: np.ndarray, exclude: np.ndarray = ()) -> np.ndarray | None:
        """First point where the segment a->b pierces the film (``segment_film_hit``); None when free."""
        return segment_film_hit(self.vertices, self.mesh.triangles, a, b, exclude)

    # ----------------------------------------------------------------- knot (proxy)
    def knot_layers(self, handle: str, layer: str) -> np.ndarray:
        return knot_layer_vertices(self.mesh, handle, layer)

    def knot_layer_surface(self, handle: str, layer: str) -> np.ndarray:
        """``knot_layer_film`` of ``handle``'s ``layer`` now."""
        return knot_layer_film(self.mesh, self.vertices, handle, layer)

    def knot_action(self, action: int, goal: np.ndarray) -> dict:
        """Ian knot from the in-air initial stage, as a proxy of the two motion primitives.
        Action 1: the right gripper closes at ``goal``; it succeeds when the goal is within KNOT_TOLERANCE of
        the rear (back) layer of the left handle and nearer to it than to the front layer (distances to the
        layers' film, ``knot_layer_surface``, not to their 9 vertices alone); the right gripper then moves
        there, its own loop still round its finger, holds that film and draws it to the right, and the left
        arm backs off.
        Action 2: the right gripper turns 90 degrees and the left gripper closes at ``goal``: it succeeds
        when the goal lies within KNOT_TOLERANCE of the front layer of the right handle in the state that
        action 1 left; both grippers then pull apart. The knot counts as tied when both actions succeeded
        and the bag is still held clear of the table after the pull. Where the handles dangle is physical."""
        goal = np.asarray(goal, float)
        arm = "right" if action == 1 else "left"
        ok, d_want, _ = knot_goal_check(self.mesh, self.vertices, self.hooked, action, goal)
        info = {"success": bool(ok), "goal_distance": d_want}
        if ok:
            # Opening the jaws does not free a loop that encircles the finger: the gripper carries its own
            # handle to the goal and then holds both it and the layer it closed on.
            own = self.held[arm].copy()
            self._move({arm: goal}, speed=0.3)
            v = self.vertices
            dist = np.linalg.norm(v - goal, axis=1)
            near = np.flatnonzero(dist < 0.04)
            near = near[~np.isin(near, own)]
            near = near[np.argsort(dist[near])][: POOL - len(own)]
            self._hold(arm, np.concatenate([own, near]))
            if action == 1:
                self.model.geom_contype[self.finger["left"]] = 0  # the left arm backs off
                gl = self.gripper_pos("left")
                self._move({"right": goal + KNOT_DRAW}, speed=0.2)
                self._move({"left": gl + KNOT_BACK_OFF}, speed=0.3)
            else:
                pr, pl = self.gripper_pos("right"), self.gripper_pos("left")
                self._move({"right": pr + [KNOT_PULL, 0, 0], "left": pl - [KNOT_PULL, 0, 0]}, speed=0.2)
            self.step_time(0.5)
            self.check_health()
            info["bag_min_z"] = float(self.vertices[:, 2].min())
            if action == 2:
                info["success"] = bool(info["bag_min_z"] > KNOT_HELD_MIN_Z)
        return info
