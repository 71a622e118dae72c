"""Multi-view triangulation of 2D keypoints with known cameras, and the skeleton's ring planes.

The paper lifts the 19 keypoints detected in the side views to 3D with the calibrated cameras and fits a
total-least-squares plane through each handle ring. :func:`triangulate_points` does the lifting in three
stages, each one there for a reason:

1. **Confidence-weighted DLT** on *undistorted, normalized* image coordinates. Normalizing by ``K`` (and
   undoing lens distortion through :meth:`CameraCalibration.backproject`) keeps the linear system well
   conditioned and makes it exact for distortion-free data; each view's two rows are scaled by its
   confidence, so a weak detection pulls less than a sure one.
2. **Outlier views are rejected** by an exhaustive consensus over view pairs: every pair of usable views
   proposes a point (two-view DLT), and the proposal that the most confidence agrees with (reprojection
   error under ``threshold_px`` in pixels, in front of the camera) wins. With at most a few dozen views the
   exhaustive search is cheap and, unlike random sampling, deterministic. A detector that latched onto the
   wrong handle in one view is thus dropped instead of dragging the point by centimetres.
3. **Refinement** of the (weighted) reprojection error in pixels over the inlier views with
   ``scipy.optimize.least_squares``; the DLT minimizes an algebraic error, which is not the error of the
   detections.

Points seen in fewer than two usable views cannot be triangulated: they come back as NaN with
``valid = False`` and a ``status`` saying why; nothing is guessed.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from iim_lerobot.geometry.camera import CameraCalibration
from iim_lerobot.geometry.planes import fit_ring_plane
from iim_lerobot.task.skeleton import BODY, NUM_KEYPOINTS, RINGS

__all__ = [
    "Triangulation",
    "RingPlane",
    "triangulate_points",
    "skeleton_3d",
    "ring_planes",
]

STATUS_OK = "ok"
STATUS_FEW_VIEWS = "fewer than 2 usable views"
STATUS_NO_CONSENSUS = "no 2 views agree within the threshold"


@dataclass(frozen=True)
class Triangulation:
    """Result of :func:`triangulate_points` for N points seen in V views.

    Attributes:
        points: (N, 3) world points; NaN rows where ``valid`` is False.
        reprojection_error: (N,) mean reprojection error in pixels over the inlier views; NaN if invalid.
        inliers: (V, N) bool, the views each point was finally triangulated from.
        usable: (V, N) bool, the views that offered an observation (finite ``uv``, confidence above
            ``min_confidence``) before outlier rejection.
        num_views: (N,) number of inlier views (``inliers.sum(axis=0)``).
        valid: (N,) True where the point was triangulated (at least 2 inlier views).
        status: (N,) ``"ok"`` or the reason the point is NaN.
    """

    points: np.ndarray
    reprojection_error: np.ndarray
    inliers: np.ndarray
    usable: np.ndarray
    num_views: np.ndarray
    valid: np.ndarray
    status: tuple[str, ...]

    @property
    def outlier_views(self) -> np.ndarray:
        """(V, N) bool: views that offered an observation but were rejected as outliers."""
        return self.usable & ~self.inliers


@dataclass(frozen=True)
class RingPlane:
    """TLS plane of one handle ring (see :func:`iim_lerobot.geometry.planes.fit_ring_plane`).

    ``ok`` is False (and the arrays NaN) when fewer than 3 of the ring's points are finite.
    """

    centre: np.ndarray
    normal: np.ndarray
    area: float
    rms: float
    n_points: int
    ok: bool


# ------------------------------------------------------------------------------------------- checks


def _check_inputs(
    uv: np.ndarray,
    calibrations: Sequence[CameraCalibration],
    confidence: np.ndarray | None,
    min_confidence: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate the arguments; return float uv (V, N, 2), confidence (V, N) and the usable mask (V, N)."""
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 3 or uv.shape[2] != 2:
        raise ValueError(f"uv must have shape (V, N, 2), got shape {uv.shape}")
    V, N = uv.shape[:2]
    if V < 1:
        raise ValueError(f"uv must hold at least one view, got shape {uv.shape}")
    if isinstance(calibrations, CameraCalibration) or not isinstance(calibrations, Sequence):
        raise ValueError(
            f"calibrations must be a list of CameraCalibration, got {type(calibrations).__name__}"
        )
    if len(calibrations) != V:
        raise ValueError(
            f"calibrations must hold one CameraCalibration per view of uv: got {len(calibrations)} "
            f"calibrations for uv of shape {uv.shape} (V = {V})"
        )
    for i, cal in enumerate(calibrations):
        if not isinstance(cal, CameraCalibration):
            raise ValueError(
                f"calibrations[{i}] must be a CameraCalibration, got {type(cal).__name__} (missing view?)"
            )
    if confidence is None:
        conf = np.ones((V, N))
    else:
        conf = np.asarray(confidence, dtype=np.float64)
        if conf.shape != (V, N):
            raise ValueError(
                f"confidence must have shape (V, N) = {(V, N)} to match uv, got shape {conf.shape}"
            )
        if not np.all(np.isfinite(conf)):
            bad = np.argwhere(~np.isfinite(conf))[0]
            raise ValueError(
                f"confidence must be finite, got {conf[tuple(bad)]} at (view, point) {tuple(bad)}"
            )
        if np.any(conf < 0):
            bad = np.argwhere(conf < 0)[0]
            raise ValueError(f"confidence must be >= 0, got {conf[tuple(bad)]} at (view, point) {tuple(bad)}")
    usable = conf > min_confidence
    # NaN coordinates are how callers mark "not seen"; they are only allowed where the view is not used.
    finite = np.all(np.isfinite(uv), axis=2)
    bad = usable & ~finite
    if bad.any():
        v, n = np.argwhere(bad)[0]
        what = (
            "confidence is None" if confidence is None else f"confidence {conf[v, n]:.3g} > {min_confidence}"
        )
        raise ValueError(
            f"uv has non-finite values at (view, point) ({v}, {n}) of uv shape {uv.shape} where {what}; "
            f"give such observations confidence 0 ({int(bad.sum())} such entries)"
        )
    return uv, conf, usable


