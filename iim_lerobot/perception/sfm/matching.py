"""Matching stage of the SfM: which view pairs are matched, and how.

Three modes (``sparse_cloud(matching=...)``): ``"exhaustive"``, every pair through COLMAP's matcher and
RANSAC verification; ``"neighbours"``, the pairs of :func:`neighbour_pairs` through the same matcher and
verification; ``"epipolar"``, the pairs of :func:`neighbour_pairs` matched along their known epipolar
geometry (:func:`epipolar_match`), with no RANSAC since the geometry is known.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from iim_lerobot.geometry.camera import CameraCalibration

__all__ = ["neighbour_pairs", "match_views", "epipolar_match"]


def neighbour_pairs(calibrations: Sequence[CameraCalibration], k: int) -> list[tuple[int, int]]:
    """The view pairs of neighbour-only matching: each view with the ``k`` views whose viewing directions
    (optical axes) are nearest in angle to its own, as sorted, de-duplicated index pairs ``(i, j)``, i < j.

    The side views all look at one target, so the nearest optical axes are the nearest viewpoints; a pair
    is listed once even when each view is among the other's ``k`` nearest.
    """
    n = len(calibrations)
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"neighbours must be a positive int, got {k!r}")
    axes = np.array([c.R_world_camera[:, 2] for c in calibrations], dtype=np.float64)
    angle = np.arccos(np.clip(axes @ axes.T, -1.0, 1.0))
    np.fill_diagonal(angle, np.inf)
    pairs = set()
    for i in range(n):
        for j in np.argsort(angle[i], kind="stable")[: min(k, n - 1)]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def match_views(
    database: Path,
    names: Sequence[str],
    cals: Sequence[CameraCalibration],
    pairs: Sequence[tuple[int, int]] | None,
    *,
    matching: str,
    upscale: int,
    offsets: Sequence[tuple[int, int]],
    epipolar_px: float,
    num_threads: int,
    seed: int,
) -> int:
    """Match the views whose features are in ``database`` and write the verified pairs into it.

    Args:
        database: The COLMAP database of :func:`~iim_lerobot.perception.sfm.features.extract_features`.
        names: The image names in the database, ``names[v]`` for view v.
        cals: The views' calibrations (native size).
        pairs: The pairs to match (``"neighbours"``, ``"epipolar"``); None for ``"exhaustive"``.
        matching: ``"exhaustive"``, ``"neighbours"`` or ``"epipolar"`` (module docstring).
        upscale: Factor the images were enlarged by before extraction.
        offsets: ``(x0, y0)`` of each view's crop in native pixels.
        epipolar_px: Largest distance (native pixels) of a candidate from its epipolar line (``"epipolar"``).
        num_threads: Threads of COLMAP's matcher.
        seed: Random seed of COLMAP's RANSAC.

    Returns:
        The number of pairs matched: attempted for ``"exhaustive"`` and ``"neighbours"``, written for
        ``"epipolar"``.
    """
    import pycolmap

    if matching == "epipolar":
        return epipolar_match(database, names, cals, pairs, upscale, offsets, epipolar_px)
    matching_options = pycolmap.FeatureMatchingOptions()
    matching_options.num_threads = num_threads
    matching_options.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    if pairs is None:
        pycolmap.match_exhaustive(
            database,
            matching_options=matching_options,
            verification_options=verification,
            device=pycolmap.Device.cpu,
        )
        return len(names) * (len(names) - 1) // 2
    pair_file = database.parent / "pairs.txt"
    pair_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
    pycolmap.match_image_pairs(
        database,
        matching_options=matching_options,
        pairing_options=pycolmap.ImportedPairingOptions(match_list_path=pair_file),
        verification_options=verification,
        device=pycolmap.Device.cpu,
    )
    return len(pairs)


def epipolar_match(
    database: Path,
    names: Sequence[str],
    cals: Sequence[CameraCalibration],
    pairs: Sequence[tuple[int, int]],
    upscale: int,
    offsets: Sequence[tuple[int, int]],
    tolerance_px: float,
    max_ratio: float = 0.8,
    max_distance: float = 0.7,
    min_matches: int = 15,
) -> int:
    """Match the listed view pairs along their known epipolar geometry; write matches and geometries.

    Every keypoint's viewing ray is turned into world coordinates. For a pair (a, b), the planes through
    the baseline (the line through both camera centres) are the epipolar planes: a keypoint of ``a`` and
    one of ``b`` can only see the same point when their rays lie in the same plane, i.e. have the same angle
    ``psi`` about the baseline. A keypoint of ``b`` is a candidate for one of ``a`` when its distance to the
    epipolar line, ``f_b sin(theta_b) |psi_a - psi_b|`` in native pixels (``theta_b``: the angle between
    its ray and the baseline), is at most ``tolerance_px``. The match of a keypoint is its nearest
    candidate by descriptor (the angle between the unit descriptors, as COLMAP's matcher measures it) when

    * the two are each other's nearest candidate (mutual),
    * their distance is at most ``max_distance`` (COLMAP's 0.7), and
    * it passes the ratio test (COLMAP's 0.8) against the nearest *other* descriptor of the whole image,
      on the epipolar line or not. A ratio test among the candidates alone lets through many wrong matches
      on the bag's random speckle print, where a keypoint whose true partner was not detected still has a
      nearest candidate on its line; the whole-image test rejects such undistinctive matches, as COLMAP's.

    Pairs with at least ``min_matches`` matches are written as calibrated two-view geometries whose inliers
    are all the matches: the geometry is known, so there is nothing for RANSAC to estimate.

    Returns:
        The number of pairs written.
    """
    import pycolmap

    with pycolmap.Database.open(database) as db:
        image_id = {im.name: im.image_id for im in db.read_all_images()}
        rays, desc = [], []
        for name, cal, (x0, y0) in zip(names, cals, offsets, strict=True):
            kp = db.read_keypoints(image_id[name])[:, :2].astype(np.float64)
            uv = kp / upscale + np.array([x0, y0], np.float64)
            r = cal.backproject(uv, np.ones(len(uv))) - cal.camera_center if len(uv) else np.zeros((0, 3))
            rays.append(r / np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-12))
            d = db.read_descriptors(image_id[name]).data.astype(np.float32)
            desc.append(d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12))
        written = 0
        for a, b in pairs:
            m = _match_pair(
                rays[a],
                rays[b],
                desc[a],
                desc[b],
                cals[a],
                cals[b],
                tolerance_px,
                max_ratio,
                max_distance,
            )
            if len(m) < min_matches:
                continue
            id_a, id_b = image_id[names[a]], image_id[names[b]]
            db.write_matches(id_a, id_b, m)
            geometry = pycolmap.TwoViewGeometry()
            geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            geometry.inlier_matches = m
            db.write_two_view_geometry(id_a, id_b, geometry)
            written += 1
    return written


def _match_pair(
    rays_a: np.ndarray,
    rays_b: np.ndarray,
    desc_a: np.ndarray,
    desc_b: np.ndarray,
    cal_a: CameraCalibration,
    cal_b: CameraCalibration,
    tolerance_px: float,
    max_ratio: float,
    max_distance: float,
) -> np.ndarray:
    """(M, 2) uint32 keypoint indices of the epipolar-constrained mutual matches of one pair."""
    if len(rays_a) < 2 or len(rays_b) < 2:
        return np.zeros((0, 2), np.uint32)
    x = cal_b.camera_center - cal_a.camera_center
    x = x / np.linalg.norm(x)
    z = cal_a.R_world_camera[:, 2] + cal_b.R_world_camera[:, 2]
    z = z - (z @ x) * x
    z = z / np.linalg.norm(z)
    y = np.cross(z, x)
    psi_a, psi_b = np.arctan2(rays_a @ y, rays_a @ z), np.arctan2(rays_b @ y, rays_b @ z)
    # distance to the epipolar line per unit of psi: f sin(theta), theta the angle of the ray to the baseline
    gain_a = _focal(cal_a) * np.sqrt(np.maximum(1.0 - (rays_a @ x) ** 2, 0.0))
    gain_b = _focal(cal_b) * np.sqrt(np.maximum(1.0 - (rays_b @ x) ** 2, 0.0))
    cos = desc_a @ desc_b.T
    best_b, cos_ab = _nearest_on_line(psi_a, psi_b, gain_b, cos, tolerance_px)
    a = np.flatnonzero(best_b >= 0)
    b = np.unique(best_b[a])  # only these need their own nearest keypoint of a, for the mutual check
    best_a = np.full(len(psi_b), -1, np.int64)
    best_a[b] = _nearest_on_line(psi_b[b], psi_a, gain_a, desc_b[b] @ desc_a.T, tolerance_px)[0]
    a = a[best_a[best_b[a]] == a]
    # the ratio test against the nearest *other* descriptor of the whole image, on the line or not
    cos[a, best_b[a]] = -np.inf
    ref = cos[a].max(axis=1)
    d1 = np.arccos(np.clip(cos_ab[a], -1.0, 1.0))
    d_ref = np.arccos(np.clip(ref, -1.0, 1.0))
    a = a[(d1 <= max_distance) & (d1 < max_ratio * d_ref)]
    return np.column_stack([a, best_b[a]]).astype(np.uint32)


def _focal(cal: CameraCalibration) -> float:
    return float(np.sqrt(cal.K[0, 0] * cal.K[1, 1]))


def _nearest_on_line(
    psi_q: np.ndarray, psi_t: np.ndarray, gain_t: np.ndarray, cos: np.ndarray, tolerance_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """For each query keypoint, the target keypoint within ``tolerance_px`` of its epipolar line with the
    largest descriptor cosine (-1 and -inf where there is none), and that cosine."""
    order = np.argsort(psi_t, kind="stable")
    sorted_psi = psi_t[order]
    band = tolerance_px / max(float(gain_t.min()), 1e-9)  # no candidate lies farther in psi than this
    lo = np.searchsorted(sorted_psi, psi_q - band, "left")
    count = np.searchsorted(sorted_psi, psi_q + band, "right") - lo
    best = np.full(len(psi_q), -1, np.int64)
    best_cos = np.full(len(psi_q), -np.inf, np.float32)
    if count.sum() == 0:
        return best, best_cos
    q = np.repeat(np.arange(len(psi_q)), count)
    start = np.cumsum(count) - count
    t = order[lo[q] + np.arange(len(q)) - start[q]]
    c = np.where(np.abs(psi_q[q] - psi_t[t]) * gain_t[t] <= tolerance_px, cos[q, t], -np.inf)
    rows = np.flatnonzero(count)
    seg_max = np.maximum.reduceat(c, start[rows])
    best_cos[rows] = seg_max
    hit = np.flatnonzero(c == np.repeat(best_cos, count))  # the maxima, in query order
    first = hit[np.r_[True, q[hit][1:] != q[hit][:-1]]]
    found = np.isfinite(best_cos[q[first]])
    best[q[first][found]] = t[first][found]
    best_cos[~(best >= 0)] = -np.inf
    return best, best_cos
