"""Reachability of the workspace (the top-down image's grasp candidates) by the two arms, and of the
primitives' fixed poses.

Why: the policy may pick any pixel of the top-down image over the workspace as a grasp point, so we must know
which of them the right arm (p1), both arms (p2) or at least one arm can grasp, given the base poses of
``frames.py``. The map is recomputed from the committed URDF, so a moved base shows up here first.

Also checks the other poses the primitives need: the lift and place points of pick-and-place, the
insert-and-lift end pose, and the 15 side-view poses the left arm visits (wrist camera = flange frame).

The numbers and the PNG map are printed and drawn by ``iim-benchmark reachability`` (``iim_experiments``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from iim_lerobot.kinematics import frames as F
from iim_lerobot.kinematics.ik import DualArmKinematics
from iim_lerobot.task.actions import WORKSPACE_HIGH, WORKSPACE_LOW
from iim_lerobot.task.primitives import INSERT_LIFT_HEIGHT, INSERT_SPACING, LIFT_HEIGHT, PLACE_POINTS

GRASP_Z = 0.02  # m, a grasp just above the table (the film lies on it)
YAWS_DEG = (0.0, 45.0, 90.0, 135.0)  # the 2F-85 is symmetric: these four cover yaw in steps of 45 deg
STEP = 0.02  # m, grid spacing
LIFT_Z = LIFT_HEIGHT
PLACE_X = float(PLACE_POINTS[1][0])
INSERT_Z = INSERT_LIFT_HEIGHT


@dataclass
class ReachMap:
    """Boolean maps [yaw, iy, ix] per arm over the grid ``xs`` x ``ys``."""

    xs: np.ndarray
    ys: np.ndarray
    yaws_deg: tuple[float, ...]
    reach: dict[str, np.ndarray]

    def any_yaw(self, arm: str) -> np.ndarray:
        return self.reach[arm].any(axis=0)

    def all_yaws(self, arm: str) -> np.ndarray:
        return self.reach[arm].all(axis=0)

    def fractions(self, per: str = "all") -> dict[str, float]:
        """Fractions of the grid reachable by right, left, both, either; ``per`` 'all' needs every yaw,
        a number (degrees) takes that yaw only."""
        if per == "all":
            r, lft = self.all_yaws("right"), self.all_yaws("left")
        else:
            i = self.yaws_deg.index(float(per))
            r, lft = self.reach["right"][i], self.reach["left"][i]
        return {"right": r.mean(), "left": lft.mean(), "both": (r & lft).mean(), "either": (r | lft).mean()}


def grid(step: float = STEP) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres covering the workspace (x, y of ``WORKSPACE_LOW/HIGH``), edges included."""
    nx = int(round((WORKSPACE_HIGH[0] - WORKSPACE_LOW[0]) / step)) + 1
    ny = int(round((WORKSPACE_HIGH[1] - WORKSPACE_LOW[1]) / step)) + 1
    return np.linspace(WORKSPACE_LOW[0], WORKSPACE_HIGH[0], nx), np.linspace(
        WORKSPACE_LOW[1], WORKSPACE_HIGH[1], ny
    )


def top_down_map(
    kin: DualArmKinematics, step: float = STEP, z: float = GRASP_Z, yaws_deg: tuple[float, ...] = YAWS_DEG
) -> ReachMap:
    """Solve a top-down grasp at every grid cell, arm and yaw. Cells are visited in a serpentine so each
    solve starts from its neighbour's solution (smooth, fast, like a real sweep would be); the other yaws of a
    cell start from its first yaw's solution."""
    xs, ys = grid(step)
    reach = {arm: np.zeros((len(yaws_deg), len(ys), len(xs)), dtype=bool) for arm in F.ARMS}
    yaws = np.radians(yaws_deg)
    for arm in F.ARMS:
        q_prev = None
        for iy, y in enumerate(ys):
            order = range(len(xs)) if iy % 2 == 0 else range(len(xs) - 1, -1, -1)
            for ix in order:
                q_cell = None
                for k, yaw in enumerate(yaws):
                    q = kin.reachable(
                        arm, kin.top_down(xs[ix], y, z, yaw), q_init=q_cell if q_cell is not None else q_prev
                    )
                    reach[arm][k, iy, ix] = q is not None
                    if q is not None and q_cell is None:
                        q_cell = q_prev = q
    return ReachMap(xs, ys, tuple(float(v) for v in yaws_deg), reach)


