"""The macro-action vector shared by the env, the expert, the robot and every policy: one source of truth.

One env step executes one whole primitive. The vector is flat float32 of length ``ACTION_DIM``:

====  =========  ==============================================================================
idx   name       meaning
====  =========  ==============================================================================
0     kind       primitive: 0 p1 (right arm), 1 p2 (both arms), 2 end = insert-and-lift,
                 3 knot action 1, 4 knot action 2 (rounded to the nearest integer)
1-3   R          right grasp point in the table frame (m): p1/p2 grasp; end: right ring centre
4     theta_R    right gripper yaw (rad) for top-down grasps
5-7   L          left grasp point (m): p2 grasp; end: left ring centre
8     theta_L    left gripper yaw (rad)
9     place      release point after p1/p2: -1 left, 0 stay, +1 right (rounded)
10-12 goal       3-D goal of the knot action (m)
13-15 n_R        end: insertion direction of the right gripper (unit vector, ring-plane normal
                 pointing from the approach start towards the ring centre)
16-18 n_L        end: insertion direction of the left gripper
====  =========  ==============================================================================

The table frame: origin at the table centre on its surface, x to the robot's right, y away from the
robot, z up. Unused fields are ignored (set them to 0).

``ACTION_LOW`` / ``ACTION_HIGH`` bound every field (the gymnasium action space is built from them): points
lie in the workspace box, angles in [-pi, pi], directions in [-1, 1]^3 (normalised on decode), and the two
rounded fields stop short of the half-integers so that every vector in the box rounds to a valid value.
A vector inside the box is well formed; whether its primitive fits the episode's stage is the env's call.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class Primitive(IntEnum):
    P1 = 0
    P2 = 1
    END = 2
    KNOT1 = 3
    KNOT2 = 4


class PlaceSide(IntEnum):
    LEFT = -1
    STAY = 0
    RIGHT = 1


ACTION_DIM = 19
KIND = 0
R = slice(1, 4)
THETA_R = 4
L = slice(5, 8)
THETA_L = 8
PLACE = 9
GOAL = slice(10, 13)
N_R = slice(13, 16)
N_L = slice(16, 19)

ACTION_NAMES: tuple[str, ...] = (
    "kind",
    "R_x", "R_y", "R_z", "theta_R",
    "L_x", "L_y", "L_z", "theta_L",
    "place",
    "goal_x", "goal_y", "goal_z",
    "nR_x", "nR_y", "nR_z",
    "nL_x", "nL_y", "nL_z",
)  # fmt: skip

# Where the arms may act (table frame, metres): the paper's C_right field (75.4 cm x 56.6 cm round the table's
# centre, which either arm reaches at every yaw: docs/reachability.png) and the reachable heights. Our C_right
# sees further (``task.cameras.TOP_FIELD``); only pixels over this area are grasp candidates.
WORKSPACE_LOW = np.array([-0.377, -0.283, 0.0])
WORKSPACE_HIGH = np.array([0.377, 0.283, 0.70])

# p2's two grasp points must lie at least this far apart (table plane): two 2F-85 jaws cannot close closer.
MIN_GRASP_SEPARATION = 0.03

_PI = float(np.float32(np.pi))  # float32-representable, so a sampled float32 angle never exceeds it
_ROUND_MARGIN = 0.49


def _bounds() -> tuple[np.ndarray, np.ndarray]:
    low = np.zeros(ACTION_DIM, dtype=np.float32)
    high = np.zeros(ACTION_DIM, dtype=np.float32)
    low[KIND], high[KIND] = min(Primitive) - _ROUND_MARGIN, max(Primitive) + _ROUND_MARGIN
    for pt in (R, L, GOAL):
        low[pt], high[pt] = WORKSPACE_LOW, WORKSPACE_HIGH
    for th in (THETA_R, THETA_L):
        low[th], high[th] = -_PI, _PI
    low[PLACE], high[PLACE] = min(PlaceSide) - _ROUND_MARGIN, max(PlaceSide) + _ROUND_MARGIN
    for n in (N_R, N_L):
        low[n], high[n] = -1.0, 1.0
    return low, high


ACTION_LOW, ACTION_HIGH = _bounds()


def _idx(*fields: int | slice) -> tuple[int, ...]:
    out: list[int] = []
    for f in fields:
        out.extend(range(f.start, f.stop) if isinstance(f, slice) else [f])
    return tuple(out)


# The fields each primitive reads; the others are ignored, so a policy's leftovers there do no harm.
USED_FIELDS: dict[Primitive, tuple[int, ...]] = {
    Primitive.P1: _idx(KIND, R, THETA_R, PLACE),
    Primitive.P2: _idx(KIND, R, THETA_R, L, THETA_L, PLACE),
    Primitive.END: _idx(KIND, R, L, N_R, N_L),
    Primitive.KNOT1: _idx(KIND, GOAL),
    Primitive.KNOT2: _idx(KIND, GOAL),
}


@dataclass(frozen=True)
class MacroAction:
    kind: Primitive
    R: np.ndarray
    theta_R: float = 0.0
    L: np.ndarray | None = None
    theta_L: float = 0.0
    place: PlaceSide = PlaceSide.STAY
    goal: np.ndarray | None = None
    n_R: np.ndarray | None = None
    n_L: np.ndarray | None = None

    def grasps(self) -> dict[str, tuple[np.ndarray, float]]:
        """Arm -> (grasp point, yaw) of a pick-and-place: what ``BagWorld.pick_and_place`` takes."""
        out = {"right": (self.R, self.theta_R)}
        if self.kind is Primitive.P2:
            out["left"] = (self.L, self.theta_L)
        return out

    def rings(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Arm -> (ring aim point, insertion direction) of the end step: what ``insert_and_lift`` takes."""
        return {"right": (self.R, self.n_R), "left": (self.L, self.n_L)}


