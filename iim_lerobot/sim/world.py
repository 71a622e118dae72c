"""The bag world: a MuJoCo scene with a table, an elasto-plastic flex bag holding a rigid filler, two mocap
grippers and the camera rig. It owns the physics of every primitive and the ground truth read from it.
The scene XML is built in ``sim.scene``, the primitives' physics is ``sim.primitives`` (a mixin of
``BagWorld``), the ring and pose read-outs are ``sim.rings``.

Physical versus modelled, stated plainly:
- The film, its folds, the handles, the filler and every fall are simulated (flex shell, MuJoCo 4 yield).
- Top-down grasps (p1, p2, knot goals) are a capture rule, not simulated finger contacts: when a gripper
  closes at (x, y, z) with yaw theta, the film it holds is what lies inside its jaw box (8 cm along the
  closing axis, 2.2 cm pad width, from 0.5 cm below the fingertips to 3.5 cm above). Closing above the film
  holds nothing (a miss); closing too deep holds every layer inside the box, the body under a handle included.
  The held film is tied to the gripper by equality constraints and everything after that is physics.
- Insert-and-lift: whether the closed finger enters a loop is a rule (its path crosses the ring polygon at
  least ``INSERT_MIN_CLEARANCE`` inside the rim, and no other film lies across the approach); the loop's
  sealed top is then tied to the finger, slides onto it and hangs there while the finger turns level, and
  the lift is physics. Success is read off the result (see ``insert_and_lift``).
- The knot is a proxy (see ``knot_action``): each action succeeds when its goal closes on the right layer of
  the right handle in the simulated hanging state, within ``KNOT_TOLERANCE`` of that layer's film.
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from iim_lerobot.geometry.camera import CameraCalibration, from_mujoco_camera  # noqa: E402
from iim_lerobot.geometry.enclosure import outside_depth  # noqa: E402
from iim_lerobot.sim.bag import build_bag_mesh, layer_surface  # noqa: E402
from iim_lerobot.sim.primitives import WorldPrimitives  # noqa: E402
from iim_lerobot.sim.rings import ring_geometry, standing_pose  # noqa: E402
from iim_lerobot.sim.scene import TABLE_HALF, build_scene_xml  # noqa: E402
from iim_lerobot.sim.variants import BagParams  # noqa: E402
from iim_lerobot.task import cameras as rig  # noqa: E402
from iim_lerobot.task.primitives import ARMS, HOME, RELEASE_HEIGHT_P2  # noqa: E402

FILLER_OUTSIDE_NOTE = 0.01  # m: a filler poking out farther than this gets a note in ``info``
# A dropped bag's filler farther out than this has left the bag (not a corner pressing into the film): the
# drop is drawn again (``BagWorld.reset``)
DROP_SPILL = FILLER_OUTSIDE_NOTE
FILLER_FALLEN = 0.05  # m: a filler whose lowest point is this far below the table top has fallen off it
MAX_DROP_DRAWS = 10
DROP_AXIS_Z = (-0.35, 0.5)  # range of the bag axis' world-z component at a drop (see reset)


@dataclass
class Health:
    """Numerical and physical failures, reported in the env's ``info`` (never a silent NaN)."""

    unstable: bool = False  # NaN or runaway velocities
    filler_out: bool = False  # the filler left the bag
    off_table: bool = False  # the bag left the table
    # How far (m) the filler has poked out through the film, the most so far (``BagWorld.filler_outside``).
    # Reported, not a failure by itself: when the filler leaves the bag, ``filler_out`` says so.
    filler_outside: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.unstable or self.filler_out or self.off_table)


@dataclass(frozen=True)
class WorldSnapshot:
    """Everything ``BagWorld.restore`` needs to put the world back: the active filler's model, MuJoCo's
    integration state, and the model fields the primitives rewrite (finger contacts, the hold anchors)."""

    filler_index: int
    state: np.ndarray
    geom_contype: np.ndarray
    geom_conaffinity: np.ndarray
    eq_obj2id: np.ndarray
    eq_data: np.ndarray
    flexvert_xpos: np.ndarray
    held: dict
    hooked: dict
    health: Health


