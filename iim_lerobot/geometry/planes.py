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