# ---------------------------------------------------------------------------------------- geometry


def _normalized(uv: np.ndarray, cal: CameraCalibration) -> np.ndarray:
    """Undistorted normalized coordinates (x/z, y/z in the camera frame) of pixels (M, 2) of one camera."""
    # backproject inverts K and the distortion exactly; depth 1 puts the point on the plane z = 1.
    return cal.world_to_camera(cal.backproject(uv, np.ones(len(uv))))[:, :2]


def _dlt(xn: np.ndarray, Rt: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Batched weighted DLT.

    Args:
        xn: (B, V, 2) normalized coordinates (anything where ``w`` is 0).
        Rt: (V, 3, 4) world-to-camera matrices.
        w: (B, V) row weights (0 drops a view).

    Returns:
        (B, 3) points (NaN where the homogeneous solution is at infinity).
    """
    xn = np.where(w[..., None] > 0, xn, 0.0)
    r1 = xn[..., 0:1] * Rt[None, :, 2, :] - Rt[None, :, 0, :]  # (B, V, 4)
    r2 = xn[..., 1:2] * Rt[None, :, 2, :] - Rt[None, :, 1, :]
    A = np.concatenate([r1, r2], axis=1) * np.concatenate([w, w], axis=1)[..., None]  # (B, 2V, 4)
    _, _, vt = np.linalg.svd(A)
    X = vt[:, -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = X[:, :3] / X[:, 3:4]
    pts[np.abs(X[:, 3]) < 1e-12] = np.nan
    return pts


def _reproj_errors(points: np.ndarray, uv: np.ndarray, cals: Sequence[CameraCalibration]) -> np.ndarray:
    """(V, M) pixel distance between the projection of points (M, 3) and uv (V, M, 2).

    Points behind a camera (or NaN points) get +inf, so they never count as inliers.
    """
    err = np.full((len(cals), len(points)), np.inf)
    good = np.all(np.isfinite(points), axis=1)
    if not good.any():
        return err
    for v, cal in enumerate(cals):
        proj, depth = cal.project(points[good])
        e = np.linalg.norm(proj - uv[v, good], axis=1)
        e[~(depth > 0) | ~np.isfinite(e)] = np.inf
        err[v, good] = e
    return err


def _refine(X0: np.ndarray, uv: np.ndarray, cals: Sequence[CameraCalibration], w: np.ndarray) -> np.ndarray:
    """Minimize the weighted pixel reprojection error of one point over views with w > 0."""
    views = np.flatnonzero(w > 0)
    sw = np.sqrt(w[views])
    target = uv[views]

    def residuals(X: np.ndarray) -> np.ndarray:
        out = np.empty((len(views), 2))
        for k, v in enumerate(views):
            proj, depth = cals[v].project(X[None])
            # A point pushed behind a camera has no projection; a large constant keeps LM away from it.
            out[k] = proj[0] - target[k] if depth[0] > 0 else 1e6
        return (out * sw[:, None]).ravel()

    # Levenberg-Marquardt needs at least as many residuals (2 per view) as unknowns (3): true from 2 views.
    sol = least_squares(residuals, X0, method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    return sol.x if np.all(np.isfinite(sol.x)) else X0


# ------------------------------------------------------------------------------------------ public


def triangulate_points(
    uv: np.ndarray,
    calibrations: Sequence[CameraCalibration],
    confidence: np.ndarray | None = None,
    *,
    min_confidence: float = 0.0,
    threshold_px: float = 4.0,
    robust: bool = True,
    refine: bool = True,
) -> Triangulation:
    """Triangulate N points observed in V calibrated views.

    Args:
        uv: (V, N, 2) pixel coordinates (continuous, distorted as the camera saw them; see
            :mod:`iim_lerobot.geometry.camera`). Entries of views that are not used (confidence at or below
            ``min_confidence``) may be NaN; anywhere else NaN or inf is an error.
        calibrations: V calibrations, ``calibrations[v]`` for ``uv[v]``.
        confidence: (V, N) non-negative weights (e.g. detector confidence or visibility); None means all 1.
            Observations with ``confidence <= min_confidence`` are ignored.
        min_confidence: Threshold under which (inclusive) an observation is not used.
        threshold_px: Reprojection error (pixels) under which a view counts as an inlier.
        robust: Reject outlier views by consensus over view pairs (only matters from 3 usable views).
        refine: Refine each point by minimizing the weighted pixel reprojection error over its inliers.

    Returns:
        A :class:`Triangulation`; points with fewer than 2 usable or agreeing views are NaN and flagged.

    Raises:
        ValueError: naming the argument and its shape, for a wrong shape, a number of calibrations other
            than V, a non-calibration entry, NaN/inf coordinates of a used observation, or a NaN/negative
            confidence.
    """
    uv, conf, usable = _check_inputs(uv, calibrations, confidence, min_confidence)
    if not threshold_px > 0:
        raise ValueError(f"threshold_px must be > 0, got {threshold_px!r}")
    cals = list(calibrations)
    V, N = usable.shape
    Rt = np.stack([np.hstack([c.R_camera_world, c.t_camera_world[:, None]]) for c in cals])  # (V, 3, 4)

    xn = np.zeros((N, V, 2))
    for v, cal in enumerate(cals):
        idx = np.flatnonzero(usable[v])
        if len(idx):
            xn[idx, v] = _normalized(uv[v, idx], cal)
    w_all = np.where(usable, conf, 0.0).T  # (N, V)

    n_usable = usable.sum(axis=0)
    inliers = usable.copy()
    status = [STATUS_OK] * N
    for n in np.flatnonzero(n_usable < 2):
        status[n] = STATUS_FEW_VIEWS
    inliers[:, n_usable < 2] = False

    # Stage 1: weighted DLT over all usable views.
    points = np.full((N, 3), np.nan)
    todo = np.flatnonzero(n_usable >= 2)
    if len(todo):
        points[todo] = _dlt(xn[todo], Rt, w_all[todo])

    # Stage 2: consensus over view pairs, for points with redundancy to spare.
    if robust:
        for n in np.flatnonzero(n_usable >= 3):
            views = np.flatnonzero(usable[:, n])
            pairs = np.array(list(itertools.combinations(views, 2)))
            w_pair = np.zeros((len(pairs), V))
            w_pair[np.arange(len(pairs)), pairs[:, 0]] = 1.0
            w_pair[np.arange(len(pairs)), pairs[:, 1]] = 1.0
            cand = _dlt(np.broadcast_to(xn[n], (len(pairs), V, 2)), Rt, w_pair)
            uv_n = np.broadcast_to(uv[:, n][:, None, :], (V, len(pairs), 2))
            err = _reproj_errors(cand, uv_n, cals)  # (V, P)
            ok = (err < threshold_px) & usable[:, n][:, None]
            # The pair's own views must agree too (cheirality and the threshold), else it is no proposal.
            ok_pair = ok[pairs[:, 0], np.arange(len(pairs))] & ok[pairs[:, 1], np.arange(len(pairs))]
            support = np.where(ok, conf[:, n][:, None], 0.0).sum(axis=0)
            support[~ok_pair] = -1.0
            # Ties (common with clean data) go to the lowest total inlier error.
            total = np.where(ok, err, 0.0).sum(axis=0)
            best = int(np.lexsort((total, -support))[0])
            if support[best] < 0:
                inliers[:, n] = False
                status[n] = STATUS_NO_CONSENSUS
                points[n] = np.nan
                continue
            inl = ok[:, best]
            points[n] = _dlt(xn[n][None], Rt, np.where(inl, w_all[n], 0.0)[None])[0]
            inliers[:, n] = inl

    # Stage 3: pixel reprojection refinement. The inlier set is re-read at the refined point (a view
    # rejected against a rough pair proposal may agree with the refined one), a few rounds at most.
    for n in np.flatnonzero(inliers.sum(axis=0) >= 2):
        for _ in range(3):
            w = np.where(inliers[:, n], w_all[n], 0.0)
            if refine and np.all(np.isfinite(points[n])):
                points[n] = _refine(points[n], uv[:, n], cals, w)
            if not (robust and n_usable[n] >= 3):
                break
            e = _reproj_errors(points[n][None], uv[:, n][:, None, :], cals)[:, 0]
            grown = usable[:, n] & (e < threshold_px)
            if grown.sum() < 2 or np.array_equal(grown, inliers[:, n]):
                break
            inliers[:, n] = grown
            if not refine:
                points[n] = _dlt(xn[n][None], Rt, np.where(grown, w_all[n], 0.0)[None])[0]

    # Verdict: at least two inlier views in front of their cameras.
    err = _reproj_errors(points, uv, cals)
    inliers &= np.isfinite(err)
    if robust:
        inliers &= err < threshold_px
    num_views = inliers.sum(axis=0)
    valid = num_views >= 2
    for n in np.flatnonzero(~valid):
        if status[n] == STATUS_OK:
            status[n] = STATUS_NO_CONSENSUS
    points[~valid] = np.nan
    inliers[:, ~valid] = False
    num_views = inliers.sum(axis=0)
    with np.errstate(invalid="ignore"):
        mean_err = np.where(inliers, err, 0.0).sum(axis=0) / np.maximum(num_views, 1)
    mean_err[~valid] = np.nan

    return Triangulation(
        points=points,
        reprojection_error=mean_err,
        inliers=inliers,
        usable=usable,
        num_views=num_views,
        valid=valid,
        status=tuple(status),
    )


def skeleton_3d(
    keypoints_views: np.ndarray,
    calibrations: Sequence[CameraCalibration],
    *,
    min_confidence: float = 0.0,
    threshold_px: float = 4.0,
    robust: bool = True,
    refine: bool = True,
) -> Triangulation:
    """Triangulate the 19-keypoint skeleton from V views.

    Args:
        keypoints_views: (V, 19, 3) per view ``x, y, confidence`` (e.g. ``BagWorld.keypoints_2d`` stacked
            over views, where the third column is visibility); see :func:`triangulate_points` for NaN rules.
        calibrations: V calibrations in the same view order.

    Returns:
        The :class:`Triangulation` of the 19 keypoints (in :data:`iim_lerobot.task.skeleton.KEYPOINT_NAMES`
        order).
    """
    kp = np.asarray(keypoints_views, dtype=np.float64)
    if kp.ndim != 3 or kp.shape[1:] != (NUM_KEYPOINTS, 3):
        raise ValueError(
            f"keypoints_views must have shape (V, {NUM_KEYPOINTS}, 3) with x, y, confidence; "
            f"got shape {kp.shape}"
        )
    return triangulate_points(
        kp[..., :2],
        calibrations,
        kp[..., 2],
        min_confidence=min_confidence,
        threshold_px=threshold_px,
        robust=robust,
        refine=refine,
    )


def ring_planes(points19: np.ndarray, away_from: np.ndarray | None = None) -> dict[str, RingPlane]:
    """TLS planes of both handle rings of a 3D skeleton.

    Args:
        points19: (19, 3) keypoints (e.g. ``skeleton_3d(...).points``); NaN rows are left out of the fit.
        away_from: Point the normals should face away from; defaults to the mean of the finite body
            keypoints (the bag body), as ``BagWorld.ring_geometry`` orients the ground truth.

    Returns:
        ``{"left": RingPlane, "right": RingPlane}``; a ring with fewer than 3 finite points has ``ok=False``
        and NaN centre and normal.
    """
    pts = np.asarray(points19, dtype=np.float64)
    if pts.shape != (NUM_KEYPOINTS, 3):
        raise ValueError(f"points19 must have shape ({NUM_KEYPOINTS}, 3), got shape {pts.shape}")
    if away_from is None:
        body = pts[list(BODY)]
        body = body[np.all(np.isfinite(body), axis=1)]
        away = body.mean(axis=0) if len(body) else None
    else:
        away = np.asarray(away_from, dtype=np.float64)
        if away.shape != (3,):
            raise ValueError(f"away_from must have shape (3,), got shape {away.shape}")
    out: dict[str, RingPlane] = {}
    for name, idx in RINGS.items():
        ring = pts[list(idx)]
        ring = ring[np.all(np.isfinite(ring), axis=1)]
        if len(ring) < 3:
            nan3 = np.full(3, np.nan)
            out[name] = RingPlane(nan3, nan3.copy(), float("nan"), float("nan"), len(ring), False)
            continue
        fit = fit_ring_plane(ring, away_from=away)
        out[name] = RingPlane(fit["centre"], fit["normal"], fit["area"], fit["rms"], len(ring), True)
    return out
