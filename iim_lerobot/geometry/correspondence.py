"""Cross-view keypoint correspondence for view-canonical detections, then the 3-D skeleton.

The keypoint detector is trained on PBPose labels that are *view-canonical* (see
:mod:`iim_lerobot.perception.pbpose`): in every image the "left" ring / side / corner are the ones on the
image's left and the "front" points lie on the film layer facing the camera. Across the side views, label
``i`` therefore names one of up to four physical points: view ``v``'s labels are the bag's own ones
permuted by one of the bag's symmetries ``s_v`` (``SYMMETRY_NAMES``: identity, left_right, front_back,
both; the index permutations are :data:`iim_lerobot.task.skeleton.SYMMETRY_PERMUTATIONS`). Triangulating them
as they come mixes the two handles. :func:`skeleton_from_detections` finds, for every view, the
relabelling ``g_v`` that makes all views agree, and triangulates the relabelled keypoints with the robust,
confidence-weighted :func:`iim_lerobot.geometry.triangulation.triangulate_points`.

Algorithm
---------
The symmetry group is Z2 x Z2 and composing two symmetries is XOR of their ``SYMMETRY_NAMES`` indices, so
views ``a`` and ``b`` agree exactly when ``g_a ^ g_b`` equals their relative relabelling. Finding the
``g_v`` is a group synchronisation problem, solved in two stages:

1. **Pairwise costs, then synchronisation.** For every pair of views and each of the 4 relative
   relabellings ``q``, every keypoint is triangulated from the two views (linear DLT) and its reprojection
   error, truncated at ``match_threshold_px``, is averaged (confidence-weighted) into ``C[a, b, q]``. The
   assignment minimising ``sum_{a<b} W_ab C[a, b, g_a ^ g_b]`` (``W_ab``: the pair's common keypoints) is
   found by iterated conditional modes started from every view as the reference (that view fixed, every
   other view at its best relative relabelling to it); the lowest total wins. Pairwise evidence uses all
   views symmetrically, so one wrong or missing view cannot decide the frame, and all 105 pairs x 4
   relabellings of 15 views are one batched SVD.
2. **Leave-one-out refinement.** Two-view points only test epipolar consistency. Each view's relabelling is
   then re-chosen (up to ``refine_sweeps`` Gauss-Seidel sweeps) by its truncated reprojection error
   against the points triangulated from *all other* views (a DLT re-weighted twice to drop observations
   that disagree), which a wrong choice cannot hide from.

Outlier views (the detector latched onto the wrong thing) need no special case: they cost the truncated
maximum whichever relabelling they get, and the final robust triangulation rejects them point by point;
a view most of whose observations were rejected is reported in ``outlier_views``.

Front-layer points. ``mouth_centre`` and ``body_centre`` lie on the front film away from any seam; their
front/back mirror is the same point of the back film, which is no keypoint (``FRONT_LAYER_POINTS``). A
view whose relabelling includes ``front_back`` saw the *back* film's point under that label, so it is
triangulated as a separate slot and returned in ``back_layer_points``; these points are left out of the
pairwise costs (where their correspondence depends on the relabelling being tested).

Output frame (table-frame canonicalisation)
-------------------------------------------
Relabelling every view by the same symmetry gives an equally consistent answer (the bag is
mirror-symmetric), so the result is fixed in the table frame of :mod:`iim_lerobot.task.actions` (x to the
robot's right, y away from the robot, z up; the calibrations must be in that frame, as ``BagWorld``'s
are): the **right** ring is the one whose centre (mean of its triangulated points) has the larger x, the
ring the right arm takes; the **front** layer is the one nearer the robot, i.e. with the smaller mean y of
the front-versus-back paired points (ring ``front_*`` against ``back_*``, and the front-layer points
against their back-film slots). The output's keypoint ``i`` is then ``uv[v, permutations[v, i]]`` in
view ``v``. For a bag lying flat the two layers are stacked in z and the front/back choice, though
deterministic, is close to arbitrary; it does not change the ring point sets, hence not the ring planes.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from iim_lerobot.geometry.camera import CameraCalibration
from iim_lerobot.geometry.triangulation import (
    RingPlane,
    Triangulation,
    _check_inputs,
    _dlt,
    _normalized,
    ring_planes,
    triangulate_points,
)
from iim_lerobot.task.skeleton import (
    FRONT_LAYER_POINTS,
    KEYPOINT_INDEX,
    KEYPOINT_NAMES,
    LEFT_RING,
    NUM_KEYPOINTS,
    RIGHT_RING,
    RING_POINTS,
    SYMMETRY_NAMES,
    SYMMETRY_PERMUTATIONS,
)

__all__ = ["MultiViewSkeleton", "skeleton_from_detections", "relabel", "NUM_SLOTS", "SLOT_NAMES"]

_PERMS = np.array([SYMMETRY_PERMUTATIONS[s] for s in SYMMETRY_NAMES], dtype=int)  # (4, 19)
_FB_BIT = SYMMETRY_NAMES.index("front_back")  # 2: the front/back bit of a symmetry index
_LR = SYMMETRY_NAMES.index("left_right")
NUM_SLOTS = NUM_KEYPOINTS + len(FRONT_LAYER_POINTS)  # 19 keypoints + the back-film front-layer points
_BACK_SLOT = {k: NUM_KEYPOINTS + j for j, k in enumerate(FRONT_LAYER_POINTS)}
SLOT_NAMES: tuple[str, ...] = (
    *KEYPOINT_NAMES,
    *(f"{KEYPOINT_NAMES[k]}_back_layer" for k in FRONT_LAYER_POINTS),
)
_PAIR_POINTS = np.array([i for i in range(NUM_KEYPOINTS) if i not in FRONT_LAYER_POINTS], dtype=int)
# Front/back pairs for the canonical frame: (front slot, back slot) in the 21-slot layout.
_FB_PAIRS = np.array(
    [
        (KEYPOINT_INDEX[f"{ring}_ring_{p}"], KEYPOINT_INDEX[f"{ring}_ring_{p.replace('front', 'back')}"])
        for ring in ("left", "right")
        for p in RING_POINTS
        if p.startswith("front")
    ]
    + [(k, _BACK_SLOT[k]) for k in FRONT_LAYER_POINTS],
    dtype=int,
)


@dataclass(frozen=True)
class MultiViewSkeleton:
    """Result of :func:`skeleton_from_detections` for V views (output frame: see the module docstring).

    Attributes:
        points: (19, 3) table-frame keypoints in ``KEYPOINT_NAMES`` order; NaN rows where not ``valid``.
        valid: (19,) True where the keypoint was triangulated (at least 2 agreeing views).
        reprojection_error: (19,) mean pixel reprojection error over the inlier views (NaN if invalid).
        num_views: (19,) inlier views per keypoint.
        inliers: (V, 19) bool, the views each keypoint was triangulated from (in output labels).
        status: (19,) ``"ok"`` or why the keypoint is NaN (see ``triangulate_points``).
        symmetry: (V,) int, the relabelling chosen per view, an index into ``SYMMETRY_NAMES``.
        permutations: (V, 19) int, the same as index permutations: output keypoint ``i`` is
            ``uv[v, permutations[v, i]]`` in view ``v``.
        outlier_views: (V,) bool, views with observations most of which the triangulation rejected.
        view_error: (V,) median pixel reprojection error of each view's used observations at the
            triangulated points (inf for a view with none to compare).
        back_layer_points: (2, 3) the back-film counterparts of ``FRONT_LAYER_POINTS`` (``mouth_centre``,
            ``body_centre``), triangulated from the views that saw the back film in front; NaN if fewer
            than 2 did.
        rings: ``ring_planes(points)``: the TLS plane of each handle ring, ``"right"`` being the ring with
            the larger table x.
        triangulation: the :class:`Triangulation` of all ``NUM_SLOTS`` slots (``SLOT_NAMES``: the 19
            keypoints, then the back-layer points), for callers that need its other fields.
        uv: (V, NUM_SLOTS, 2) the relabelled observations that were triangulated (NaN where unused).
        confidence: (V, NUM_SLOTS) their confidences (0 where unused).
    """

    points: np.ndarray
    valid: np.ndarray
    reprojection_error: np.ndarray
    num_views: np.ndarray
    inliers: np.ndarray
    status: tuple[str, ...]
    symmetry: np.ndarray
    permutations: np.ndarray
    outlier_views: np.ndarray
    view_error: np.ndarray
    back_layer_points: np.ndarray
    rings: dict[str, RingPlane]
    triangulation: Triangulation
    uv: np.ndarray
    confidence: np.ndarray

    @property
    def symmetry_names(self) -> tuple[str, ...]:
        """The chosen relabelling of each view by name (``SYMMETRY_NAMES``)."""
        return tuple(SYMMETRY_NAMES[int(s)] for s in self.symmetry)


# ------------------------------------------------------------------------------------------ helpers


def relabel(uv: np.ndarray, confidence: np.ndarray, symmetry: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Relabel V views of 19 keypoints into the ``NUM_SLOTS`` slot layout (``SLOT_NAMES``).

    Args:
        uv: (V, 19, 2) keypoints of each view in its own (view-canonical) labels.
        confidence: (V, 19).
        symmetry: V indices into ``SYMMETRY_NAMES``; view ``v`` is relabelled by ``SYMMETRY_PERMUTATIONS``
            of ``symmetry[v]``, and where that includes ``front_back`` its front-layer points go to their
            back-layer slots.

    Returns:
        ``(uv_slots, confidence_slots)`` of shapes (V, NUM_SLOTS, 2) and (V, NUM_SLOTS); unused slots
        hold NaN and confidence 0.
    """
    uv = np.asarray(uv, dtype=np.float64)
    conf = np.asarray(confidence, dtype=np.float64)
    sym = np.asarray(symmetry, dtype=int)
    V = uv.shape[0]
    if uv.shape != (V, NUM_KEYPOINTS, 2) or conf.shape != (V, NUM_KEYPOINTS) or sym.shape != (V,):
        raise ValueError(
            f"relabel: uv must be (V, {NUM_KEYPOINTS}, 2), confidence (V, {NUM_KEYPOINTS}) and symmetry "
            f"(V,); got {uv.shape}, {conf.shape} and {sym.shape}"
        )
    if np.any((sym < 0) | (sym >= len(SYMMETRY_NAMES))):
        v = int(np.flatnonzero((sym < 0) | (sym >= len(SYMMETRY_NAMES)))[0])
        raise ValueError(f"relabel: symmetry[{v}] = {sym[v]} is not an index into {SYMMETRY_NAMES}")
    out_uv = np.full((V, NUM_SLOTS, 2), np.nan)
    out_c = np.zeros((V, NUM_SLOTS))
    perm = _PERMS[sym]  # (V, 19)
    rows = np.arange(V)[:, None]
    out_uv[:, :NUM_KEYPOINTS] = uv[rows, perm]
    out_c[:, :NUM_KEYPOINTS] = conf[rows, perm]
    back = (sym & _FB_BIT) > 0
    for k, slot in _BACK_SLOT.items():
        out_uv[back, slot] = out_uv[back, k]
        out_c[back, slot] = out_c[back, k]
        out_uv[back, k] = np.nan
        out_c[back, k] = 0.0
    return out_uv, out_c


