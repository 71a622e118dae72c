"""Measure the 3D perception of the sim bag: keypoint triangulation, ring planes and SfM grasp depth.

Run ``iim-benchmark perception --seeds 5``. Over seeded drops of the white bag it prints:

1. **Triangulation** of the 19 keypoints from the ground-truth 2D keypoints of the 15 side views (the
   visible ones; ``BagWorld.keypoints_2d``), against ``BagWorld.keypoints_3d``: mean 3D error in mm of
   :func:`~iim_lerobot.geometry.triangulation.skeleton_3d` and of ``cv2.triangulatePoints`` on the best two
   views (the visible pair whose rays meet closest to a right angle), and the angle between each ring's
   TLS normal and the normal fitted to the ground-truth ring points. Besides the exact 2D input, the same
   is done with 1 px Gaussian noise, and with that noise plus a fraction of gross outlier views.
2. **SfM grasp depth**: :func:`~iim_lerobot.perception.sfm.sparse_cloud` of the 15 side views (with the
   bag masks) and :func:`~iim_lerobot.perception.sfm.grasp_depth` at random grasp points on the bag top.
   The ground truth is the height of the film's top surface at (x, y): the highest crossing of the
   vertical line with the flex mesh triangles plus the film radius (the film is a 3 mm-radius shell; its
   rendered and physical top lies that far above the mesh). Reported: median and 90th percentile absolute
   error in mm, the fraction of grasps that needed a fallback, and the wall time of one cloud (15 views,
   one thread). ``--film`` also measures the bag with an opaque film, which isolates what the bag's
   translucency does to SfM in the MuJoCo renderer (see the printed note).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections.abc import Sequence

import numpy as np

__all__ = ["surface_height", "sample_grasp_points", "main"]


def surface_height(vertices: np.ndarray, triangles: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Highest z where the vertical line through each (x, y) crosses the triangle mesh; NaN where none.

    Args:
        vertices: (V, 3) mesh vertices.
        triangles: (T, 3) vertex indices.
        xy: (K, 2) query points.

    Returns:
        (K,) heights.
    """
    xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    e1, e2 = (b - a)[:, :2], (c - a)[:, :2]
    det = e1[:, 0] * e2[:, 1] - e2[:, 0] * e1[:, 1]  # (T,), zero for triangles seen edge-on from above
    live = np.abs(det) > 1e-14
    out = np.full(len(xy), np.nan)
    for start in range(0, len(xy), 256):  # chunks keep the (K, T) temporaries small
        q = xy[start : start + 256]
        d = q[:, None, :] - a[None, :, :2]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (d[..., 0] * e2[:, 1] - e2[:, 0] * d[..., 1]) / det
            t = (e1[:, 0] * d[..., 1] - d[..., 0] * e1[:, 1]) / det
        hit = live & (s >= 0) & (t >= 0) & (s + t <= 1)
        z = a[:, 2] + s * (b - a)[:, 2] + t * (c - a)[:, 2]
        z = np.where(hit, z, -np.inf).max(axis=1)
        out[start : start + len(q)] = np.where(np.isfinite(z), z, np.nan)
    return out


