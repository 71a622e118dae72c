"""The bag world: a MuJoCo scene with a table, an elasto-plastic flex bag holding a rigid filler, two mocap
grippers and the camera rig. It owns the physics of every primitive and the ground truth read from it.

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
from iim_lerobot.geometry.rotations import quat_from_minus_z, quat_matrix, slerp  # noqa: E402
from iim_lerobot.kinematics.gripper import FINGER_LENGTH, FINGER_RADIUS, TABLE_CLEARANCE, gripper_lowest_z  # noqa: E402
from iim_lerobot.sim.bag import BagMesh, build_bag_mesh, layer_surface, layer_triangles  # noqa: E402
from iim_lerobot.sim.variants import BagParams, Filler  # noqa: E402
from iim_lerobot.task import cameras as rig  # noqa: E402
from iim_lerobot.task.cameras import wrist_camera_mount  # noqa: E402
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
    RELEASE_HEIGHT_P2,
    SET_DOWN_SPEED,
    knot_tcp,
)
from iim_lerobot.task.skeleton import BODY, RINGS  # noqa: E402

TIMESTEP = 0.004
JAW_HALF = np.array([0.04, 0.011])  # closing axis, pad width (m)
JAW_BELOW, JAW_ABOVE = 0.005, 0.035
KNOT_TOLERANCE = 0.025  # m
# After the pull the bag must still hang: its lowest film above this (film resting on the table sits at
# its 3 mm radius; a long bag hanging from the knot height just clears the table, so 2 cm would fail held
# bags)
KNOT_HELD_MIN_Z = 0.008
FILM_RADIUS = 0.003  # the flex's collision radius (``radius`` in the scene XML)
FILLER_OUTSIDE_NOTE = 0.01  # m: a filler poking out farther than this gets a note in ``info``
RING_MIN_AREA = 8e-4  # m^2 of ring opening on its plane: below this the loop has collapsed flat
# The closed finger enters a loop only where the opening admits it: its path must cross the ring polygon
# at least a finger radius (plus 2 mm) inside the rim. The film is far stiffer than a real bag's 15-20 um,
# so a dropped loop stays propped 1-3 cm open where a real one lies flat; with a 2 mm rule (limp layers
# spread for the finger) a privileged insert-and-lift right after the drop would succeed far more often
# than the paper's DI (4 %). A loop pressed flat (area below RING_MIN_AREA) fails too.
INSERT_MIN_CLEARANCE = FINGER_RADIUS + 0.002
POOL = 24  # equality constraints per gripper
TABLE_HALF = (0.75, 0.65)  # wider than the view: a handle hanging over the edge must be rare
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


def _fmt(a) -> str:
    return " ".join(f"{v:.6g}" for v in np.ravel(a))


def build_scene_xml(p: BagParams, mesh: BagMesh, filler: Filler, side_views: int) -> str:
    rgba, pat = p.rgba, p.pattern_rgb
    side = []
    for name, pos in zip(rig.side_view_names(side_views), rig.side_view_positions(side_views), strict=True):
        xy = rig.look_at_xyaxes(pos, rig.SIDE_TARGET)
        side.append(
            f'<camera name="{name}" pos="{_fmt(pos)}" xyaxes="{_fmt(xy)}" fovy="{rig.SIDE_FOVY_DEG}"/>'
        )
    filler_mesh = ""
    if filler.kind == "box" and filler.edge_radius > 0:
        filler_mesh = f'<mesh name="filler" vertex="{_fmt(rounded_box_points(filler).ravel())}"/>'
        fgeom = f'<geom name="filler" type="mesh" mesh="filler" mass="{filler.mass}"'
    elif filler.kind == "box":
        fgeom = f'<geom name="filler" type="box" size="{_fmt(filler.size)}" mass="{filler.mass}"'
    else:
        fgeom = f'<geom name="filler" type="cylinder" size="{_fmt(filler.size)}" mass="{filler.mass}"'
    fgeom += ' rgba=".25 .45 .8 1" friction="0.8"/>'
    grippers = []
    for arm in ARMS:
        cam_pos, cam_quat = wrist_camera_mount(arm)
        grippers.append(
            f'<body name="grip_{arm}" mocap="true" pos="{_fmt(HOME[arm])}">'
            f'<geom name="palm_{arm}" type="box" pos="0 0 {FINGER_LENGTH + 0.02}" size="0.02 0.045 0.02" '
            f'contype="0" conaffinity="0" rgba=".15 .15 .15 1"/>'
            f'<geom name="finger_{arm}" type="capsule" fromto="0 0 0 0 0 {FINGER_LENGTH}" '
            f'size="{FINGER_RADIUS}" contype="1" conaffinity="1" rgba=".3 .3 .3 1" friction="1.0"/>'
            f'<camera name="wrist_{arm}" pos="{_fmt(cam_pos)}" quat="{_fmt(cam_quat)}" '
            f'fovy="{rig.WRIST_FOVY_DEG}"/></body>'
        )
    eqs = [
        f'<connect name="hold_{arm}_{k}" body1="grip_{arm}" body2="bag_0" anchor="0 0 0" active="false" '
        f'solref="0.004 1"/>'
        for arm in ARMS
        for k in range(POOL)
    ]
    ys, yb = p.yield_strain
    return f"""<mujoco model="iim_bag_world">
