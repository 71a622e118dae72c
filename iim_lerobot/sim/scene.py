"""The MJCF scene of the bag world: the XML MuJoCo compiles for one bag and one filler (the table, the flex
bag, the filler, the two mocap grippers with their wrist cameras, the camera rig and each gripper's pool of
hold constraints), and the scene's own model constants."""

from __future__ import annotations

import numpy as np

from iim_lerobot.kinematics.gripper import FINGER_LENGTH, FINGER_RADIUS
from iim_lerobot.sim.bag import BagMesh
from iim_lerobot.sim.variants import BagParams, Filler
from iim_lerobot.task import cameras as rig
from iim_lerobot.task.cameras import wrist_camera_mount
from iim_lerobot.task.primitives import ARMS, HOME

TIMESTEP = 0.004
FILM_RADIUS = 0.003  # the flex's collision radius (``radius`` in the scene XML)
POOL = 24  # equality constraints per gripper
TABLE_HALF = (0.75, 0.65)  # wider than the view: a handle hanging over the edge must be rare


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