def sample_grasp_points(
    vertices: np.ndarray, triangles: np.ndarray, n: int, rng: np.random.Generator, margin: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` random grasp points on the bag top and the mesh height there.

    Points are drawn uniformly over the bag's xy bounding box and kept when the mesh lies under them and
    under the four points ``margin`` away along x and y, so a 1 cm cylinder does not straddle the bag's
    rim (where "the height at (x, y)" is not defined).

    Returns:
        ``(xy, z)`` of shapes (m, 2) and (m,) with m <= n (fewer only when the bag is tiny from above).
    """
    lo, hi = vertices[:, :2].min(axis=0), vertices[:, :2].max(axis=0)
    cand = rng.uniform(lo, hi, size=(max(40 * n, 400), 2))
    z = surface_height(vertices, triangles, cand)
    keep = np.isfinite(z)
    for off in ((margin, 0.0), (-margin, 0.0), (0.0, margin), (0.0, -margin)):
        keep &= np.isfinite(surface_height(vertices, triangles, cand + np.array(off)))
    return cand[keep][:n], z[keep][:n]


# ------------------------------------------------------------------------------------ triangulation


def _best_pair(cals: Sequence, X: np.ndarray, views: np.ndarray) -> tuple[int, int]:
    """The two views whose viewing rays to X meet closest to 90 degrees (the best conditioned pair)."""
    rays = np.array([X - cals[v].camera_center for v in views])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    cos = np.abs(rays @ rays.T)
    np.fill_diagonal(cos, 2.0)
    i, j = np.unravel_index(np.argmin(cos), cos.shape)
    return int(views[i]), int(views[j])


def _opencv_two_view(kp: np.ndarray, cals: Sequence, X_gt: np.ndarray) -> np.ndarray:
    """cv2.triangulatePoints on the best pair of visible views, per keypoint (NaN with < 2 views)."""
    import cv2

    out = np.full((kp.shape[1], 3), np.nan)
    for n in range(kp.shape[1]):
        views = np.flatnonzero(kp[:, n, 2] > 0)
        if len(views) < 2:
            continue
        # The pair is chosen by the geometry of the true point: the most favourable case for OpenCV.
        i, j = _best_pair(cals, X_gt[n], views)
        h = cv2.triangulatePoints(
            cals[i].projection_matrix,
            cals[j].projection_matrix,
            kp[i, n, :2].reshape(2, 1),
            kp[j, n, :2].reshape(2, 1),
        )
        out[n] = h[:3, 0] / h[3, 0]
    return out


def _ring_angles(points: np.ndarray, X_gt: np.ndarray) -> tuple[list[float], int]:
    """Angles (degrees) between estimated ring normals and the normals of the true ring points.

    The truth is fitted to the same ring points that were triangulated (a plane through 4 of the 6 points
    is another plane, whatever the triangulation), so the angle measures the triangulation alone. Rings
    with fewer than 3 triangulated points are left out; the second value counts them.
    """
    from iim_lerobot.geometry.planes import fit_ring_plane
    from iim_lerobot.geometry.triangulation import ring_planes
    from iim_lerobot.task.skeleton import RINGS

    est = ring_planes(points)
    out, skipped = [], 0
    for name, idx in RINGS.items():
        idx = np.array(idx)
        have = idx[np.all(np.isfinite(points[idx]), axis=1)]
        if not est[name].ok or len(have) < 3:
            skipped += 1
            continue
        n_gt = fit_ring_plane(X_gt[have])["normal"]
        cos = min(1.0, abs(float(np.dot(est[name].normal, n_gt))))  # a plane's normal has no sign
        out.append(float(np.degrees(np.arccos(cos))))
    return out, skipped


def measure_triangulation(
    world, seeds: Sequence[int], noise_px: float, outlier_rate: float, rng: np.random.Generator
) -> list[dict]:
    """Rows of the triangulation table, one per input condition."""
    from iim_lerobot.geometry.triangulation import skeleton_3d

    side = [n for n in world.camera_names() if n.startswith("side_")]
    conditions = [("exact 2D", 0.0, 0.0)]
    if noise_px > 0:
        conditions.append((f"{noise_px:g} px noise", noise_px, 0.0))
        if outlier_rate > 0:
            conditions.append((f"{noise_px:g} px + {outlier_rate:.0%} outliers", noise_px, outlier_rate))
    acc = {
        c[0]: {"ours": [], "cv2": [], "ring": [], "invalid": 0, "n": 0, "t": [], "rings_incomplete": 0}
        for c in conditions
    }
    for seed in seeds:
        world.reset(seed)
        if not world.health.ok:
            print(f"  seed {seed}: skipped, unhealthy drop ({world.health.notes})")
            continue
        cals = [world.calibration(n) for n in side]
        kp = np.stack([world.keypoints_2d(n) for n in side]).astype(np.float64)  # (V, 19, 3)
        X_gt = world.keypoints_3d()
        for label, sigma, rate in conditions:
            k = kp.copy()
            vis = k[..., 2] > 0
            if sigma > 0:
                k[..., :2] += np.where(vis[..., None], rng.normal(0.0, sigma, k[..., :2].shape), 0.0)
            if rate > 0:
                bad = vis & (rng.random(vis.shape) < rate)
                # A gross outlier: the detector picked a spot 20-60 px away (another part of the bag).
                ang = rng.uniform(0, 2 * np.pi, bad.sum())
                k[bad, :2] += rng.uniform(20, 60, bad.sum())[:, None] * np.column_stack(
                    [np.cos(ang), np.sin(ang)]
                )
            t0 = time.perf_counter()
            tri = skeleton_3d(k, cals)
            acc[label]["t"].append(time.perf_counter() - t0)
            a = acc[label]
            a["ours"] += list(np.linalg.norm(tri.points[tri.valid] - X_gt[tri.valid], axis=1))
            cv = _opencv_two_view(k, cals, X_gt)
            ok = np.all(np.isfinite(cv), axis=1)
            a["cv2"] += list(np.linalg.norm(cv[ok] - X_gt[ok], axis=1))
            angles, incomplete = _ring_angles(tri.points, X_gt)
            a["ring"] += angles
            a["rings_incomplete"] += incomplete
            a["invalid"] += int((~tri.valid).sum())
            a["n"] += len(tri.valid)
    rows = []
    for label, a in acc.items():
        ours, cv = np.array(a["ours"]) * 1e3, np.array(a["cv2"]) * 1e3
        rows.append(
            {
                "input": label,
                "ours_mean_mm": float(ours.mean()) if len(ours) else float("nan"),
                "ours_max_mm": float(ours.max()) if len(ours) else float("nan"),
                "cv2_mean_mm": float(cv.mean()) if len(cv) else float("nan"),
                "cv2_max_mm": float(cv.max()) if len(cv) else float("nan"),
                "ring_deg_mean": float(np.mean(a["ring"])) if a["ring"] else float("nan"),
                "ring_deg_max": float(np.max(a["ring"])) if a["ring"] else float("nan"),
                "ring_deg_median": float(np.median(a["ring"])) if a["ring"] else float("nan"),
                "not_triangulated": f"{a['invalid']}/{a['n']}",
                "rings_compared": f"{len(a['ring'])}/{len(a['ring']) + a['rings_incomplete']}",
                "ms_per_skeleton": 1e3 * float(np.mean(a["t"])) if a["t"] else float("nan"),
            }
        )
    return rows


# -------------------------------------------------------------------------------------------- SfM


def measure_sfm(world, seeds: Sequence[int], n_grasps: int, rng: np.random.Generator) -> dict:
    """One row of the SfM table for one world (one film)."""
    from iim_lerobot.perception.sfm import grasp_depth, sparse_cloud

    side = [n for n in world.camera_names() if n.startswith("side_")]
    radius = float(world.model.flex_radius[0])
    errors, methods, times, sizes = [], [], [], []
    for seed in seeds:
        world.reset(seed)
        if not world.health.ok:
            print(f"  seed {seed}: skipped, unhealthy drop ({world.health.notes})")
            continue
        images = [world.render(n) for n in side]
        masks = [world.bag_mask(n) for n in side]
        cals = [world.calibration(n) for n in side]
        t0 = time.perf_counter()
        cloud = sparse_cloud(images, cals, masks, num_threads=1)
        times.append(time.perf_counter() - t0)
        sizes.append(len(cloud))
        xy, z_mesh = sample_grasp_points(world.vertices, world.mesh.triangles, n_grasps, rng)
        for q, z in zip(xy, z_mesh + radius, strict=True):
            g = grasp_depth(cloud, q)
            methods.append(g.method)
            errors.append(g.z - z if g.ok else np.nan)
    e = np.abs(np.array(errors)) * 1e3
    m = np.array(methods)
    sfm = m == "sfm"
    fin = np.isfinite(e)
    return {
        "clouds": len(times),
        "points_median": float(np.median(sizes)) if sizes else float("nan"),
        "grasps": len(m),
        "median_mm": float(np.median(e[fin])) if fin.any() else float("nan"),
        "p90_mm": float(np.percentile(e[fin], 90)) if fin.any() else float("nan"),
        "sfm_only_median_mm": float(np.median(e[sfm & fin])) if (sfm & fin).any() else float("nan"),
        "fallback_rate": float(np.mean(~sfm)) if len(m) else float("nan"),
        "no_estimate_rate": float(np.mean(m == "none")) if len(m) else float("nan"),
        "methods": {k: int((m == k).sum()) for k in sorted(set(methods))},
        "seconds_per_cloud": float(np.median(times)) if times else float("nan"),
    }


# ------------------------------------------------------------------------------------------- main


def _table(rows: list[dict], cols: list[tuple[str, str, str]]) -> str:
    """Plain-text table: cols are (key, header, format)."""
    cells = [[h for _, h, _ in cols]]
    for r in rows:
        cells.append([format(r[k], f) if f else str(r[k]) for k, _, f in cols])
    widths = [max(len(row[i]) for row in cells) for i in range(len(cols))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; prints the tables and returns 0."""
    ap = argparse.ArgumentParser(prog="iim-benchmark perception", description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=5, help="number of seeded drops (seeds 0..N-1)")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--grasps", type=int, default=30, help="random grasp points per drop")
    ap.add_argument("--noise", type=float, default=1.0, help="2D noise (px) of the noisy triangulation rows")
    ap.add_argument("--outliers", type=float, default=0.1, help="fraction of gross outlier views")
    ap.add_argument(
        "--film",
        choices=("as-is", "opaque", "both"),
        default="both",
        help="SfM on the white bag as it is (translucent), with an opaque film, or both",
    )
    ap.add_argument("--skip-sfm", action="store_true")
    args = ap.parse_args(argv)

    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from iim_lerobot.sim.variants import VARIANTS
    from iim_lerobot.sim.world import BagWorld

    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    rng = np.random.default_rng(12345)
    white = VARIANTS["white"]
    world = BagWorld(white)
    try:
        print(f"Triangulation of the 19 keypoints, 15 side views, white bag, seeds {seeds}")
        rows = measure_triangulation(world, seeds, args.noise, args.outliers, rng)
        print(
            _table(
                rows,
                [
                    ("input", "2D input", ""),
                    ("ours_mean_mm", "ours mean mm", ".4f"),
                    ("ours_max_mm", "ours max mm", ".4f"),
                    ("cv2_mean_mm", "cv2 best-pair mean mm", ".4f"),
                    ("cv2_max_mm", "cv2 max mm", ".4f"),
                    ("ring_deg_mean", "ring normal err deg", ".3f"),
                    ("ring_deg_median", "median deg", ".3f"),
                    ("ring_deg_max", "max deg", ".3f"),
                    ("rings_compared", "rings compared", ""),
                    ("not_triangulated", "NaN points", ""),
                    ("ms_per_skeleton", "ms/skeleton", ".1f"),
                ],
            )
        )
    finally:
        world.close()

    if args.skip_sfm:
        return 0
    films = ["as-is", "opaque"] if args.film == "both" else [args.film]
    sfm_rows = []
    for film in films:
        params = white if film == "as-is" else dataclasses.replace(white, rgba=(*white.rgba[:3], 1.0))
        w = BagWorld(params)
        try:
            print(f"\nSfM grasp depth, film {film} (alpha {params.rgba[3]:g}), seeds {seeds} ...", flush=True)
            row = measure_sfm(w, seeds, args.grasps, rng)
        finally:
            w.close()
        row["film"] = f"{film} (alpha {params.rgba[3]:g})"
        sfm_rows.append(row)
    print()
    print(
        _table(
            sfm_rows,
            [
                ("film", "film", ""),
                ("clouds", "clouds", ""),
                ("points_median", "points/cloud", ".0f"),
                ("grasps", "grasps", ""),
                ("median_mm", "median |err| mm", ".1f"),
                ("p90_mm", "p90 |err| mm", ".1f"),
                ("sfm_only_median_mm", "median, rule only", ".1f"),
                ("fallback_rate", "fallback rate", ".2f"),
                ("no_estimate_rate", "no estimate", ".2f"),
                ("seconds_per_cloud", "s / 15 views (1 thread)", ".1f"),
            ],
        )
    )
    for row in sfm_rows:
        print(f"  {row['film']}: methods {row['methods']}")
    print(
        "\nNote: with the translucent film the renderer blends the film's layers, so SIFT also matches the\n"
        "print of the layers under the top one; those points lie on the film but below its top, and the\n"
        "cylinder rule reads them as a lower grasp. The opaque row isolates this effect."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