<compiler autolimits="true"/>
<option timestep="{TIMESTEP}" integrator="discrete" solver="Newton" iterations="50" tolerance="1e-6"/>
<visual><quality shadowsize="0"/><global offwidth="640" offheight="480"/>
<headlight ambient=".45 .45 .45" diffuse=".55 .55 .55" specular=".1 .1 .1"/></visual>
<asset>
<texture name="film" type="2d" builtin="checker" width="256" height="256" rgb1="{_fmt(rgba[:3])}"
 rgb2="{_fmt(np.clip(np.array(rgba[:3]) * 0.8 + 0.2 * np.array(pat), 0, 1))}" mark="random" random="0.08"
 markrgb="{_fmt(pat)}"/>
<material name="film" texture="film" texrepeat="3 3" rgba="1 1 1 {rgba[3]}" specular="0.3"/>
<texture name="table" type="2d" builtin="flat" width="512" height="512" rgb1=".62 .55 .46" mark="random"
 random="0.03" markrgb=".35 .3 .25"/>
<material name="table" texture="table" texrepeat="2 2"/>
{filler_mesh}
</asset>
<worldbody>
<light pos="0.3 -0.3 1.6" dir="-0.2 0.2 -1" castshadow="false" diffuse=".35 .35 .35"/>
<geom name="table" type="box" size="{TABLE_HALF[0]} {TABLE_HALF[1]} 0.02" pos="0 0 -0.02" material="table"
 friction="0.8"/>
<camera name="top" pos="0 0 {rig.TOP_HEIGHT}" xyaxes="{_fmt(rig.TOP_XYAXES)}" fovy="{rig.TOP_FOVY_DEG:.6f}"/>
{"".join(side)}
<body name="filler" pos="0 0 0.1"><freejoint/>{fgeom}</body>
{"".join(grippers)}
<flexcomp name="bag" type="direct" dim="2" point="{_fmt(mesh.points)}" element="{_fmt(mesh.triangles)}"
 texcoord="{_fmt(mesh.texcoord)}" radius="{FILM_RADIUS}" mass="{p.mass}" material="film">
<contact selfcollide="auto" priority="1" condim="3" friction="{p.friction}" solref="0.005 1"/>
<elasticity young="{p.young}" poisson="0.3" thickness="{p.thickness}" damping="0.001" elastic2d="both"
 yield="{ys} {yb}"/>
