"""Generate the dual-arm URDF from the numbers in ``frames.py``.

The URDF is text derived from ``frames.py``, never edited by hand: ``dual_gen3.urdf`` next to this file is
the output of ``write_urdf()`` and a test checks that it still equals ``generate_urdf()``, so a changed base
pose or TCP offset cannot leave a stale robot model behind. Regenerate with
``python -m iim_lerobot.kinematics.urdf``.

Geometry is deliberately simple (one cylinder per link, one box for the gripper): enough for collision
checks between the arms and the table, and for a placo / pinocchio model that loads without mesh files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from iim_lerobot.kinematics import frames as F

URDF_PATH = Path(__file__).with_name("dual_gen3.urdf")

# Collision radius (m) of each link's cylinder, in LINK_NAMES order; roughly the Gen3 actuator housings.
LINK_RADII: tuple[float, ...] = (0.050, 0.048, 0.045, 0.040, 0.036, 0.036, 0.036)
# Gripper body (Robotiq 2F-85 with open fingers) as a box in the TCP frame: x along the closing axis.
GRIPPER_BOX_SIZE = (0.095, 0.065, 0.16)
GRIPPER_BOX_CENTRE_Z = -0.07  # m in the TCP frame: from the flange (-0.15) to 1 cm beyond the TCP


def _num(v: float) -> str:
    """Stable, compact number formatting (no '-0', 10 significant digits) so the file diff stays clean."""
    v = float(v)
    if abs(v) < 1e-12:
        v = 0.0
    return f"{v:.10g}"


def _vec(v: np.ndarray | tuple[float, ...]) -> str:
    return " ".join(_num(x) for x in v)


def _matrix_rpy(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to URDF rpy (inverse of ``frames.rpy_matrix``)."""
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    if abs(np.cos(pitch)) > 1e-9:
        roll = np.arctan2(R[2, 1], R[2, 2])
        yaw = np.arctan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: put everything in yaw
        roll = 0.0
        yaw = np.arctan2(-R[0, 1], R[1, 1])
    return np.array([roll, pitch, yaw])


def _z_to(d: np.ndarray) -> np.ndarray:
    """rpy of a frame whose z axis is along d (a URDF cylinder's axis is its z)."""
    z = d / np.linalg.norm(d)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return _matrix_rpy(np.column_stack([x, y, z]))


def _origin(xyz: np.ndarray | tuple[float, ...], rpy: np.ndarray | tuple[float, ...]) -> str:
    return f'<origin xyz="{_vec(xyz)}" rpy="{_vec(rpy)}"/>'


def _inertial(
    mass: float, xyz: np.ndarray, rpy: np.ndarray, diag: tuple[float, float, float], ind: str
) -> str:
    ixx, iyy, izz = diag
    return (
        f"{ind}<inertial>\n"
        f"{ind}  {_origin(xyz, rpy)}\n"
        f'{ind}  <mass value="{_num(mass)}"/>\n'
        f'{ind}  <inertia ixx="{_num(ixx)}" ixy="0" ixz="0" iyy="{_num(iyy)}" iyz="0" izz="{_num(izz)}"/>\n'
        f"{ind}</inertial>\n"
    )


def _shape(kind: str, geometry: str, xyz: np.ndarray, rpy: np.ndarray, ind: str) -> str:
    return (
        f"{ind}<{kind}>\n{ind}  {_origin(xyz, rpy)}\n{ind}  <geometry>{geometry}</geometry>\n{ind}</{kind}>\n"
    )


def _cylinder_link(name: str, seg_end: np.ndarray, radius: float, mass: float) -> str:
    """A link whose body is a cylinder from its origin to its child joint (``seg_end``)."""
    length = float(np.linalg.norm(seg_end))
    centre = seg_end / 2
    rpy = _z_to(seg_end)
    geom = f'<cylinder radius="{_num(radius)}" length="{_num(length)}"/>'
    ixx = mass * (3 * radius**2 + length**2) / 12
    izz = mass * radius**2 / 2
    ind = "    "
    return (
        f'  <link name="{name}">\n'
        + _inertial(mass, centre, rpy, (ixx, ixx, izz), ind)
        + _shape("visual", geom, centre, rpy, ind)
        + _shape("collision", geom, centre, rpy, ind)
        + "  </link>\n"
    )