def _residual_px(X: np.ndarray, xn: np.ndarray, Rt: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(..., V, N) approximate pixel error of points X (..., N, 3) against normalized observations xn
    (V, N, 2) of cameras Rt (V, 3, 4) with focal lengths f (V,): the normalized-plane distance times f.
    NaN points, NaN observations and points behind a camera get +inf."""
    Xc = np.einsum("vij,...nj->...vni", Rt[:, :, :3], X) + Rt[:, None, :, 3]  # (..., V, N, 3)
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = Xc[..., :2] / z[..., None]
        e = np.linalg.norm(proj - xn, axis=-1) * f[:, None]
    e[~(z > 0) | ~np.isfinite(e)] = np.inf
    return e


def _robust_dlt(
    xn: np.ndarray, Rt: np.ndarray, f: np.ndarray, w0: np.ndarray, tau: float
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted multi-view DLT of N points, re-weighted twice (at 3 tau, then tau) to drop disagreeing
    observations. xn (V, N, 2), w0 (V, N) -> points (N, 3) (NaN with < 2 views) and residuals (V, N)."""
    w = w0.copy()
    X = np.full((w.shape[1], 3), np.nan)
    for thr in (None, 3.0 * tau, tau):
        if thr is not None:
            r = _residual_px(X, xn, Rt, f)
            w_new = np.where(r < thr, w0, 0.0)
            keep = (w_new > 0).sum(axis=0) >= 2  # never drop a point below two views
            w = np.where(keep[None], w_new, w)
        ok = (w > 0).sum(axis=0) >= 2
        X = np.full((w.shape[1], 3), np.nan)
        if ok.any():
            X[ok] = _dlt(np.swapaxes(xn[:, ok], 0, 1), Rt, w[:, ok].T)
    return X, _residual_px(X, xn, Rt, f)


def _pair_costs(
    xn: np.ndarray, conf: np.ndarray, Rt: np.ndarray, f: np.ndarray, tau: float
) -> tuple[np.ndarray, np.ndarray]:
    """C (V, V, 4): truncated mean two-view reprojection error of each pair under each relative
    relabelling; W (V, V): the pair's weight (common keypoints, confidence-weighted)."""
    V = xn.shape[0]
    pairs = np.array(list(itertools.combinations(range(V), 2)), dtype=int)
    a, b = pairs[:, 0], pairs[:, 1]
    i = np.broadcast_to(_PAIR_POINTS, (len(pairs), 4, len(_PAIR_POINTS)))  # (P, Q, I)
    j = _PERMS[:, _PAIR_POINTS][None].repeat(len(pairs), 0)
    A_, B_ = a[:, None, None], b[:, None, None]
    xa, xb = xn[A_, i], xn[B_, j]  # (P, Q, I, 2)
    w = np.minimum(conf[A_, i], conf[B_, j])
    Ra, Rb = Rt[A_], Rt[B_]  # (P, 1, 1, 3, 4)
    rows = np.stack(
        [
            xa[..., 0:1] * Ra[..., 2, :] - Ra[..., 0, :],
            xa[..., 1:2] * Ra[..., 2, :] - Ra[..., 1, :],
            xb[..., 0:1] * Rb[..., 2, :] - Rb[..., 0, :],
            xb[..., 1:2] * Rb[..., 2, :] - Rb[..., 1, :],
        ],
        axis=-2,
    )  # (P, Q, I, 4, 4)
    rows = np.where((w > 0)[..., None, None], rows, np.eye(4))  # unused: any well-posed system
    _, _, vt = np.linalg.svd(rows)
    H = vt[..., -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = H[..., :3] / H[..., 3:4]

    def err(R: np.ndarray, x: np.ndarray, fv: np.ndarray) -> np.ndarray:
        Xc = np.einsum("...ij,...j->...i", R[..., :3], X) + R[..., 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.linalg.norm(Xc[..., :2] / Xc[..., 2:3] - x, axis=-1) * fv
        e[~(Xc[..., 2] > 0) | ~np.isfinite(e)] = np.inf
        return e

    e = 0.5 * (err(Ra, xa, f[A_]) + err(Rb, xb, f[B_]))
    e = np.minimum(e, tau)
    sw = w.sum(axis=-1)  # (P, Q)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.where(sw > 0, (w * e).sum(axis=-1) / sw, tau)
    C = np.full((V, V, 4), tau)
    C[a, b], C[b, a] = c, c
    W = np.zeros((V, V))
    W[a, b] = W[b, a] = sw.max(axis=1)
    return C, W


def _synchronise(C: np.ndarray, W: np.ndarray, sweeps: int = 10) -> np.ndarray:
    """Assignment g (V,) minimising sum_{a<b} W_ab C[a, b, g_a ^ g_b], by ICM from every reference view."""
    V = C.shape[0]
    q = np.arange(4)

    def energy(g: np.ndarray) -> float:
        rel = g[:, None] ^ g[None, :]
        return float(0.5 * (W * np.take_along_axis(C, rel[..., None], axis=2)[..., 0]).sum())

    best_g, best_e = np.zeros(V, dtype=int), np.inf
    for r in range(V):
        g = np.argmin(C[r], axis=1)
        g[r] = 0
        for _ in range(sweeps):
            changed = False
            for v in range(V):
                # cost of every choice x for view v given the others: sum_b W_vb C[v, b, x ^ g_b]
                idx = q[:, None] ^ g[None, :]  # (4, V)
                cost = (W[v][None] * C[v][np.arange(V)[None], idx]).sum(axis=1)
                x = int(np.argmin(cost))
                if cost[x] < cost[g[v]] - 1e-12:
                    g[v], changed = x, True
            if not changed:
                break
        g = g ^ g[0]  # same gauge for every start, so equal solutions compare equal
        e = energy(g)
        if e < best_e - 1e-12:
            best_g, best_e = g.copy(), e
    return best_g


def _slots(xn: np.ndarray, conf: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalized observations and confidences of all views in the slot layout under assignment g."""
    out, c = relabel(xn, conf, g)
    return np.nan_to_num(out), c


def _loo_cost(
    xn: np.ndarray, conf: np.ndarray, Rt: np.ndarray, f: np.ndarray, g: np.ndarray, v: int, tau: float
) -> np.ndarray | None:
    """(4,) truncated mean reprojection error of view v under each relabelling, against the points
    triangulated (robust DLT) from all other views under g; None when nothing can be compared."""
    xs, cs = _slots(xn, conf, g)
    cs_other = cs.copy()
    cs_other[v] = 0.0
    X, _ = _robust_dlt(xs, Rt, f, cs_other, tau)
    costs = np.full(4, np.nan)
    for x in range(4):
        gv = g.copy()
        gv[v] = x
        xv, cv = _slots(xn[v : v + 1], conf[v : v + 1], gv[v : v + 1])
        e = _residual_px(X, xv, Rt[v : v + 1], f[v : v + 1])[0]
        m = (cv[0] > 0) & np.all(np.isfinite(X), axis=1)
        if m.any():
            costs[x] = float((cv[0, m] * np.minimum(e[m], tau)).sum() / cv[0, m].sum())
    return None if np.isnan(costs).any() else costs


def _table_frame(X: np.ndarray) -> int:
    """The global symmetry that puts slots X (NUM_SLOTS, 3) in the table frame convention."""
    G = 0
    with np.errstate(invalid="ignore"):
        cl = np.nanmean(X[list(LEFT_RING)], axis=0)
        cr = np.nanmean(X[list(RIGHT_RING)], axis=0)
    if np.isfinite(cl[0]) and np.isfinite(cr[0]) and cl[0] > cr[0]:
        G |= _LR
    dy = X[_FB_PAIRS[:, 0], 1] - X[_FB_PAIRS[:, 1], 1]
    dy = dy[np.isfinite(dy)]
    if len(dy) and dy.sum() > 0:
        G |= _FB_BIT
    return G


# ------------------------------------------------------------------------------------------- public


def skeleton_from_detections(
    uv: np.ndarray,
    confidence: np.ndarray | None,
    calibrations: Sequence[CameraCalibration],
    *,
    min_confidence: float = 0.0,
    threshold_px: float = 8.0,
    match_threshold_px: float = 12.0,
    refine_sweeps: int = 2,
    refine: bool = True,
) -> MultiViewSkeleton:
    """The 3-D skeleton from view-canonical 2-D keypoints of V calibrated views (see the module docstring).

    Args:
        uv: (V, 19, 2) pixel keypoints per view in its own view-canonical labels (e.g. the detector's
            ``predict_keypoints``). Unused observations (confidence <= ``min_confidence``) may be NaN.
        confidence: (V, 19) non-negative weights (detector confidence, or visibility); None means all 1.
        calibrations: V calibrations in the table frame, ``calibrations[v]`` for ``uv[v]``.
        min_confidence: observations at or below it are not used.
        threshold_px: inlier threshold (pixels) of the final robust triangulation (``triangulate_points``).
            The default suits the trained detector on the 320x240 side views, whose keypoints are off by
            about 15 px on average; exact keypoints do not care.
        match_threshold_px: truncation of the reprojection errors that choose the relabellings; an
            observation this far off counts as plainly wrong, whatever the relabelling.
        refine_sweeps: leave-one-out sweeps over the views after the pairwise synchronisation (0: none).
        refine: refine each final point by pixel reprojection error (``triangulate_points``).

    Returns:
        A :class:`MultiViewSkeleton` in the table-frame canonical labels.

    Raises:
        ValueError: naming the argument, its shape or the view: uv not (V, 19, 2), fewer than 2 views,
            a calibration count other than V or a non-calibration entry, NaN/inf pixels of an observation
            with confidence above ``min_confidence``, a NaN or negative confidence, or a bad threshold.
    """
    uv_arr = np.asarray(uv, dtype=np.float64)
    if uv_arr.ndim != 3 or uv_arr.shape[1:] != (NUM_KEYPOINTS, 2):
        raise ValueError(f"uv must have shape (V, {NUM_KEYPOINTS}, 2), got shape {uv_arr.shape}")
    if uv_arr.shape[0] < 2:
        raise ValueError(f"uv must hold at least 2 views to triangulate, got shape {uv_arr.shape}")
    for name, val in (("threshold_px", threshold_px), ("match_threshold_px", match_threshold_px)):
        if not (np.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {val!r}")
    if int(refine_sweeps) != refine_sweeps or refine_sweeps < 0:
        raise ValueError(f"refine_sweeps must be a non-negative integer, got {refine_sweeps!r}")
    uv_arr, conf, usable = _check_inputs(uv_arr, calibrations, confidence, min_confidence)
    cals = list(calibrations)
    V = uv_arr.shape[0]
    conf = np.where(usable, conf, 0.0)
    tau = float(match_threshold_px)

    Rt = np.stack([np.hstack([c.R_camera_world, c.t_camera_world[:, None]]) for c in cals])  # (V, 3, 4)
    f = np.array([0.5 * (c.K[0, 0] + c.K[1, 1]) for c in cals])
    xn = np.zeros((V, NUM_KEYPOINTS, 2))
    for v, cal in enumerate(cals):
        if usable[v].any():
            xn[v, usable[v]] = _normalized(uv_arr[v, usable[v]], cal)

    # Stage 1: pairwise costs and synchronisation.
    C, W = _pair_costs(xn, conf, Rt, f, tau)
    g = _synchronise(C, W)

    # Stage 2: leave-one-out sweeps, most confident views first.
    order = np.argsort(-conf.sum(axis=1), kind="stable")
    for _ in range(int(refine_sweeps)):
        changed = False
        for v in order:
            costs = _loo_cost(xn, conf, Rt, f, g, int(v), tau)
            if costs is None:
                continue
            x = int(np.argmin(costs))
            if costs[x] < costs[g[v]] - 1e-9:
                g[v], changed = x, True
        if not changed:
            break

    # Table-frame canonical labels: one global relabelling of every view.
    xs, cs = _slots(xn, conf, g)
    X, _ = _robust_dlt(xs, Rt, f, cs, tau)
    g = g ^ _table_frame(X)

    uv_s, conf_s = relabel(uv_arr, conf, g)
    tri = triangulate_points(
        uv_s, cals, conf_s, min_confidence=min_confidence, threshold_px=threshold_px, refine=refine
    )
    n_used = tri.usable.sum(axis=1)
    n_out = tri.outlier_views.sum(axis=1)
    outlier_views = (n_used > 0) & (n_out > 0.5 * n_used)
    view_error = np.full(V, np.inf)
    ok = np.all(np.isfinite(tri.points), axis=1)
    for v, cal in enumerate(cals):
        m = tri.usable[v] & ok
        if m.any():
            proj, _ = cal.project(tri.points[m])
            view_error[v] = float(np.median(np.linalg.norm(proj - uv_s[v, m], axis=1)))
    k = NUM_KEYPOINTS
    points = tri.points[:k].copy()
    return MultiViewSkeleton(
        points=points,
        valid=tri.valid[:k].copy(),
        reprojection_error=tri.reprojection_error[:k].copy(),
        num_views=tri.num_views[:k].copy(),
        inliers=tri.inliers[:, :k].copy(),
        status=tri.status[:k],
        symmetry=g.astype(int),
        permutations=_PERMS[g].copy(),
        outlier_views=outlier_views,
        view_error=view_error,
        back_layer_points=tri.points[k:].copy(),
        rings=ring_planes(points),
        triangulation=tri,
        uv=uv_s,
        confidence=conf_s,
    )
