"""The sparse cloud: :func:`sparse_cloud` runs the SfM stages on the side views and filters the points.

The stages, each a function a reader can follow in :func:`sparse_cloud`:

1. check the inputs (:mod:`.config`);
2. the bag masks, given or from :func:`iim_lerobot.perception.segmentation.segment_side_views`, dilated
   (:func:`_view_masks`);
3. write the views for COLMAP and extract SIFT features (:mod:`.features`);
4. match the view pairs (:mod:`.matching`);
5. triangulate the matches at the known poses (:func:`triangulate`, :mod:`.cameras`);
6. drop points below the table and outside the masks (:func:`filter_points`).

Everything COLMAP writes lives in one temporary directory that is removed on return, error or not.
"""

from __future__ import annotations

import contextlib
import logging
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from iim_lerobot.geometry.camera import CameraCalibration
from iim_lerobot.perception.segmentation import dilate_mask, segment_side_views
from iim_lerobot.perception.sfm.cameras import colmap_model, known_pose_reconstruction
from iim_lerobot.perception.sfm.config import check_options, check_views
from iim_lerobot.perception.sfm.features import PreparedViews, extract_features, prepare_views
from iim_lerobot.perception.sfm.matching import match_views, neighbour_pairs

__all__ = ["sparse_cloud", "triangulate", "filter_points"]

log = logging.getLogger(__name__)


def sparse_cloud(
    images: Sequence[np.ndarray],
    calibrations: Sequence[CameraCalibration],
    masks: Sequence[np.ndarray] | None = None,
    *,
    matching: str = "exhaustive",
    neighbours: int = 4,
    extractor: str = "colmap",
    upscale: int = 2,
    first_octave: int = -1,
    peak_threshold: float = 0.002,
    max_features: int = 8192,
    sift_sigma: float = 1.6,
    epipolar_px: float = 1.5,
    segment: bool = False,
    crop: bool = False,
    mask_dilation_px: int = 5,
    two_view_tracks: bool = True,
    min_z: float | None = -0.005,
    num_threads: int = 1,
    seed: int = 0,
    timings: dict[str, float] | None = None,
    verbose: bool = False,
) -> np.ndarray:
    """Sparse SfM cloud of V calibrated views, triangulated with the known poses.

    The defaults are the exhaustive pipeline (:data:`SFM_EXHAUSTIVE`); ``sparse_cloud(images, cals,
    **SFM_FAST)`` is the fast one (the package docstring, :mod:`iim_lerobot.perception.sfm`, describes both
    and gives their measured figures).

    Args:
        images: V RGB images, each a uint8 array of shape (height, width, 3) of its calibration.
        calibrations: V calibrations (names must be distinct), ``calibrations[v]`` for ``images[v]``.
        masks: Optional V boolean (height, width) masks (e.g. ``BagWorld.bag_mask``). Features are only
            extracted inside the masks (dilated by ``mask_dilation_px``), and a triangulated point is kept
            only when it projects inside the dilated mask in at least half of the views that see it in
            front of the camera and inside the image, which drops table points matched at the bag's rim.
        matching: Which pairs are matched, and how. ``"exhaustive"``: all V (V - 1) / 2 pairs, COLMAP's
            matcher and RANSAC verification. ``"neighbours"``: only the pairs of :func:`neighbour_pairs`,
            the same matcher and verification. ``"epipolar"``: the pairs of :func:`neighbour_pairs`,
            matched along their known epipolar geometry with no RANSAC
            (:func:`~iim_lerobot.perception.sfm.matching.epipolar_match`).
        neighbours: Nearest views each view is paired with, unless ``matching="exhaustive"``.
        extractor: ``"colmap"`` (COLMAP's SIFT) or ``"opencv"`` (OpenCV's SIFT, ~4x faster on one core at
            the same image size, written into COLMAP's database as COLMAP's own features). OpenCV always
            doubles the image first, so ``first_octave`` must stay -1 with it.
        upscale: Integer factor the images are enlarged by before SIFT (intrinsics scaled to match).
        first_octave: COLMAP SIFT's first octave; -1 (COLMAP's default) doubles the image inside SIFT.
        peak_threshold: SIFT peak (contrast) threshold, in COLMAP's units (OpenCV's ``contrastThreshold``
            is 3 times this, see :func:`~iim_lerobot.perception.sfm.features._opencv_features`).
        max_features: Most SIFT features kept per image (COLMAP's ``max_num_features``, OpenCV's
            ``nfeatures``).
        sift_sigma: Blur of the first pyramid level of OpenCV's SIFT, in pixels of the doubled image
            (``extractor="opencv"`` only; OpenCV's and VLFeat's default 1.6). 0.8 makes the smallest
            detected blob the size it has at ``upscale=2`` with 1.6, on a quarter of the pixels: the
            bag's print is a pixel-scale speckle that only such fine features resolve.
        epipolar_px: Largest distance (native pixels) of a candidate match from its epipolar line
            (``matching="epipolar"`` only).
        segment: When ``masks`` is None, use the bag masks of
            :func:`~iim_lerobot.perception.segmentation.segment_side_views` of the images.
        crop: Cut each image to the bounding box of its dilated mask (grown by
            ``features.CROP_MARGIN_PX``) before SIFT, with the principal point moved to match: the same
            features inside the mask, for the pixels of the box only. No effect on a view without a mask
            or with an empty one.
        mask_dilation_px: Dilation of the masks in native pixels, so features on the silhouette survive.
        two_view_tracks: Keep points seen in only two views.
        min_z: Drop points with world z below this (m); None keeps them. The default is 5 mm under the
            table top of the table frame (see the package docstring).
        num_threads: Threads for extraction, matching and triangulation.
        seed: Random seed of COLMAP's RANSAC and triangulation.
        timings: When a dict is given, the wall time in seconds of each stage is written into it under
            ``"segment"`` (with ``segment`` only), ``"prepare"`` (images to disk), ``"sift"``,
            ``"matching"`` (with verification), ``"triangulation"`` (with building the posed
            reconstruction) and ``"total"``, and the number of pairs matched (``"exhaustive"``,
            ``"neighbours"``: attempted; ``"epipolar"``: written) under ``"pairs"``.
        verbose: Let COLMAP log at INFO level (it is silenced to errors otherwise).

    Returns:
        (M, 3) float64 world points; (0, 3) when nothing could be matched and triangulated.

    Raises:
        ValueError: naming the view for a missing image, an image whose shape differs from its
            calibration's size, a mask of the wrong shape, or a number of images other than of calibrations;
            or naming a bad option (``matching``, ``extractor``, ``neighbours``, ``upscale``,
            ``first_octave``, ``max_features``, ``sift_sigma``, ``epipolar_px``).
    """
    t_start = time.perf_counter()
    check_views(images, calibrations, masks)
    check_options(
        matching=matching,
        extractor=extractor,
        upscale=upscale,
        first_octave=first_octave,
        max_features=max_features,
        sift_sigma=sift_sigma,
        epipolar_px=epipolar_px,
    )
    cals = list(calibrations)
    pairs = None if matching == "exhaustive" else neighbour_pairs(cals, neighbours)
    model = colmap_model(cals)
    stage: dict[str, float] = {}
    view_masks = _view_masks(images, masks, segment, mask_dilation_px, stage)

    with _quiet_colmap(verbose), tempfile.TemporaryDirectory(prefix="iim_sfm_") as tmp:
        root = Path(tmp)
        database = root / "database.db"
        with _timed(stage, "prepare"):
            views = prepare_views(root, images, view_masks, crop=crop, upscale=upscale)
        with _timed(stage, "sift"):
            extract_features(
                database,
                views,
                model,
                extractor=extractor,
                peak_threshold=peak_threshold,
                first_octave=first_octave,
                max_features=max_features,
                sift_sigma=sift_sigma,
                num_threads=num_threads,
            )
        with _timed(stage, "matching"):
            stage["pairs"] = match_views(
                database,
                views.names,
                cals,
                pairs,
                matching=matching,
                upscale=upscale,
                offsets=views.offsets,
                epipolar_px=epipolar_px,
                num_threads=num_threads,
                seed=seed,
            )
        with _timed(stage, "triangulation"):
            points = triangulate(
                root,
                database,
                views,
                cals,
                model,
                upscale,
                two_view_tracks,
                num_threads=num_threads,
                seed=seed,
            )

    points = filter_points(points, cals, view_masks, min_z)
    stage["total"] = time.perf_counter() - t_start
    if timings is not None:
        timings.update(stage)
    log.debug("sparse_cloud: %d points from %d views (%s)", len(points), len(cals), stage)
    return points