</flexcomp>
</worldbody>
<equality>{"".join(eqs)}</equality>
</mujoco>"""


def _octant_directions(steps: int = 4) -> np.ndarray:
    """Unit vectors spread over the first octant of the sphere, its three axes included."""
    g = np.linspace(0.0, np.pi / 2, steps)
    d = np.array([[np.cos(a) * np.cos(b), np.sin(a) * np.cos(b), np.sin(b)] for a in g for b in g])
    return np.unique(np.round(d, 9), axis=0)


def rounded_box_points(f: Filler) -> np.ndarray:
    """Points (N, 3) in the filler's frame whose convex hull is the box with rounded edges
    (``Filler.edge_radius``): spheres of that radius at the corners of the box shrunk by it. MuJoCo
    collides a mesh geom as the convex hull of its vertices."""
    inset = np.asarray(f.size[:3], float) - f.edge_radius
    d = _octant_directions()
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    return np.concatenate([sg * (inset + f.edge_radius * d) for sg in signs])


class BagWorld:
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
        self.health = Health()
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
        (used to build the knot task's in-air initial stage)."""
        rng = np.random.default_rng(seed)
        self._use(int(rng.integers(len(self.params.fillers))))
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
        Sharp-edged boxes did at most end states (15-70 mm on red's, measured 2026-12-13); since their edges
        are rounded (``Filler.edge_radius``) fillers stay within a few mm, apart from a moment at some drops'
        landing and fillers that leave the bag."""
        v = self.vertices
        tri = self.mesh.triangles
        return outside_depth(self.filler_surface_points(), v, tri, layer_surface(v, tri))

    def _wait_still(self, max_time: float, speed: float = 0.05) -> None:
        t0 = self.data.time
        while self.data.time - t0 < max_time and not self.health.unstable:
            self.step_time(0.05)
            if np.abs(self.data.qvel[self.filler_dadr : self.filler_dadr + 3]).max() < speed:
                break

    def _lower_until_filler_rests(self, arms: tuple[str, ...], speed: float, z_min: float) -> None:
        d, dt = self.data, 0.02
        while not self.health.unstable:
            if self.filler_bottom_z() < 0.004:
                return
            z = d.mocap_pos[self.mocap[arms[0]]][2]
            if z <= z_min:
                return
            for a in arms:
                d.mocap_pos[self.mocap[a]][2] = max(z_min, z - speed * dt)
            self.step_time(dt)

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
        outside = self.filler_outside()
        if outside > FILLER_OUTSIDE_NOTE >= self.health.filler_outside:
            self.health.notes.append(
                f"filler pokes {outside * 1000:.0f} mm out through the film, t={self.data.time:.2f}s"
            )
        self.health.filler_outside = max(self.health.filler_outside, outside)
        fp = self.filler_pose()[:3]
        centroid = v.mean(axis=0)
        if np.linalg.norm(fp - centroid) > 0.8 * self.params.length and not self.health.filler_out:
            self.health.filler_out = True
            gap = float(np.linalg.norm(fp - centroid))
            self.health.notes.append(f"filler out: {gap:.2f} m from the bag, t={self.data.time:.2f}s")
        if (np.abs(centroid[0]) > TABLE_HALF[0] or np.abs(centroid[1]) > TABLE_HALF[1]) or v[
            :, 2
        ].min() < -0.1:
            if not self.health.off_table:
                self.health.notes.append(f"bag off the table, t={self.data.time:.2f}s")
            self.health.off_table = True
        return self.health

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

    # ----------------------------------------------------------------- grasping (capture rule)
    def jaw_capture(self, point: np.ndarray, yaw: float) -> np.ndarray:
        """Vertices of every film triangle that has a sample point inside the closed jaw box."""
        v = self.vertices
        tri = self.mesh.triangles
        a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
        samples = np.stack([a, b, c, (a + b) / 2, (b + c) / 2, (c + a) / 2, (a + b + c) / 3], axis=1)
        rel = samples - point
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
            self._lower_until_filler_rests(tuple(grasps), speed=SET_DOWN_SPEED, z_min=RELEASE_HEIGHT_P2)
            self.step_time(0.15)
        else:
            self.step_time(0.2)
            self._move({a: np.array([*(up[a] + shift)[:2], RELEASE_HEIGHT]) for a in grasps}, speed=0.6)
        self._park(tuple(grasps))
        settle = self.settle(max_time=2.0)
        handle = set(np.concatenate([self.mesh.handle_vertices["left"], self.mesh.handle_vertices["right"]]))
        return {
            "held_vertices": {a: int(len(v)) for a, v in held.items()},
            "missed": {a: bool(len(v) == 0) for a, v in held.items()},
            "held_handle": {a: bool(len(set(v) & handle) > 0) for a, v in held.items()},
            "held_body": {a: bool(len(set(v) - handle) > 2) for a, v in held.items()},
            "settle_time": settle,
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
        return (self.mesh.handle_back if layer == "back" else self.mesh.handle_front)[handle]

    def knot_layer_surface(self, handle: str, layer: str) -> np.ndarray:
        """Points spread over the film of ``handle``'s ``layer`` ("back" or "front") now (``layer_surface``):
        what a gripper closing there holds, not only the layer's 9 vertices 4 cm apart."""
        return layer_surface(self.vertices, layer_triangles(self.mesh, self.knot_layers(handle, layer)))

    def knot_action(self, action: int, goal: np.ndarray) -> dict:
        """Ian knot from the in-air initial stage, as a proxy of the two motion primitives.
        Action 1: the right gripper closes at ``goal``; it succeeds when the goal is within KNOT_TOLERANCE of
        the rear (back) layer of the left handle and nearer to it than to the front layer (distances to the
        layers' film, ``knot_layer_surface``; until 2026-12-13 to their 9 vertices only); the right gripper
        then moves there, its own loop still round its finger, holds that film and draws it to the right,
        and the left arm backs off.
        Action 2: the right gripper turns 90 degrees and the left gripper closes at ``goal``: it succeeds
        when the goal lies within KNOT_TOLERANCE of the front layer of the right handle in the state that
        action 1 left; both grippers then pull apart. The knot counts as tied when both actions succeeded
        and the bag is still held clear of the table after the pull. Where the handles dangle is physical."""
        goal = np.asarray(goal, float)
        # "the left handle" is the one the left gripper hooked (the handles' own names do not matter here)
        arm, holder, want, other = (
            ("right", "left", "back", "front") if action == 1 else ("left", "right", "front", "back")
        )
        handle = self.hooked.get(holder, holder)
        d_want = float(np.linalg.norm(self.knot_layer_surface(handle, want) - goal, axis=1).min())
        d_other = float(np.linalg.norm(self.knot_layer_surface(handle, other) - goal, axis=1).min())
        ok = d_want <= KNOT_TOLERANCE and d_want <= d_other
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


def segment_film_hit(
    vertices: np.ndarray, triangles: np.ndarray, a: np.ndarray, b: np.ndarray, exclude: np.ndarray = ()
) -> np.ndarray | None:
    """First point where the segment a->b pierces a film triangle (Moller-Trumbore, all triangles at once),
    ignoring triangles with a vertex in ``exclude``; None when the segment is free. The world's insertion
    check and the expert's path planning share it."""
    tri = np.asarray(triangles)
    if len(exclude):
        tri = tri[~np.isin(tri, exclude).any(axis=1)]
    v = vertices
    p0, e1, e2 = v[tri[:, 0]], v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]]
    dvec = np.asarray(b, float) - np.asarray(a, float)
    h = np.cross(dvec, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = np.asarray(a, float) - p0
    u = inv * np.einsum("ij,ij->i", s, h)
    q = np.cross(s, e1)
    w = inv * (q @ dvec)
    t = inv * np.einsum("ij,ij->i", e2, q)
    hits = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t >= 0) & (t <= 1)
    if not hits.any():
        return None
    return np.asarray(a, float) + t[hits].min() * dvec


