"""Grasp depth from a sparse structure-from-motion cloud of the side views, as the paper estimates it.

The paper reconstructs a sparse cloud from the h = 15 side views of C_left with COLMAP and reads the grasp
height at a grasp point (x, y) as the mean z of the 10 highest points inside a vertical cylinder of 1 cm
radius around it. Here:

* :func:`sparse_cloud` runs pycolmap on the views: SIFT extraction, exhaustive matching with geometric
  verification, then triangulation with the *known* camera poses (``pycolmap.triangulate_points`` on a
  reconstruction built from our calibrations), so no pose is estimated and the cloud is metric, in the
  world frame. Everything COLMAP writes lives in a temporary directory that is removed on return.
* :func:`grasp_depth` applies the paper's cylinder rule and, when the cylinder holds too few points,
  a documented fallback whose name and reason are returned with the number, never a silent guess.

Choices that differ from COLMAP's defaults, and why (measured on the simulated side views, 320 x 240):

* Images are upscaled (``upscale=2``, cubic) before extraction, with the intrinsics scaled to match: at
  the native size the bag covers ~100 x 80 pixels and SIFT finds too few stable features on the print.
* ``peak_threshold`` is lowered from COLMAP's 0.0067 to 0.002 for the same reason (low-contrast print).
* Two-view tracks are kept: with known poses a two-view point is as metric as any, and the cylinder
  rule needs density more than long tracks.
* Points more than 5 mm below the table top (``min_z``; z = 0 is the table surface in the table frame of
  :mod:`iim_lerobot.actions`) are dropped: nothing under the opaque table can be seen, so they are
  mismatches, mostly between repeats of the bag's checker print, and they otherwise end up inside grasp
  cylinders where the top film is sparsely reconstructed (they were the main source of large errors).
* Everything runs on ``num_threads`` threads (default 1) with fixed random seeds, so a run is repeatable.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from iim_lerobot.geometry.camera import CameraCalibration

__all__ = ["GraspDepth", "grasp_depth", "sparse_cloud", "GRASP_RADIUS", "GRASP_TOP_K"]

log = logging.getLogger(__name__)

GRASP_RADIUS = 0.01  # m, the paper's cylinder radius
GRASP_TOP_K = 10  # the paper averages the 10 highest points of the cylinder

METHOD_SFM = "sfm"
METHOD_WIDE = "sfm_wide"
METHOD_NEAREST = "nearest_median"
METHOD_NONE = "none"


# ------------------------------------------------------------------------------------------- inputs


def _check_views(
    images: Sequence[np.ndarray],
    calibrations: Sequence[CameraCalibration],
    masks: Sequence[np.ndarray] | None,
) -> None:
    """Raise a ValueError naming the view and the mismatch for any bad image, calibration or mask."""
    if isinstance(images, np.ndarray) and images.ndim == 4:
        images = list(images)
    if not isinstance(images, Sequence):
        raise ValueError(f"images must be a list of HxWx3 uint8 arrays, got {type(images).__name__}")
    if not isinstance(calibrations, Sequence) or isinstance(calibrations, CameraCalibration):
        raise ValueError(
            f"calibrations must be a list of CameraCalibration, got {type(calibrations).__name__}"
        )
    if len(images) != len(calibrations):
        raise ValueError(
            f"images and calibrations must have one entry per view: got {len(images)} images and "
            f"{len(calibrations)} calibrations"
        )
    if len(images) < 2:
        raise ValueError(f"sparse_cloud needs at least 2 views, got {len(images)}")
    names = set()
    for i, (img, cal) in enumerate(zip(images, calibrations, strict=True)):
        if not isinstance(cal, CameraCalibration):
            raise ValueError(f"calibrations[{i}] is missing or not a CameraCalibration: {type(cal).__name__}")
        if img is None:
            raise ValueError(f"images[{i}] (view {cal.name!r}) is missing (None)")
        arr = np.asarray(img)
        want = (cal.height, cal.width, 3)
        if arr.shape != want or arr.dtype != np.uint8:
            raise ValueError(
                f"images[{i}] (view {cal.name!r}) must be a uint8 array of shape {want} to match its "
                f"calibration, got {arr.dtype} array of shape {arr.shape}"
            )
        if cal.K[0, 1] != 0.0:
            raise ValueError(
                f"calibrations[{i}] ({cal.name!r}): COLMAP cameras have no skew, K[0, 1] = {cal.K[0, 1]}"
            )
        if cal.name in names:
            raise ValueError(f"calibrations[{i}]: view name {cal.name!r} appears twice")
        names.add(cal.name)
    if masks is not None:
        if len(masks) != len(images):
            raise ValueError(
                f"masks must have one entry per view: got {len(masks)} masks for {len(images)} views"
            )
        for i, (m, cal) in enumerate(zip(masks, calibrations, strict=True)):
            if m is None:
                raise ValueError(f"masks[{i}] (view {cal.name!r}) is missing (None)")
            arr = np.asarray(m)
            if arr.shape != (cal.height, cal.width):
                raise ValueError(
                    f"masks[{i}] (view {cal.name!r}) must have shape {(cal.height, cal.width)}, "
                    f"got shape {arr.shape}"
                )


def _colmap_model(calibrations: Sequence[CameraCalibration]) -> str:
    """The simplest COLMAP camera model that represents every calibration's OpenCV distortion exactly."""
    if any(c.dist[4] != 0.0 for c in calibrations):
        return "FULL_OPENCV"  # the rational model with k4 = k5 = k6 = 0 is OpenCV's 5-parameter model
    if any(c.has_distortion for c in calibrations):
        return "OPENCV"
    return "PINHOLE"


