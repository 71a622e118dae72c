"""Grasp height at a grasp point from a sparse cloud: the paper's cylinder rule and its named fallbacks.

The paper reads the grasp height at (x, y) as the mean z of the 10 highest cloud points inside a vertical
cylinder of 1 cm radius around it. When the cylinder holds too few points, :func:`grasp_depth` takes a
documented fallback whose name and reason are returned with the number, never a silent guess.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GraspDepth", "grasp_depth", "GRASP_RADIUS", "GRASP_TOP_K"]

GRASP_RADIUS = 0.01  # m, the paper's cylinder radius
GRASP_TOP_K = 10  # the paper averages the 10 highest points of the cylinder

METHOD_SFM = "sfm"
METHOD_WIDE = "sfm_wide"
METHOD_NEAREST = "nearest_median"
METHOD_NONE = "none"


@dataclass(frozen=True)
class GraspDepth:
    """Grasp height at one grasp point, with how it was obtained.

    Attributes:
        z: World z of the grasp (m); NaN when there is no estimate.
        n_points: Cloud points the estimate averaged.
        method: ``"sfm"`` (the paper's cylinder rule at the requested radius), ``"sfm_wide"`` (the same
            rule in a wider cylinder), ``"nearest_median"`` (median z of the nearest points) or ``"none"``.
        ok: True when ``z`` is an estimate (any method but ``"none"``).
        message: What was done and why, in words.
        radius: Cylinder radius used (m); for ``"nearest_median"`` the xy distance of the farthest point used.
    """

    z: float
    n_points: int
    method: str
    ok: bool
    message: str
    radius: float

    @property
    def fallback(self) -> bool:
        """True when the paper's rule at the requested radius did not apply."""
        return self.method != METHOD_SFM


def _top_mean(z: np.ndarray, top_k: int) -> tuple[float, int]:
    top = np.sort(z)[-top_k:]
    return float(top.mean()), len(top)


def grasp_depth(
    cloud: np.ndarray,
    xy: np.ndarray,
    radius: float = GRASP_RADIUS,
    top_k: int = GRASP_TOP_K,
    min_points: int = 3,
    *,
    max_radius: float = 0.03,
    radius_step: float = 0.005,
    nearest_k: int = 10,
    max_nearest: float = 0.05,
) -> GraspDepth:
    """Grasp height at ``xy`` from a sparse cloud, by the paper's cylinder rule or a named fallback.

    The rule: take the points within ``radius`` of ``xy`` in the table plane (a vertical cylinder) and
    average the z of the ``top_k`` highest (all of them when fewer). It applies when the cylinder holds at
    least ``min_points`` points (a mean of one or two points is one mismatch away from nonsense). Else,
    in this order:

    1. ``"sfm_wide"``: the same rule in cylinders widened by ``radius_step`` up to ``max_radius``; the first
       one with ``min_points`` points is used.
    2. ``"nearest_median"``: the median z of the ``nearest_k`` points nearest to ``xy`` in the table plane,
       all within ``max_nearest``; the median, because a wider neighbourhood mixes the top layer with the
       film or table around it.
    3. ``"none"``: ``z`` is NaN and ``ok`` False.

    Args:
        cloud: (M, 3) world points (e.g. :func:`~iim_lerobot.perception.sfm.sparse_cloud`); M may be 0.
        xy: (2,) grasp point in the world (table) frame.
        radius: Cylinder radius (m); the paper's 1 cm by default.
        top_k: How many of the highest points to average (the paper's 10).
        min_points: Fewest points in the cylinder for the rule to apply.
        max_radius: Widest cylinder of the first fallback.
        radius_step: Increment of the widened cylinders.
        nearest_k: Points of the nearest-neighbour fallback.
        max_nearest: Farthest xy distance of a point used by the nearest-neighbour fallback.

    Returns:
        A :class:`GraspDepth`; ``method`` and ``message`` say which estimate ``z`` is.
    """
    pts = np.asarray(cloud, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"cloud must have shape (M, 3), got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"cloud must be finite; {int((~np.isfinite(pts).all(axis=1)).sum())} rows are not")
    q = np.asarray(xy, dtype=np.float64)
    if q.shape != (2,) or not np.all(np.isfinite(q)):
        raise ValueError(f"xy must be a finite (2,) grasp point, got {q.tolist()} of shape {q.shape}")
    for name, value in (("radius", radius), ("max_radius", max_radius), ("radius_step", radius_step)):
        if not value > 0:
            raise ValueError(f"{name} must be > 0, got {value!r}")
    if top_k < 1 or min_points < 1 or nearest_k < 1:
        raise ValueError(
            f"top_k, min_points and nearest_k must be >= 1, got {top_k}, {min_points}, {nearest_k}"
        )

    dist = np.hypot(pts[:, 0] - q[0], pts[:, 1] - q[1])
    n_first = int((dist <= radius).sum())
    if n_first >= min_points:
        z, n = _top_mean(pts[dist <= radius, 2], top_k)
        return GraspDepth(
            z,
            n,
            METHOD_SFM,
            True,
            f"mean z of the {n} highest of {n_first} points within {radius * 100:.1f} cm",
            radius,
        )

    r = radius
    while r < max_radius - 1e-12:
        r = min(r + radius_step, max_radius)
        inside = dist <= r
        if inside.sum() >= min_points:
            z, n = _top_mean(pts[inside, 2], top_k)
            return GraspDepth(
                z,
                n,
                METHOD_WIDE,
                True,
                f"fallback: {n_first} < {min_points} points within {radius * 100:.1f} cm; mean z of the {n} "
                f"highest of {int(inside.sum())} points within {r * 100:.1f} cm",
                r,
            )

    near = np.argsort(dist)[:nearest_k]
    near = near[dist[near] <= max_nearest]
    if len(near) >= min_points:
        return GraspDepth(
            float(np.median(pts[near, 2])),
            len(near),
            METHOD_NEAREST,
            True,
            f"fallback: fewer than {min_points} points within {max_radius * 100:.1f} cm; median z of the "
            f"{len(near)} nearest points (all within {dist[near].max() * 100:.1f} cm)",
            float(dist[near].max()),
        )
    return GraspDepth(
        float("nan"),
        0,
        METHOD_NONE,
        False,
        f"no estimate: fewer than {min_points} cloud points within {max_nearest * 100:.1f} cm of the grasp "
        f"point (cloud has {len(pts)} points)",
        float("nan"),
    )
