"""Read-outs of the bag's handle rings and pose from its vertices: each ring's plane and opening, which
ring a gripper aimed at a point hooks, whether the bag stands (``standing_pose``), and where a segment pierces
the film. The world, the expert and the perception share them; the opening rules live here."""

from __future__ import annotations

import numpy as np

from iim_lerobot.kinematics.gripper import FINGER_RADIUS
from iim_lerobot.sim.bag import BagMesh
from iim_lerobot.task.skeleton import BODY, RINGS

RING_MIN_AREA = 8e-4  # m^2 of ring opening on its plane: below this the loop has collapsed flat
# The closed finger enters a loop only where the opening admits it: its path must cross the ring polygon
# at least a finger radius (plus 2 mm) inside the rim. The film is far stiffer than a real bag's 15-20 um,
# so a dropped loop stays propped 1-3 cm open where a real one lies flat; with a 2 mm rule (limp layers
# spread for the finger) a privileged insert-and-lift right after the drop would succeed far more often
# than the paper's DI (4 %). A loop pressed flat (area below RING_MIN_AREA) fails too.
INSERT_MIN_CLEARANCE = FINGER_RADIUS + 0.002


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


STANDING_RING_MIN_Z = 0.10  # m: a standing bag's loop centres are at least this high
BOTTOM_ON_TABLE = 0.06  # m: a standing bag's bottom seam lies this low or lower (its mean height)


def standing_pose(
    vertices: np.ndarray, mesh: BagMesh, min_ring_z: float = STANDING_RING_MIN_Z
) -> tuple[bool, str]:
    """The standing pose, geometrically: the bottom seam on the table (mean z <= 6 cm), the mouth at least
    8 cm above it, both handle rings raised (centre z >= ``min_ring_z``), open (area on their TLS plane at
    least ``RING_MIN_AREA``, and the deepest point of the opening, ``ring_aim_point``, at least
    ``INSERT_MIN_CLEARANCE`` inside the loop) and apart (centres >= 0.10 m apart). Whether
    insert-and-lift then works is decided by executing it."""
    from iim_lerobot.geometry.planes import ring_aim_point

    kp = vertices[mesh.keypoint_vertex]
    bottom_z = vertices[mesh.bottom, 2].mean()
    mouth_z = kp[12, 2]
    if bottom_z > BOTTOM_ON_TABLE:
        return False, f"bottom seam not on the table (mean z {bottom_z:.3f})"
    if mouth_z - bottom_z < 0.08:
        return False, f"mouth not above the bottom (dz {mouth_z - bottom_z:.3f})"
    rings = ring_geometry(vertices, mesh)
    for k, r in rings.items():
        if r["centre"][2] < min_ring_z:
            return False, f"{k} ring low (z {r['centre'][2]:.3f})"
        if r["area"] < RING_MIN_AREA:
            return False, f"{k} ring closed (area {r['area'] * 1e4:.1f} cm^2)"
        _, clearance = ring_aim_point(kp[list(RINGS[k])], r)
        if clearance < INSERT_MIN_CLEARANCE:
            return False, f"{k} ring too narrow at its centre (clearance {clearance * 1000:.0f} mm)"
    if np.linalg.norm(rings["left"]["centre"] - rings["right"]["centre"]) < 0.10:
        return False, "rings interleaved or too close"
    return True, "standing"


def loop_opening(ring: np.ndarray, away_from: np.ndarray | None = None) -> dict:
    """One handle loop's opening from its ring points (N, 3) in loop order: the TLS plane's ``centre`` and
    ``normal``, the ``area`` of the ring polygon on that plane (m^2), the ``aim`` point (the deepest point of
    the opening, ``ring_aim_point``), its ``clearance`` (m from the aim point to the nearest rim edge) and
    the ``finger_room`` a finger of ``FINGER_RADIUS`` has there (clearance minus the radius; negative: the
    finger does not fit)."""
    from iim_lerobot.geometry.planes import fit_ring_plane, ring_aim_point

    plane = fit_ring_plane(ring, away_from=away_from)
    aim, clearance = ring_aim_point(ring, plane)
    return {**plane, "aim": aim, "clearance": clearance, "finger_room": clearance - FINGER_RADIUS}


def layers_tilt(ring: np.ndarray) -> float:
    """Degrees from the horizontal of the line from a loop's back layer to its front layer (the mean of its
    back ring points to the mean of its front ones, ``RING_POINTS`` order): about 0 when the layers stand
    side by side, as on a standing bag, 90 when one lies above the other, as on a bag lying on its front."""
    d = np.asarray(ring[:3], float).mean(axis=0) - np.asarray(ring[3:], float).mean(axis=0)
    return float(np.degrees(np.arcsin(min(1.0, abs(d[2]) / max(np.linalg.norm(d), 1e-12)))))


def loop_openings(vertices: np.ndarray, mesh: BagMesh) -> dict[str, dict]:
    """``loop_opening`` of both handle loops of the bag at ``vertices``, normals away from the body."""
    kp = vertices[mesh.keypoint_vertex]
    body = kp[list(BODY)].mean(axis=0)
    return {
        h: {**loop_opening(kp[list(idx)], away_from=body), "tilt_deg": layers_tilt(kp[list(idx)])}
        for h, idx in RINGS.items()
    }


def footprint_area(vertices: np.ndarray, triangles: np.ndarray, cell: float = 0.002) -> float:
    """Area (m^2) the film covers seen from above: its triangles' union on the table plane, rasterised on
    a grid of ``cell`` m. Divided by the laid-flat area it says how spread (near 1: a flat slab) or bunched
    up (a crumpled lump) the bag lies."""
    import cv2

    xy = np.asarray(vertices, float)[:, :2]
    lo = xy.min(axis=0) - 2 * cell
    size = np.ceil((xy.max(axis=0) + 2 * cell - lo) / cell).astype(int) + 1
    mask = np.zeros((size[1], size[0]), np.uint8)
    fixed = np.round((xy - lo) / cell * 16).astype(np.int32)  # 4 fractional bits
    for t in np.asarray(triangles):
        cv2.fillConvexPoly(mask, fixed[t], 1, shift=4)
    return float(mask.sum()) * cell * cell


def kp_vertices(mesh: BagMesh, ring: str, points: tuple[str, ...]) -> np.ndarray:
    from iim_lerobot.task.skeleton import KEYPOINT_INDEX

    return mesh.keypoint_vertex[[KEYPOINT_INDEX[f"{ring}_ring_{p}"] for p in points]]