def _tcp_link(name: str) -> str:
    """The TCP link carries the gripper body: a box reaching back to the flange."""
    sx, sy, sz = GRIPPER_BOX_SIZE
    centre = np.array([0.0, 0.0, GRIPPER_BOX_CENTRE_Z])
    zero = np.zeros(3)
    geom = f'<box size="{_vec(GRIPPER_BOX_SIZE)}"/>'
    m = F.GRIPPER_MASS
    diag = (m * (sy**2 + sz**2) / 12, m * (sx**2 + sz**2) / 12, m * (sx**2 + sy**2) / 12)
    ind = "    "
    return (
        f'  <link name="{name}">\n'
        + _inertial(m, centre, zero, diag, ind)
        + _shape("visual", geom, centre, zero, ind)
        + _shape("collision", geom, centre, zero, ind)
        + "  </link>\n"
    )


def _fixed_joint(name: str, parent: str, child: str, xyz: np.ndarray | tuple, rpy: np.ndarray | tuple) -> str:
    return (
        f'  <joint name="{name}" type="fixed">\n'
        f'    <parent link="{parent}"/>\n'
        f'    <child link="{child}"/>\n'
        f"    {_origin(xyz, rpy)}\n"
        f"  </joint>\n"
    )


def _arm(arm: str) -> str:
    p = F.prefixed
    out = [f"  <!-- {arm} arm: Kinova Gen3 6-DoF with a Robotiq 2F-85 -->\n"]
    out.append(
        _fixed_joint(p(arm, "base_mount"), "world", p(arm, F.LINK_NAMES[0]), F.BASE_XYZ[arm], F.BASE_RPY[arm])
    )
    # Each link's cylinder runs from its own origin to the origin of the joint (or flange) that follows it.
    seg_ends = [np.array(xyz) for xyz, _ in F.JOINT_ORIGINS] + [np.array(F.FLANGE_ORIGIN[0])]
    for i, link in enumerate(F.LINK_NAMES):
        out.append(_cylinder_link(p(arm, link), seg_ends[i], LINK_RADII[i], F.LINK_MASSES[i]))
    for i, joint in enumerate(F.JOINT_NAMES):
        xyz, rpy = F.JOINT_ORIGINS[i]
        out.append(
            f'  <joint name="{p(arm, joint)}" type="revolute">\n'
            f'    <parent link="{p(arm, F.LINK_NAMES[i])}"/>\n'
            f'    <child link="{p(arm, F.LINK_NAMES[i + 1])}"/>\n'
            f"    {_origin(xyz, rpy)}\n"
            f'    <axis xyz="0 0 1"/>\n'
            f'    <limit lower="{_num(F.JOINT_LOWER[i])}" upper="{_num(F.JOINT_UPPER[i])}" '
            f'effort="{_num(F.EFFORT_LIMITS[i])}" velocity="{_num(F.VELOCITY_LIMITS[i])}"/>\n'
            f"  </joint>\n"
        )
    out.append(f'  <link name="{p(arm, F.FLANGE_LINK)}"/>\n')
    out.append(
        _fixed_joint(
            p(arm, "end_effector"), p(arm, F.LINK_NAMES[-1]), p(arm, F.FLANGE_LINK), *F.FLANGE_ORIGIN
        )
    )
    out.append(_tcp_link(p(arm, F.TCP_LINK)))
    out.append(
        _fixed_joint(
            p(arm, "tcp_joint"),
            p(arm, F.FLANGE_LINK),
            p(arm, F.TCP_LINK),
            (0.0, 0.0, F.TCP_OFFSET),
            (0.0, 0.0, 0.0),
        )
    )
    return "".join(out)


def generate_urdf() -> str:
    """The URDF text of both arms on the table, from ``frames.py`` only."""
    head = (
        '<?xml version="1.0"?>\n'
        "<!-- Generated by iim_lerobot.kinematics.urdf from iim_lerobot/kinematics/frames.py; do not edit.\n"
        "     Regenerate: python -m iim_lerobot.kinematics.urdf -->\n"
        '<robot name="dual_gen3">\n'
        '  <link name="world"/>\n'
    )
    return head + "".join(_arm(arm) for arm in F.ARMS) + "</robot>\n"


def write_urdf(path: Path | str = URDF_PATH) -> Path:
    """Write the generated URDF (the committed ``dual_gen3.urdf`` by default) and return its path."""
    path = Path(path)
    path.write_text(generate_urdf())
    return path


if __name__ == "__main__":
    print(write_urdf())