def aimed_ring(keypoints: np.ndarray, aim: np.ndarray) -> str:
    """The handle ring whose keypoint mean is nearest ``aim``: the one a gripper aimed there hooks."""
    return min(RINGS, key=lambda h: float(np.linalg.norm(keypoints[list(RINGS[h])].mean(axis=0) - aim)))


def ring_geometry(vertices: np.ndarray, mesh: BagMesh) -> dict[str, dict]:
    """Per ring: centre, TLS normal (pointing away from the bag body), open area on its plane."""
    from iim_lerobot.geometry.planes import fit_ring_plane

    kp = vertices[mesh.keypoint_vertex]
    body = kp[list(BODY)].mean(axis=0)
    return {k: fit_ring_plane(kp[list(idx)], away_from=body) for k, idx in RINGS.items()}


def standing_pose(vertices: np.ndarray, mesh: BagMesh) -> tuple[bool, str]:
    """The standing pose, geometrically: the bottom seam on the table (mean z <= 6 cm), the mouth at least
    8 cm above it, both handle rings raised (centre z >= 0.10 m), open (area on their TLS plane at least
    ``RING_MIN_AREA``, and the deepest point of the opening, ``ring_aim_point``, at least
    ``INSERT_MIN_CLEARANCE`` inside the loop) and apart (centres >= 0.10 m apart). Whether
    insert-and-lift then works is decided by executing it."""
    from iim_lerobot.geometry.planes import ring_aim_point

    kp = vertices[mesh.keypoint_vertex]
    bottom_z = vertices[mesh.bottom, 2].mean()
    mouth_z = kp[12, 2]
    if bottom_z > 0.06:
        return False, f"bottom seam not on the table (mean z {bottom_z:.3f})"
    if mouth_z - bottom_z < 0.08:
        return False, f"mouth not above the bottom (dz {mouth_z - bottom_z:.3f})"
    rings = ring_geometry(vertices, mesh)
    for k, r in rings.items():
        if r["centre"][2] < 0.10:
            return False, f"{k} ring low (z {r['centre'][2]:.3f})"
        if r["area"] < RING_MIN_AREA:
            return False, f"{k} ring closed (area {r['area'] * 1e4:.1f} cm^2)"
        _, clearance = ring_aim_point(kp[list(RINGS[k])], r)
        if clearance < INSERT_MIN_CLEARANCE:
            return False, f"{k} ring too narrow at its centre (clearance {clearance * 1000:.0f} mm)"
    if np.linalg.norm(rings["left"]["centre"] - rings["right"]["centre"]) < 0.10:
        return False, "rings interleaved or too close"
    return True, "standing"


def kp_vertices(mesh: BagMesh, ring: str, points: tuple[str, ...]) -> np.ndarray:
    from iim_lerobot.task.skeleton import KEYPOINT_INDEX

    return mesh.keypoint_vertex[[KEYPOINT_INDEX[f"{ring}_ring_{p}"] for p in points]]
