"""Total-least-squares ring planes: the paper's insertion direction for each handle ring."""

from __future__ import annotations

import numpy as np


def fit_ring_plane(points: np.ndarray, away_from: np.ndarray | None = None) -> dict:
    """Fit the plane minimising the summed squared orthogonal distances (TLS) through ring points (N, 3).

    Returns ``centre`` (the mean, which lies on the TLS plane), unit ``normal`` (the singular vector of the
    smallest singular value; oriented to point away from ``away_from`` when given), ``area`` (the area of
    the ring polygon, in point order, projected on the plane) and ``rms`` (residual distance).
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
        raise ValueError(f"ring points must have shape (N>=3, 3), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("ring points contain NaN or inf")
    centre = pts.mean(axis=0)
    _, s, vt = np.linalg.svd(pts - centre)
    normal = vt[2]
    if away_from is not None and np.dot(normal, centre - np.asarray(away_from, float)) < 0:
        normal = -normal
    uv = (pts - centre) @ vt[:2].T
    x, y = uv[:, 0], uv[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    return {"centre": centre, "normal": normal, "area": float(area), "rms": float(s[2] / np.sqrt(len(pts)))}


def point_in_polygon(point: np.ndarray, ring: np.ndarray, plane: dict) -> float:
    """Signed clearance (m) of ``point`` inside the ring polygon, both projected on the ring plane:
    positive inside (distance to the nearest rim edge), negative outside."""
    _, _, vt = np.linalg.svd(ring - plane["centre"])
    uv = (ring - plane["centre"]) @ vt[:2].T
    q = (np.asarray(point, float) - plane["centre"]) @ vt[:2].T
    a, b = uv, np.roll(uv, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", q - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
    dist = np.linalg.norm(a + t[:, None] * ab - q, axis=1).min()
    crossings = 0
    for (x1, y1), (x2, y2) in zip(a, b, strict=True):
        if (y1 > q[1]) != (y2 > q[1]) and q[0] < x1 + (q[1] - y1) * (x2 - x1) / (y2 - y1):
            crossings += 1
    return float(dist if crossings % 2 else -dist)


def ring_aim_point(
    ring: np.ndarray,
    plane: dict | None = None,
    grid: int = 24,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, float]:
    """The point of the ring opening farthest from its rim (on the TLS plane) and that clearance (m).

    A crumpled loop is often crescent-shaped, and then its keypoint mean lies outside it; a finger aimed
    at the deepest point of the opening still goes through. Found by a grid search over the polygon's
    bounding box on the plane, refined once around the best cell. With ``bounds`` (low, high corners of a
    box, e.g. the arms' workspace) only points inside the box count; the clearance is -inf when none does."""
    ring = np.asarray(ring, dtype=float)
    plane = fit_ring_plane(ring) if plane is None else plane
    _, _, vt = np.linalg.svd(ring - plane["centre"])
    uv = (ring - plane["centre"]) @ vt[:2].T
    lo, hi = uv.min(axis=0), uv.max(axis=0)

    def allowed(p: np.ndarray) -> bool:
        return bounds is None or bool(np.all((p >= bounds[0]) & (p <= bounds[1])))

    best, best_c = plane["centre"], -np.inf
    if allowed(best):
        best_c = point_in_polygon(best, ring, plane)
    for _ in range(2):
        us, vs = np.linspace(lo[0], hi[0], grid), np.linspace(lo[1], hi[1], grid)
        for u in us:
            for v in vs:
                p = plane["centre"] + u * vt[0] + v * vt[1]
                if not allowed(p):
                    continue
                c = point_in_polygon(p, ring, plane)
                if c > best_c:
                    best, best_c = p, c
        if not np.isfinite(best_c):
            break
        q = (best - plane["centre"]) @ vt[:2].T
        step = (hi - lo) / grid
        lo, hi = q - step, q + step
    return best, float(best_c)