def _view_masks(
    images: Sequence[np.ndarray],
    masks: Sequence[np.ndarray] | None,
    segment: bool,
    dilation_px: int,
    stage: dict[str, float],
) -> list[np.ndarray] | None:
    """The views' bag masks dilated by ``dilation_px``: the given ones, else (``segment``) the
    segmentation's, timed under ``stage["segment"]``; None when there are none."""
    if masks is not None:
        return [dilate_mask(m, dilation_px) for m in masks]
    if not segment:
        return None
    with _timed(stage, "segment"):
        return segment_side_views(images, dilation_px=dilation_px)


def triangulate(
    root: Path,
    database: Path,
    views: PreparedViews,
    cals: Sequence[CameraCalibration],
    model: str,
    upscale: int,
    two_view_tracks: bool,
    *,
    num_threads: int,
    seed: int,
) -> np.ndarray:
    """(M, 3) world points triangulated from the database's verified matches at the views' known poses."""
    import pycolmap

    reconstruction = known_pose_reconstruction(database, views.names, cals, model, upscale, views.offsets)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = num_threads
    options.random_seed = seed
    options.mapper.num_threads = num_threads
    options.mapper.random_seed = seed
    options.triangulation.random_seed = seed
    options.triangulation.ignore_two_view_tracks = not two_view_tracks
    out_dir = root / "sparse"
    out_dir.mkdir()
    result = pycolmap.triangulate_points(
        reconstruction, database, views.image_dir, out_dir, clear_points=True, options=options
    )
    return np.array([p.xyz for p in result.points3D.values()], dtype=np.float64).reshape(-1, 3)


def filter_points(
    points: np.ndarray,
    cals: Sequence[CameraCalibration],
    masks: Sequence[np.ndarray] | None,
    min_z: float | None,
) -> np.ndarray:
    """The points at or above ``min_z`` (None: all) that, with masks, project inside the masks in at least
    half of the views that see them (:func:`_in_masks`)."""
    if min_z is not None:
        points = points[points[:, 2] >= min_z]
    if masks is not None and len(points):
        points = points[_in_masks(points, cals, masks)]
    return points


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


@contextlib.contextmanager
def _timed(stage: dict[str, float], name: str) -> Iterator[None]:
    """Add the wall time of the block to ``stage[name]`` (seconds)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        stage[name] = stage.get(name, 0.0) + time.perf_counter() - t0


@contextlib.contextmanager
def _quiet_colmap(verbose: bool) -> Iterator[None]:
    """Let COLMAP log errors only (its INFO log is one line per image and pair) unless ``verbose``."""
    import pycolmap

    old_level = pycolmap.logging.minloglevel
    if not verbose:
        pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old_level