def encode(a: MacroAction) -> np.ndarray:
    v = np.zeros(ACTION_DIM, dtype=np.float32)
    v[KIND] = int(a.kind)
    v[R] = a.R
    v[THETA_R] = a.theta_R
    if a.L is not None:
        v[L] = a.L
    v[THETA_L] = a.theta_L
    v[PLACE] = int(a.place)
    if a.goal is not None:
        v[GOAL] = a.goal
    if a.n_R is not None:
        v[N_R] = a.n_R
    if a.n_L is not None:
        v[N_L] = a.n_L
    return v


def _check_point(name: str, p: np.ndarray) -> None:
    if np.any(p < WORKSPACE_LOW - 1e-6) or np.any(p > WORKSPACE_HIGH + 1e-6):
        raise ValueError(
            f"action field {name}={np.round(p, 4).tolist()} is outside the table workspace "
            f"{WORKSPACE_LOW.tolist()}..{WORKSPACE_HIGH.tolist()} (m)"
        )


def decode(vec: np.ndarray) -> MacroAction:
    """Validate and decode a flat action vector; errors name the field that is wrong."""
    v = np.asarray(vec, dtype=np.float64).reshape(-1) if np.ndim(vec) else None
    if v is None or v.shape != (ACTION_DIM,):
        raise ValueError(f"action must be a flat vector of length {ACTION_DIM}, got shape {np.shape(vec)}")
    bad = [ACTION_NAMES[i] for i in np.flatnonzero(~np.isfinite(v))]
    if bad:
        raise ValueError(f"action fields {bad} are not finite")
    k = int(round(v[KIND]))
    if k not in {p.value for p in Primitive}:
        raise ValueError(f"action field kind={v[KIND]} is not one of {[p.value for p in Primitive]}")
    tol = 1e-5
    for i in USED_FIELDS[Primitive(k)]:
        if ACTION_NAMES[i][:2] in ("R_", "L_", "go"):
            continue  # points get the workspace message below, which names the whole point
        if not ACTION_LOW[i] - tol <= v[i] <= ACTION_HIGH[i] + tol:
            raise ValueError(
                f"action field {ACTION_NAMES[i]}={v[i]:.4g} is outside its range "
                f"[{ACTION_LOW[i]:.4g}, {ACTION_HIGH[i]:.4g}]"
            )
    kind = Primitive(k)
    place = int(round(v[PLACE])) if PLACE in USED_FIELDS[kind] else int(PlaceSide.STAY)
    a = MacroAction(
        kind=kind,
        R=v[R].copy(),
        theta_R=float(v[THETA_R]),
        L=v[L].copy(),
        theta_L=float(v[THETA_L]),
        place=PlaceSide(place),
        goal=v[GOAL].copy(),
        n_R=v[N_R].copy(),
        n_L=v[N_L].copy(),
    )
    if kind in (Primitive.P1, Primitive.P2, Primitive.END):
        _check_point("R", a.R)
    if kind in (Primitive.P2, Primitive.END):
        _check_point("L", a.L)
    if kind in (Primitive.KNOT1, Primitive.KNOT2):
        _check_point("goal", a.goal)
    if kind is Primitive.END:
        normals = {}
        for name, n in (("n_R", a.n_R), ("n_L", a.n_L)):
            norm = float(np.linalg.norm(n))
            # Only the direction matters; a vector this short has no reliable direction.
            if norm < 1e-3:
                raise ValueError(
                    f"action field {name}={np.round(n, 4).tolist()} has no direction (norm {norm:.2g})"
                )
            normals[name] = n / norm
        a = MacroAction(**{**a.__dict__, **normals})
    return a
