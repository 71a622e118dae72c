"""Is a point inside a triangulated film? The generalized winding number, and how far a rigid body pokes out.

The bag's film is a closed surface except for its mouth and handle rims, so the winding number of a point
(the solid angle the surface subtends at it, over 4 pi) is about 1 inside the bag (0.9 at the rest shape's
centre: the open mouth subtends the rest) and about 0 outside; 0.5 is the boundary.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

INSIDE_WINDING = 0.5


def winding_number(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Winding numbers (N,) of ``points`` (N, 3) with respect to the oriented triangles (T, 3) over
    ``vertices`` (V, 3), by the solid angle of each triangle (van Oosterom and Strackee, 1983). The sign of
    the orientation is dropped: the bag's triangles all face one way, whichever that is."""
    p = np.atleast_2d(np.asarray(points, float))
    v = np.asarray(vertices, float)
    a, b, c = (v[triangles[:, i]][None] - p[:, None] for i in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    det = np.einsum("...i,...i", a, np.cross(b, c))
    dot = np.einsum("...i,...i", a, b) * lc + np.einsum("...i,...i", b, c) * la
    dot += np.einsum("...i,...i", c, a) * lb + la * lb * lc
    return np.abs(2.0 * np.arctan2(det, dot).sum(axis=-1) / (4.0 * np.pi))


def outside_depth(
    body_points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray, surface: np.ndarray
) -> float:
    """How far (m) a body pokes out through the film: the largest distance to the film (``surface``, points
    spread over it, e.g. ``sim.bag.layer_surface`` of all triangles; its spacing bounds the error) of the
    ``body_points`` (surface samples of the body) that lie outside it. 0 when every point is inside."""
    pts = np.atleast_2d(np.asarray(body_points, float))
    out = pts[winding_number(pts, vertices, triangles) < INSIDE_WINDING]
    if not len(out):
        return 0.0
    return float(cKDTree(np.asarray(surface, float)).query(out)[0].max())