def _colmap_params(cal: CameraCalibration, model: str, scale: int) -> list[float]:
    """COLMAP parameters of one camera for an image upscaled by ``scale``.

    In continuous pixel coordinates (COLMAP and this project both put the first pixel's centre at 0.5) an
    upscaled image has ``K' = diag(s, s, 1) K``; distortion acts on normalized coordinates and is unchanged.
    """
    fx, fy = cal.K[0, 0] * scale, cal.K[1, 1] * scale
    cx, cy = cal.K[0, 2] * scale, cal.K[1, 2] * scale
    k1, k2, p1, p2, k3 = (float(v) for v in cal.dist)
    if model == "PINHOLE":
        return [fx, fy, cx, cy]
    if model == "OPENCV":
        return [fx, fy, cx, cy, k1, k2, p1, p2]
    return [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]


# ---------------------------------------------------------------------------------------- the cloud


def sparse_cloud(
    images: Sequence[np.ndarray],
    calibrations: Sequence[CameraCalibration],
    masks: Sequence[np.ndarray] | None = None,
    *,
    upscale: int = 2,
    peak_threshold: float = 0.002,
    mask_dilation_px: int = 5,
    two_view_tracks: bool = True,
    min_z: float | None = -0.005,
    num_threads: int = 1,
    seed: int = 0,
    verbose: bool = False,
) -> np.ndarray:
    """Sparse SfM cloud of V calibrated views, triangulated with the known poses.

    Args:
        images: V RGB images, each a uint8 array of shape (height, width, 3) of its calibration.
        calibrations: V calibrations (names must be distinct), ``calibrations[v]`` for ``images[v]``.
        masks: Optional V boolean (height, width) masks (e.g. ``BagWorld.bag_mask``). Features are only
            extracted inside the masks (dilated by ``mask_dilation_px``), and a triangulated point is kept
            only when it projects inside the dilated mask in at least half of the views that see it in
            front of the camera and inside the image, which drops table points matched at the bag's rim.
        upscale: Integer factor the images are enlarged by before SIFT (intrinsics scaled to match).
        peak_threshold: SIFT peak (contrast) threshold.
        mask_dilation_px: Dilation of the masks in native pixels, so features on the silhouette survive.
        two_view_tracks: Keep points seen in only two views.
        min_z: Drop points with world z below this (m); None keeps them. The default is 5 mm under the
            table top of the table frame (see the module docstring).
        num_threads: Threads for extraction, matching and triangulation.
        seed: Random seed of COLMAP's RANSAC and triangulation.
        verbose: Let COLMAP log at INFO level (it is silenced to errors otherwise).

    Returns:
        (M, 3) float64 world points; (0, 3) when nothing could be matched and triangulated.

    Raises:
        ValueError: naming the view for a missing image, an image whose shape differs from its
            calibration's size, a mask of the wrong shape, or a number of images other than of calibrations.
    """
    _check_views(images, calibrations, masks)
    if isinstance(upscale, bool) or not isinstance(upscale, int) or upscale < 1:
        raise ValueError(f"upscale must be a positive int, got {upscale!r}")
    import pycolmap  # local import: the rest of the package works without loading COLMAP

    cals = list(calibrations)
    model = _colmap_model(cals)
    dilated = None
    if masks is not None:
        kernel = np.ones((2 * mask_dilation_px + 1,) * 2, np.uint8) if mask_dilation_px > 0 else None
        dilated = [
            (
                cv2.dilate(np.asarray(m, dtype=np.uint8), kernel)
                if kernel is not None
                else np.asarray(m, np.uint8)
            )
            > 0
            for m in masks
        ]

    old_level = pycolmap.logging.minloglevel
    if not verbose:
        pycolmap.logging.minloglevel = 2  # errors only: COLMAP's INFO log is one line per image and pair
    try:
        with tempfile.TemporaryDirectory(prefix="iim_sfm_") as tmp:
            root = Path(tmp)
            image_dir, mask_dir, out_dir = root / "images", root / "masks", root / "sparse"
            for d in (image_dir, mask_dir, out_dir):
                d.mkdir()
            names = [f"{i:03d}.png" for i in range(len(cals))]  # ids only: view names may hold any character
            for i, (name, img) in enumerate(zip(names, images, strict=True)):
                gray = cv2.cvtColor(np.asarray(img), cv2.COLOR_RGB2GRAY)
                if upscale > 1:
                    gray = cv2.resize(gray, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_CUBIC)
                cv2.imwrite(str(image_dir / name), gray)
                if dilated is not None:
                    m = dilated[i].astype(np.uint8) * 255
                    if upscale > 1:
                        m = cv2.resize(m, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_NEAREST)
                    cv2.imwrite(str(mask_dir / f"{name}.png"), m)  # COLMAP looks for <image name>.png

            database = root / "database.db"
            reader = pycolmap.ImageReaderOptions()
            reader.camera_model = model
            if dilated is not None:
                reader.mask_path = str(mask_dir)
            extraction = pycolmap.FeatureExtractionOptions()
            extraction.num_threads = num_threads
            extraction.use_gpu = False
            extraction.sift.peak_threshold = peak_threshold
            pycolmap.extract_features(
                database,
                image_dir,
                image_names=names,
                camera_mode=pycolmap.CameraMode.PER_IMAGE,
                reader_options=reader,
                extraction_options=extraction,
                device=pycolmap.Device.cpu,
            )
            matching = pycolmap.FeatureMatchingOptions()
            matching.num_threads = num_threads
            matching.use_gpu = False
            verification = pycolmap.TwoViewGeometryOptions()
            verification.ransac.random_seed = seed
            pycolmap.match_exhaustive(
                database,
                matching_options=matching,
                verification_options=verification,
                device=pycolmap.Device.cpu,
            )

            reconstruction = _known_pose_reconstruction(pycolmap, database, names, cals, model, upscale)
            options = pycolmap.IncrementalPipelineOptions()
            options.num_threads = num_threads
            options.random_seed = seed
            options.mapper.num_threads = num_threads
            options.mapper.random_seed = seed
            options.triangulation.random_seed = seed
            options.triangulation.ignore_two_view_tracks = not two_view_tracks
            result = pycolmap.triangulate_points(
                reconstruction, database, image_dir, out_dir, clear_points=True, options=options
            )
            points = np.array([p.xyz for p in result.points3D.values()], dtype=np.float64).reshape(-1, 3)
    finally:
        pycolmap.logging.minloglevel = old_level

    if min_z is not None:
        points = points[points[:, 2] >= min_z]
    if dilated is not None and len(points):
        points = points[_in_masks(points, cals, dilated)]
    log.debug("sparse_cloud: %d points from %d views", len(points), len(cals))
    return points