TILTS_DEG = (0.0, 10.0, 20.0, 30.0, 45.0)


def tilted_down(
    kin: DualArmKinematics, arm: str, xyz: tuple[float, float, float], tilt_deg: float
) -> np.ndarray:
    """A top-down pose (yaw 0) whose tool z is tilted by ``tilt_deg`` away from the arm's base: how a held bag
    may still be lifted when the wrist cannot point straight down that high."""
    T = kin.top_down(*xyz, 0.0)
    d = np.asarray(xyz, dtype=float)[:2] - F.BASE_XYZ[arm][:2]
    d /= np.linalg.norm(d)
    k = np.array([d[1], -d[0], 0.0])  # rotating about k by +t tips the tool z (0, 0, -1) towards +d
    t = np.radians(tilt_deg)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    R = np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K
    T[:3, :3] = R @ T[:3, :3]
    return T


def min_tilt(kin: DualArmKinematics, arm: str, xyz: tuple[float, float, float]) -> float | None:
    """Smallest tilt of ``TILTS_DEG`` that reaches ``xyz``, None when none does."""
    for tilt in TILTS_DEG:
        if kin.reachable(arm, tilted_down(kin, arm, xyz, tilt)) is not None:
            return tilt
    return None


def max_top_down_height(kin: DualArmKinematics, arm: str, x: float, y: float) -> float:
    """Highest TCP z (to 5 mm) of a yaw-0 top-down pose above (x, y), by bisection between 0.02 and 1.0 m."""
    lo, hi = 0.02, 1.0
    if kin.reachable(arm, kin.top_down(x, y, lo, 0.0)) is None:
        return float("nan")
    while hi - lo > 0.005:
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if kin.reachable(arm, kin.top_down(x, y, mid, 0.0)) is not None else (lo, mid)
    return lo


def primitive_poses(kin: DualArmKinematics) -> list[tuple[str, str, str]]:
    """(description, arm, verdict) for the fixed poses of the primitives with the bag at the table centre."""
    rows = []
    for arm in F.ARMS:
        for dx, name in ((-PLACE_X, "left"), (0.0, "stay"), (PLACE_X, "right")):
            t = min_tilt(kin, arm, (dx, 0.0, LIFT_Z))
            verdict = "NO" if t is None else ("yes" if t == 0 else f"tilted {t:g} deg")
            rows.append((f"place '{name}' at lift height ({dx:+.2f}, 0, {LIFT_Z}), tool down", arm, verdict))
        z = max_top_down_height(kin, arm, 0.0, 0.0)
        rows.append((f"highest straight-down TCP above the bag centre: z = {z:.3f} m", arm, "info"))
    side = {"left": -1.0, "right": 1.0}
    for label, dirs in (
        ("tools along +y (away from the robots)", {"left": (0, 1, 0), "right": (0, 1, 0)}),
        ("tools pointing at each other", {"left": (1, 0, 0), "right": (-1, 0, 0)}),
        ("tools pointing outwards", {"left": (-1, 0, 0), "right": (1, 0, 0)}),
    ):
        for arm in F.ARMS:
            T = kin.horizontal((side[arm] * INSERT_SPACING / 2, 0.0, INSERT_Z), dirs[arm])
            ok = kin.reachable(arm, T) is not None
            rows.append((f"insert-and-lift end at z={INSERT_Z}, {label}", arm, "yes" if ok else "NO"))
    return rows


def side_views(kin: DualArmKinematics) -> list[tuple[int, np.ndarray, bool, bool]]:
    """(index, position, pose reachable, position reachable) of the side-view poses for the left arm's wrist
    camera, taken as the flange frame looking at the bag (the Gen3 camera sits in the bracelet)."""
    from iim_lerobot.task.cameras import SIDE_TARGET, side_view_positions

    out = []
    for i, p in enumerate(side_view_positions()):
        T = kin.look_at(p, SIDE_TARGET)
        full = kin.reachable("left", T, frame="flange") is not None
        pos = full or kin.reachable("left", T, position_only=True, frame="flange") is not None
        out.append((i, p, full, pos))
    return out