class BagWorld(WorldPrimitives):
    """One bag in one scene. ``reset(seed)`` drops it; the primitives act on it; ground truth reads it."""

    def __init__(
        self,
        params: BagParams,
        side_views: int = rig.NUM_SIDE_VIEWS,
        top_size: tuple[int, int] = rig.TOP_SIZE,
        side_size: tuple[int, int] = rig.SIDE_SIZE,
        wrist_size: tuple[int, int] = rig.WRIST_SIZE,
    ):
        self.params = params.validate()
        self.mesh = build_bag_mesh(self.params)
        self.side_views = side_views
        self.sizes = {"top": top_size, "side": side_size, "wrist": wrist_size}
        self._models: dict[int, tuple[mujoco.MjModel, mujoco.MjData]] = {}
        self._renderers: dict[tuple[int, tuple[int, int]], mujoco.Renderer] = {}
        self.filler_index = 0
        self.drop_draws = 0  # draws the last reset made (``reset``)
        self.health = Health()
        # p2's lowest set-down height; ``iim-benchmark set-down --p2-floor`` tries others
        self.p2_floor = RELEASE_HEIGHT_P2
        self.held: dict[str, np.ndarray] = {a: np.zeros(0, dtype=int) for a in ARMS}
        self.hooked: dict[str, str] = {}  # arm -> handle ring it holds after insert-and-lift
        self._use(0)

    # ----------------------------------------------------------------- model plumbing
    def _use(self, filler_index: int) -> None:
        if filler_index not in self._models:
            xml = build_scene_xml(self.params, self.mesh, self.params.fillers[filler_index], self.side_views)
            m = mujoco.MjModel.from_xml_string(xml)
            d = mujoco.MjData(m)
            mujoco.mj_forward(m, d)  # camera poses and ground truth are readable before the first reset
            self._models[filler_index] = (m, d)
        self.filler_index = filler_index
        self.model, self.data = self._models[filler_index]
        m = self.model
        self.vert_body = m.flex_vertbodyid[m.flex_vertadr[0] : m.flex_vertadr[0] + m.flex_vertnum[0]].copy()
        self.vert_qadr = m.jnt_qposadr[m.body_jntadr[self.vert_body]]
        self.vert_dadr = m.jnt_dofadr[m.body_jntadr[self.vert_body]]
        self.vert_pos0 = m.body_pos[self.vert_body].copy()
        fb = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "filler")
        self.filler_qadr = m.jnt_qposadr[m.body_jntadr[fb]]
        self.filler_dadr = m.jnt_dofadr[m.body_jntadr[fb]]
        self.mocap = {
            a: m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"grip_{a}")] for a in ARMS
        }
        self.finger = {a: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"finger_{a}") for a in ARMS}
        self.eq0 = {a: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"hold_{a}_0") for a in ARMS}
        self.flex_id = 0

    def renderer(self, size: tuple[int, int]) -> mujoco.Renderer:
        key = (self.filler_index, size)
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.model, size[0], size[1])
        return self._renderers[key]

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    # ----------------------------------------------------------------- state access
    @property
    def vertices(self) -> np.ndarray:
        return self.data.flexvert_xpos[: self.mesh.points.shape[0]].copy()

    def keypoints_3d(self) -> np.ndarray:
        return self.vertices[self.mesh.keypoint_vertex]

    def filler_pose(self) -> np.ndarray:
        return self.data.qpos[self.filler_qadr : self.filler_qadr + 7].copy()

    def gripper_pos(self, arm: str) -> np.ndarray:
        return self.data.mocap_pos[self.mocap[arm]].copy()

    def _set_vertices(self, world_pos: np.ndarray) -> None:
        for k in range(3):
            self.data.qpos[self.vert_qadr + k] = world_pos[:, k] - self.vert_pos0[:, k]

    # ----------------------------------------------------------------- snapshots
    _STATE = mujoco.mjtState.mjSTATE_INTEGRATION

    def snapshot(self) -> WorldSnapshot:
        """The current state, to try several actions from one bag state (e.g. one end step from several
        skeletons). The world keeps one model per filler, so a raw ``mj_getState`` of a model fetched
        before a ``reset`` may belong to another filler: use this instead."""
        m, d = self.model, self.data
        st = np.empty(mujoco.mj_stateSize(m, self._STATE))
        mujoco.mj_getState(m, d, st, self._STATE)
        return WorldSnapshot(
            self.filler_index,
            st,
            m.geom_contype.copy(),
            m.geom_conaffinity.copy(),
            m.eq_obj2id.copy(),
            m.eq_data.copy(),
            d.flexvert_xpos.copy(),
            {a: v.copy() for a, v in self.held.items()},
            dict(self.hooked),
            copy.deepcopy(self.health),
        )

    def restore(self, snap: WorldSnapshot) -> None:
        self._use(snap.filler_index)
        m, d = self.model, self.data
        m.geom_contype[:], m.geom_conaffinity[:] = snap.geom_contype, snap.geom_conaffinity
        m.eq_obj2id[:], m.eq_data[:] = snap.eq_obj2id, snap.eq_data
        mujoco.mj_setState(m, d, snap.state, self._STATE)
        mujoco.mj_forward(m, d)
        # Between steps the world reads the vertex positions MuJoCo computed at the start of the last step
        # (one step behind qpos); the grasp capture reads them, so they are put back as they were, or a
        # replayed primitive would capture a slightly different film and drift off.
        d.flexvert_xpos[:] = snap.flexvert_xpos
        self.held = {a: v.copy() for a, v in snap.held.items()}
        self.hooked = dict(snap.hooked)
        self.health = copy.deepcopy(snap.health)

    # ----------------------------------------------------------------- reset
    def reset(self, seed: int, pose: str = "drop") -> None:
        """``drop``: the paper's random drop from the air. ``upright``: set down standing on its filler
        (a standing bag for tests and studies of the end step; the knot task's in-air start is an adjusted
        drop, see ``PlasticBagEnv``).

        A drop that leaves the filler out of the bag (more than ``DROP_SPILL`` outside the film: it slid
        out of the open mouth on landing) is drawn again from the same generator, as a person would pick
        the contents up and drop the bag again; ``drop_draws`` counts the draws (at most
        ``MAX_DROP_DRAWS``, the last one kept whatever it left). Such a start fails every policy alike."""
        rng = np.random.default_rng(seed)
        self._use(int(rng.integers(len(self.params.fillers))))
        self.drop_draws = 0
        while True:
            self._place(rng, pose)
            self.drop_draws += 1
            if pose != "drop" or self.drop_draws >= MAX_DROP_DRAWS or not self.drop_spilled():
                break

    def drop_spilled(self) -> bool:
        """Whether the filler lies more than ``DROP_SPILL`` outside the film now."""
        return self.filler_outside() > DROP_SPILL

    def _place(self, rng: np.random.Generator, pose: str) -> None:
        """One draw of ``reset``: the world back to rest, the bag and filler posed from ``rng``, settled."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.health = Health()
        self.held = {a: np.zeros(0, dtype=int) for a in ARMS}
        self.hooked = {}
        d.eq_active[:] = 0
        for a in ARMS:
            m.geom_contype[self.finger[a]] = m.geom_conaffinity[self.finger[a]] = 0
            d.mocap_pos[self.mocap[a]] = HOME[a]
            d.mocap_quat[self.mocap[a]] = (1, 0, 0, 0)
        f = self.params.fillers[self.filler_index]
        f_half_h = f.size[2] if f.kind == "box" else f.size[1]
        centre = np.array([0.0, 0.0, 0.15])
        f_local = np.array([0.0, 0.0, f_half_h + 0.035])  # clear of the narrow bottom seam
        if pose == "drop":
            # Dropped from a hand, not tipped out: the mouth never points more than ~70 degrees below the
            # horizon, otherwise the filler simply falls out of the open mouth. Nor is it set down: the
            # bag's axis leans at least 60 degrees from upright, else it often lands standing on its filler
            # and a direct insert-and-lift succeeds far more often than the paper's 4%.
            while True:
                R = Rotation.random(random_state=rng)
                if DROP_AXIS_Z[0] < R.as_matrix()[2, 2] < DROP_AXIS_Z[1]:
                    break
            offset = np.array([*rng.uniform(-0.04, 0.04, 2), rng.uniform(0.38, 0.48)])
        elif pose == "upright":
            R = Rotation.from_euler("z", rng.uniform(-0.15, 0.15))
            offset = np.array([*rng.uniform(-0.02, 0.02, 2), 0.15 + 0.004])
        else:
            raise ValueError(f"reset pose={pose!r} must be 'drop' or 'upright'")
        Rm = R.as_matrix()
        self._set_vertices((self.mesh.points - centre) @ Rm.T + offset)
        d.qpos[self.filler_qadr : self.filler_qadr + 3] = (f_local - centre) @ Rm.T + offset
        d.qpos[self.filler_qadr + 3 : self.filler_qadr + 7] = R.as_quat(scalar_first=True)
        if pose == "drop":
            d.qvel[self.filler_dadr + 3 : self.filler_dadr + 6] = rng.normal(0, 1.0, 3)
        mujoco.mj_forward(m, d)
        self.settle(max_time=3.0 if pose == "drop" else 1.5)

    # ----------------------------------------------------------------- stepping
    def step_time(self, duration: float, controller=None) -> None:
        m, d = self.model, self.data
        t_end = d.time + duration
        while d.time < t_end - 1e-9:
            if controller is not None:
                controller(d.time)
            mujoco.mj_step(m, d)
            if not np.isfinite(d.qacc[0]) or np.abs(d.qvel).max() > 50.0:
                self._blowup()
                return

    def _blowup(self) -> None:
        self.health.unstable = True
        self.health.notes.append(f"numerical blow-up at t={self.data.time:.3f}s; state reset to rest")
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)

    def filler_bottom_z(self) -> float:
        """Height of the filler's lowest point (its support on the table is at 0)."""
        f = self.params.fillers[self.filler_index]
        Rm = Rotation.from_quat(self.filler_pose()[3:], scalar_first=True).as_matrix()
        if f.kind == "box":  # the shrunk box's extent plus the rounding sphere's
            extent = float(np.abs(Rm[2]) @ (np.asarray(f.size[:3]) - f.edge_radius)) + f.edge_radius
        else:  # bottle: a cylinder of radius size[0] and half height size[1] along its local z
            c = abs(Rm[2, 2])
            extent = c * f.size[1] + np.sqrt(max(0.0, 1 - c * c)) * f.size[0]
        return float(self.filler_pose()[2] - extent)

    def filler_surface_points(self) -> np.ndarray:
        """Points (N, 3) on the filler's surface about 2-3 cm apart, edges and corners included."""
        f = self.params.fillers[self.filler_index]
        pose = self.filler_pose()
        g = np.linspace(-1.0, 1.0, 6)
        if f.kind == "box":
            grid = np.array(np.meshgrid(g, g, g)).reshape(3, -1).T
            local = grid[(np.abs(grid) == 1.0).any(axis=1)] * np.asarray(f.size[:3])
            inset = np.asarray(f.size[:3]) - f.edge_radius
            core = np.clip(local, -inset, inset)  # each point onto the rounded surface beside it
            off = local - core
            norm = np.linalg.norm(off, axis=1, keepdims=True)
            local = core + f.edge_radius * off / np.where(norm > 0, norm, 1.0)
        else:
            ang = np.linspace(0.0, 2 * np.pi, 12, endpoint=False)
            ring = np.stack([np.cos(ang), np.sin(ang)], axis=1) * f.size[0]
            local = np.concatenate([np.column_stack([ring, np.full(12, z * f.size[1])]) for z in g])
        return pose[:3] + local @ Rotation.from_quat(pose[3:], scalar_first=True).as_matrix().T

    def filler_outside(self) -> float:
        """How far (m) the filler pokes out through the film now (``geometry.enclosure.outside_depth``).
        Box fillers have rounded edges (``Filler.edge_radius``) because sharp edges poke through the film at
        most end states (15-70 mm on the red bag's); with them fillers stay within a few mm, apart from a
        moment at some drops' landing and fillers that leave the bag."""
        v = self.vertices
        tri = self.mesh.triangles
        return outside_depth(self.filler_surface_points(), v, tri, layer_surface(v, tri))

    def settle(self, max_time: float = 2.0, speed: float = 0.05) -> float:
        """Simulate until the film and filler are nearly still (or ``max_time``); returns the time used."""
        d = self.data
        t0 = d.time
        dofs = np.concatenate([self.vert_dadr + k for k in range(3)])
        while d.time - t0 < max_time and not self.health.unstable:
            self.step_time(0.1)
            if (
                np.abs(d.qvel[dofs]).max() < speed
                and np.abs(d.qvel[self.filler_dadr : self.filler_dadr + 6]).max() < 4 * speed
            ):
                break
        self.check_health()
        return d.time - t0

    def check_health(self) -> Health:
        v = self.vertices
        if not np.all(np.isfinite(v)):
            self.health.unstable = True
            self.health.notes.append("non-finite vertex positions")
            return self.health
        fp = self.filler_pose()[:3]
        centroid = v.mean(axis=0)
        gap = float(np.linalg.norm(fp - centroid))
        if gap > 0.8 * self.params.length and not self.health.filler_out:
            self.health.filler_out = True
            # The table has no floor beneath it: a filler that rolled off its edge falls on, metres a
            # second, so its distance says when the check ran, not how violently it left the bag.
            where = "it fell off the table, " if self.filler_bottom_z() < -FILLER_FALLEN else ""
            self.health.notes.append(f"filler out: {where}{gap:.2f} m from the bag, t={self.data.time:.2f}s")
        if not self.health.filler_out:  # how far a filler pokes through the film; once out, it is not in it
            outside = self.filler_outside()
            if outside > FILLER_OUTSIDE_NOTE >= self.health.filler_outside:
                self.health.notes.append(
                    f"filler pokes {outside * 1000:.0f} mm out through the film, t={self.data.time:.2f}s"
                )
            self.health.filler_outside = max(self.health.filler_outside, outside)
        if (np.abs(centroid[0]) > TABLE_HALF[0] or np.abs(centroid[1]) > TABLE_HALF[1]) or v[
            :, 2
        ].min() < -0.1:
            if not self.health.off_table:
                self.health.notes.append(f"bag off the table, t={self.data.time:.2f}s")
            self.health.off_table = True
        return self.health

    # ----------------------------------------------------------------- cameras and ground truth
    def camera_names(self) -> list[str]:
        return ["top", *rig.side_view_names(self.side_views), "wrist_right", "wrist_left"]

    def camera_size(self, name: str) -> tuple[int, int]:
        return self.sizes["top" if name == "top" else "wrist" if name.startswith("wrist") else "side"]

    def calibration(self, name: str) -> CameraCalibration:
        m, d = self.model, self.data
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cid < 0:
            raise KeyError(f"unknown camera {name!r}; cameras: {self.camera_names()}")
        h, w = self.camera_size(name)
        return from_mujoco_camera(name, w, h, float(m.cam_fovy[cid]), d.cam_xpos[cid], d.cam_xmat[cid])

    def calibrations(self) -> dict[str, CameraCalibration]:
        return {n: self.calibration(n) for n in self.camera_names()}

    def render(self, name: str, kind: str = "rgb") -> np.ndarray:
        r = self.renderer(self.camera_size(name))
        if kind == "depth":
            r.enable_depth_rendering()
        elif kind == "segmentation":
            r.enable_segmentation_rendering()
        try:
            r.update_scene(self.data, camera=name)
            return r.render().copy()
        finally:
            r.disable_depth_rendering()
            r.disable_segmentation_rendering()

    def bag_mask(self, name: str) -> np.ndarray:
        seg = self.render(name, "segmentation")
        return (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_FLEX)) & (seg[..., 0] == self.flex_id)

    def keypoints_2d(self, name: str, tolerance: float = 0.015) -> np.ndarray:
        """(19, 3): pixel u, v and visibility (1 visible, 0 occluded or off the image), by a depth test."""
        cal = self.calibration(name)
        uv, z = cal.project(self.keypoints_3d())
        depth = self.render(name, "depth")
        out = np.zeros((len(z), 3), dtype=np.float32)
        out[:, :2] = uv
        inside = cal.in_image(uv) & (z > 0)
        for i in np.flatnonzero(inside):
            u, v = int(uv[i, 0]), int(uv[i, 1])
            out[i, 2] = float(z[i] <= depth[v, u] + tolerance)
        return out

    # ----------------------------------------------------------------- pose predicates
    def ring_geometry(self) -> dict[str, dict]:
        return ring_geometry(self.vertices, self.mesh)

    def standing_pose(self) -> tuple[bool, str]:
        return standing_pose(self.vertices, self.mesh)