def _known_pose_reconstruction(
    pycolmap: Any,
    database: Path,
    names: Sequence[str],
    cals: Sequence[CameraCalibration],
    model: str,
    upscale: int,
) -> Any:
    """A reconstruction holding the database's cameras, rigs, frames and images, posed by our calibrations.

    The database ids are reused as they are, so ``triangulate_points`` finds every image where it expects
    it; the intrinsics in the database are overwritten with ours as well, since feature extraction only
    guessed them from the image size.
    """
    by_name = dict(zip(names, cals, strict=True))
    rec = pycolmap.Reconstruction()
    with pycolmap.Database.open(database) as db:
        images = db.read_all_images()
        missing = sorted(set(names) - {im.name for im in images})
        if missing:
            raise RuntimeError(f"COLMAP did not import views {missing}")
        image_of_frame = {im.frame_id: im for im in images}
        if len(image_of_frame) != len(images):  # PER_IMAGE cameras: one trivial rig and frame per image
            raise RuntimeError("COLMAP grouped several views into one frame; expected one frame per view")
        for im in images:
            cam = db.read_camera(im.camera_id)
            cam.params = _colmap_params(by_name[im.name], model, upscale)
            db.update_camera(cam)
            rec.add_camera(cam)
        for rig in db.read_all_rigs():
            rec.add_rig(rig)
        for frame in db.read_all_frames():
            cal = by_name[image_of_frame[frame.frame_id].name]
            # Each view is its own trivial rig, so rig_from_world is the camera's world-to-camera pose.
            frame.rig_from_world = pycolmap.Rigid3d(
                np.hstack([cal.R_camera_world, cal.t_camera_world[:, None]])
            )
            rec.add_frame(frame)
        for im in images:
            rec.add_image(im)
    return rec


def _in_masks(
    points: np.ndarray, cals: Sequence[CameraCalibration], masks: Sequence[np.ndarray]
) -> np.ndarray:
    """(M,) bool: the point projects inside the mask in at least half of the views that image it."""
    inside = np.zeros(len(points), dtype=int)
    seen = np.zeros(len(points), dtype=int)
    for cal, mask in zip(cals, masks, strict=True):
        uv, depth = cal.project(points)
        vis = cal.in_image(uv) & (depth > 0)
        seen += vis
        u = np.floor(uv[vis, 0]).astype(int)
        v = np.floor(uv[vis, 1]).astype(int)
        hit = np.zeros(len(points), dtype=bool)
        hit[np.flatnonzero(vis)] = mask[v, u]
        inside += hit
    return (seen > 0) & (2 * inside >= seen)


# ------------------------------------------------------------------------------------- grasp depth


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
        cloud: (M, 3) world points (e.g. :func:`sparse_cloud`); M may be 0.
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
