"""Grasp depth from a sparse structure-from-motion cloud of the side views, as the paper estimates it.

The paper reconstructs a sparse cloud from the h = 15 side views of C_left with COLMAP and reads the grasp
height at a grasp point (x, y) as the mean z of the 10 highest points inside a vertical cylinder of 1 cm
radius around it. Here:

* :func:`sparse_cloud` runs pycolmap on the views: SIFT extraction, matching with geometric verification,
  then triangulation with the *known* camera poses (``pycolmap.triangulate_points`` on a reconstruction
  built from our calibrations), so no pose is estimated and the cloud is metric, in the world frame.
  Everything COLMAP writes lives in a temporary directory that is removed on return. It has two presets:
  the exhaustive pipeline (:data:`SFM_EXHAUSTIVE`, the defaults) and the fast one (:data:`SFM_FAST`,
  ``sparse_cloud(images, cals, **SFM_FAST)``), below.
* :func:`grasp_depth` applies the paper's cylinder rule and, when the cylinder holds too few points,
  a documented fallback whose name and reason are returned with the number, never a silent guess.

The exhaustive pipeline (``SFM_EXHAUSTIVE``; choices that differ from COLMAP's defaults, and why, measured
on the simulated side views, 320 x 240):

* Images are upscaled (``upscale=2``, cubic) before extraction, with the intrinsics scaled to match: at
  the native size the bag covers ~100 x 80 pixels and SIFT finds too few stable features on the print.
* ``peak_threshold`` is lowered from COLMAP's 0.0067 to 0.002 for the same reason (low-contrast print).
* All V (V - 1) / 2 = 105 pairs are matched by COLMAP and verified by its RANSAC.
* Two-view tracks are kept: with known poses a two-view point is as metric as any, and the cylinder
  rule needs density more than long tracks.
* Points more than 5 mm below the table top (``min_z``; z = 0 is the table surface in the table frame of
  :mod:`iim_lerobot.task.actions`) are dropped: nothing under the opaque table can be seen, so they are
  mismatches, mostly between repeats of the bag's checker print, and they otherwise end up inside grasp
  cylinders where the top film is sparsely reconstructed (they were the main source of large errors).
* Everything runs on ``num_threads`` threads (default 1) with fixed random seeds, so a run is repeatable.

It takes 12-20 s a call on one core, where one IIM decision must take <= 1.5 s. The fast pipeline
(``SFM_FAST``) keeps the known-pose triangulation, the two-view tracks and ``min_z`` and changes the rest:

* **Segmentation and crop** (``segment=True``, ``crop=True``). :func:`segment_side_views` finds the bag by
  its colour against the table's (no ground-truth mask; against ``BagWorld.bag_mask`` on the 16 drops it
  finds 98.6% of the bag's pixels, at least 99.9% in every view once dilated by 5 px, and 99.98% of what
  it finds lies within 3 px of the bag; 98.7%, 99.7% and 100% on 8 drops of the black and grey bags),
  and each view is cut to the bounding box of its mask (~28% of the view) before SIFT, which only keeps
  features inside the (dilated) mask. Most SIFT features of a whole view lie on the table's speckle
  texture: they cost extraction and, quadratically, matching time and add nothing to a grasp on the bag.
  Triangulated points must project into the masks of half the views that see them, as with given masks.
* **OpenCV's SIFT at the native size with a finer first scale** (``extractor="opencv"``, ``upscale=1``,
  ``sift_sigma=0.8``, ``peak_threshold=0.003``). The bag's print is a pixel-scale speckle: what made the
  upscaling necessary is the *smallest blob size*, not the pixels. OpenCV's SIFT doubles the image itself;
  blurring the first level at 0.8 instead of 1.6 of those pixels finds about as many fine blobs on the
  bag as ``upscale=2`` with the default blur (1 100 against 1 200 a view at peak threshold 0.002), on a
  quarter of the pixels, and OpenCV's implementation is ~4x faster than COLMAP's on one core at the same
  size. Keypoints and descriptors go into COLMAP's database in COLMAP's conventions.
* **Neighbour pairs matched along the known epipolar geometry** (``matching="epipolar"``,
  ``neighbours=4``, ``epipolar_px=1.5``): each view is paired with its 4 nearest views by viewing
  direction (:func:`neighbour_pairs`; 34 pairs of the 15 views instead of 105; with COLMAP's SIFT and
  matcher on the upscaled views, 4 neighbours gave errors of 1.0 / 4.0 mm, 6 neighbours 1.1 / 4.0 mm and
  all pairs 1.1 / 3.4 mm, opaque film, median / p90), and a keypoint is matched only with keypoints
  within 1.5 px of its epipolar line, by the mutual nearest descriptor with COLMAP's distance and ratio
  tests (the ratio against the whole image); see :func:`_epipolar_match`. The geometry is known, so no
  RANSAC is run and the matches are written as verified pairs.

Measured on 16 seeded drops (white and red bags, seeds 0-7, rendered by ``BagWorld``), no masks given
(as the policy calls it); grasp points: the 106 handle keypoints visible in the top view; truth: the top
film height there (the mesh's highest crossing plus the film radius); both pipelines on the same views in
one run, one thread, each call timed twice and the lower kept, median over the drops (this project's
2-core machines with the other core busy, so the same call varied by up to ~1.8x between runs):

=================  ==========  ===============================  ======  ==========  ===============
film               pipeline    ms per call                      points  "sfm" rule  error median /
                               (SIFT / matching / triangul.)                        p90 (mm)
=================  ==========  ===============================  ======  ==========  ===============
stock (0.8 alpha)  exhaustive  17 520 (8 480 / 8 680 / 180)     3 640   60%         10.4 / 25.9
stock (0.8 alpha)  fast          412 (171 / 161 / 15)             555   42%         11.0 / 29.8
opaque             exhaustive  17 710 (8 630 / 8 700 / 220)     4 560   82%         1.1 / 3.4
opaque             fast          491 (174 / 216 / 24)           1 150   62%         1.3 / 3.9
=================  ==========  ===============================  ======  ==========  ===============

The fast total also holds the segmentation (11-17 ms) and writing the images (11-22 ms). "sfm rule": the
share of grasps the 1 cm cylinder held enough points for; the others took the first fallback
(``"sfm_wide"``), none needed more. The fast cloud is sparser, so it falls back more often, but its
errors stay those of the exhaustive pipeline (opaque film, rule grasps only: median 0.7 mm, p90 3.4 mm
fast; 1.0 / 3.4 exhaustive). Trade-offs measured on the way (opaque film, same grasps): the fast preset
with ``peak_threshold=0.002`` gives 1 510 points, 70% rule, 1.1 / 4.0 mm at ~0.7 s, and that with 3
neighbours 1.1 / 4.1 mm; capping ``max_features`` at 1 000 costs accuracy (1.3 / 5.6 mm); on whole
native views matched by COLMAP (``matching="neighbours"``), OpenCV's SIFT at its default ``sift_sigma``
finds too few features on the bag (4.2 / 13.1 mm), and so does COLMAP's at ``upscale=1`` (3.5 / 10.9
mm).

The stock films are translucent, and MuJoCo blends the layers under the top one into the rendered print,
so SIFT matches them as well and both pipelines read the grasp ~1 cm low (``python -m
iim_lerobot.perception.measure --film``); with an opaque film the pipeline itself is what is measured.
The fast pipeline's first call in a process takes ~0.2 s more (OpenCV's and COLMAP's one-time set-up).
Other options: ``matching="neighbours"`` (the neighbour pairs through COLMAP's matcher and RANSAC),
``extractor``, ``max_features`` and ``first_octave`` can be combined freely; ``timings`` reports the
stages of one call.
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from iim_lerobot.geometry.camera import CameraCalibration

__all__ = [
    "GraspDepth",
    "grasp_depth",
    "sparse_cloud",
    "neighbour_pairs",
    "segment_side_views",
    "SFM_EXHAUSTIVE",
    "SFM_FAST",
    "GRASP_RADIUS",
    "GRASP_TOP_K",
]

log = logging.getLogger(__name__)

GRASP_RADIUS = 0.01  # m, the paper's cylinder radius
GRASP_TOP_K = 10  # the paper averages the 10 highest points of the cylinder

METHOD_SFM = "sfm"
METHOD_WIDE = "sfm_wide"
METHOD_NEAREST = "nearest_median"
METHOD_NONE = "none"

MATCHING_MODES = ("exhaustive", "neighbours", "epipolar")
EXTRACTORS = ("colmap", "opencv")
CROP_MARGIN_PX = 8  # native pixels around a mask's bounding box: SIFT drops features near an image's border
SEGMENT_THRESHOLD = 12.0
SEGMENT_LIGHTNESS_WEIGHT = 0.1
SEGMENT_VOID_LEVEL = 10
SEGMENT_OPENING_PX = 5

# The pipeline as it was first tuned, and the defaults of sparse_cloud: COLMAP's SIFT on images upscaled
# twice, every pair matched and verified by COLMAP.
SFM_EXHAUSTIVE: dict[str, Any] = {
    "matching": "exhaustive",
    "extractor": "colmap",
    "upscale": 2,
    "first_octave": -1,
    "peak_threshold": 0.002,
    "max_features": 8192,
    "segment": False,
    "crop": False,
}
# The fast pipeline, for the IIM decision's time budget: sparse_cloud(images, cals, **SFM_FAST). Needs no
# masks (it segments the views itself); see the module docstring for what it does and its figures.
SFM_FAST: dict[str, Any] = {
    "matching": "epipolar",
    "neighbours": 4,
    "epipolar_px": 1.5,
    "extractor": "opencv",
    "upscale": 1,
    "sift_sigma": 0.8,
    "peak_threshold": 0.003,
    "max_features": 8192,
    "segment": True,
    "crop": True,
}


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


def _colmap_params(
    cal: CameraCalibration, model: str, scale: int, offset: tuple[int, int] = (0, 0)
) -> list[float]:
    """COLMAP parameters of one camera for an image cropped at ``offset`` (x0, y0) and upscaled by ``scale``.

    In continuous pixel coordinates (COLMAP and this project both put the first pixel's centre at 0.5) a
    crop starting at pixel (x0, y0) moves the principal point by (-x0, -y0), and an upscaled image has
    ``K' = diag(s, s, 1) K``; distortion acts on normalized coordinates and is unchanged by either.
    """
    fx, fy = cal.K[0, 0] * scale, cal.K[1, 1] * scale
    cx, cy = (cal.K[0, 2] - offset[0]) * scale, (cal.K[1, 2] - offset[1]) * scale
    k1, k2, p1, p2, k3 = (float(v) for v in cal.dist)
    if model == "PINHOLE":
        return [fx, fy, cx, cy]
    if model == "OPENCV":
        return [fx, fy, cx, cy, k1, k2, p1, p2]
    return [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]


# ---------------------------------------------------------------------------------------- the cloud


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
    **SFM_FAST)`` is the fast one (see the module docstring for both and their measured figures).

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
            matched along their known epipolar geometry with no RANSAC (:func:`_epipolar_match`).
        neighbours: Nearest views each view is paired with, unless ``matching="exhaustive"``.
        extractor: ``"colmap"`` (COLMAP's SIFT) or ``"opencv"`` (OpenCV's SIFT, ~4x faster on one core at
            the same image size, written into COLMAP's database as COLMAP's own features). OpenCV always
            doubles the image first, so ``first_octave`` must stay -1 with it.
        upscale: Integer factor the images are enlarged by before SIFT (intrinsics scaled to match).
        first_octave: COLMAP SIFT's first octave; -1 (COLMAP's default) doubles the image inside SIFT.
        peak_threshold: SIFT peak (contrast) threshold, in COLMAP's units (OpenCV's ``contrastThreshold``
            is 3 times this, see :func:`_opencv_features`).
        max_features: Most SIFT features kept per image (COLMAP's ``max_num_features``, OpenCV's
            ``nfeatures``).
        sift_sigma: Blur of the first pyramid level of OpenCV's SIFT, in pixels of the doubled image
            (``extractor="opencv"`` only; OpenCV's and VLFeat's default 1.6). 0.8 makes the smallest
            detected blob the size it has at ``upscale=2`` with 1.6, on a quarter of the pixels: the
            bag's print is a pixel-scale speckle that only such fine features resolve.
        epipolar_px: Largest distance (native pixels) of a candidate match from its epipolar line
            (``matching="epipolar"`` only).
        segment: When ``masks`` is None, use :func:`segment_side_views` of the images as the masks.
        crop: Cut each image to the bounding box of its dilated mask (grown by ``CROP_MARGIN_PX``) before
            SIFT, with the principal point moved to match: the same features inside the mask, for the
            pixels of the box only. No effect on a view without a mask or with an empty one.
        mask_dilation_px: Dilation of the masks in native pixels, so features on the silhouette survive.
        two_view_tracks: Keep points seen in only two views.
        min_z: Drop points with world z below this (m); None keeps them. The default is 5 mm under the
            table top of the table frame (see the module docstring).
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
    _check_views(images, calibrations, masks)
    if isinstance(upscale, bool) or not isinstance(upscale, int) or upscale < 1:
        raise ValueError(f"upscale must be a positive int, got {upscale!r}")
    if matching not in MATCHING_MODES:
        raise ValueError(f"matching must be one of {MATCHING_MODES}, got {matching!r}")
    if extractor not in EXTRACTORS:
        raise ValueError(f"extractor must be one of {EXTRACTORS}, got {extractor!r}")
    if isinstance(first_octave, bool) or not isinstance(first_octave, int) or first_octave < -1:
        raise ValueError(f"first_octave must be an int >= -1, got {first_octave!r}")
    if extractor == "opencv" and first_octave != -1:
        raise ValueError(f"extractor='opencv' always starts at octave -1, got first_octave={first_octave}")
    if isinstance(max_features, bool) or not isinstance(max_features, int) or max_features < 1:
        raise ValueError(f"max_features must be a positive int, got {max_features!r}")
    for name, value in (("sift_sigma", sift_sigma), ("epipolar_px", epipolar_px)):
        if not (isinstance(value, int | float) and np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    cals = list(calibrations)
    pairs = None if matching == "exhaustive" else neighbour_pairs(cals, neighbours)
    import pycolmap  # local import: the rest of the package works without loading COLMAP

    model = _colmap_model(cals)
    stage: dict[str, float] = {}
    if masks is None and segment:
        t0 = time.perf_counter()
        masks = segment_side_views(images)
        stage["segment"] = time.perf_counter() - t0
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
            t0 = time.perf_counter()
            root = Path(tmp)
            image_dir, mask_dir, out_dir = root / "images", root / "masks", root / "sparse"
            for d in (image_dir, mask_dir, out_dir):
                d.mkdir()
            names = [f"{i:03d}.png" for i in range(len(cals))]  # ids only: view names may hold any character
            grays: list[np.ndarray] = []
            mask_images: list[np.ndarray | None] = []
            offsets: list[tuple[int, int]] = []
            for i, (name, img) in enumerate(zip(names, images, strict=True)):
                gray = cv2.cvtColor(np.asarray(img), cv2.COLOR_RGB2GRAY)
                m = None if dilated is None else dilated[i].astype(np.uint8) * 255
                x0 = y0 = 0
                if crop and m is not None and m.any():
                    x0, y0, x1, y1 = _crop_box(m, CROP_MARGIN_PX)
                    gray, m = gray[y0:y1, x0:x1], m[y0:y1, x0:x1]
                offsets.append((x0, y0))
                if upscale > 1:
                    gray = cv2.resize(gray, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_CUBIC)
                cv2.imwrite(str(image_dir / name), gray)
                grays.append(gray)
                if m is not None:
                    if upscale > 1:
                        m = cv2.resize(m, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_NEAREST)
                    cv2.imwrite(str(mask_dir / f"{name}.png"), m)  # COLMAP looks for <image name>.png
                mask_images.append(m)
            t1 = time.perf_counter()
            stage["prepare"] = t1 - t0

            database = root / "database.db"
            reader = pycolmap.ImageReaderOptions()
            reader.camera_model = model
            if dilated is not None:
                reader.mask_path = str(mask_dir)
            if extractor == "colmap":
                extraction = pycolmap.FeatureExtractionOptions()
                extraction.num_threads = num_threads
                extraction.use_gpu = False
                extraction.sift.peak_threshold = peak_threshold
                extraction.sift.first_octave = first_octave
                extraction.sift.max_num_features = max_features
                pycolmap.extract_features(
                    database,
                    image_dir,
                    image_names=names,
                    camera_mode=pycolmap.CameraMode.PER_IMAGE,
                    reader_options=reader,
                    extraction_options=extraction,
                    device=pycolmap.Device.cpu,
                )
            else:
                with pycolmap.Database.open(database):
                    pass  # import_images wants an existing database; opening one creates its tables
                pycolmap.import_images(
                    database,
                    image_dir,
                    camera_mode=pycolmap.CameraMode.PER_IMAGE,
                    image_names=names,
                    options=reader,
                )
                _opencv_features(
                    pycolmap,
                    database,
                    names,
                    grays,
                    mask_images,
                    peak_threshold,
                    max_features,
                    sift_sigma,
                    num_threads,
                )
            t2 = time.perf_counter()
            stage["sift"] = t2 - t1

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
                stage["pairs"] = len(cals) * (len(cals) - 1) // 2
            elif matching == "epipolar":
                stage["pairs"] = _epipolar_match(
                    pycolmap, database, names, cals, pairs, upscale, offsets, epipolar_px
                )
            else:
                pair_file = root / "pairs.txt"
                pair_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
                pycolmap.match_image_pairs(
                    database,
                    matching_options=matching_options,
                    pairing_options=pycolmap.ImportedPairingOptions(match_list_path=pair_file),
                    verification_options=verification,
                    device=pycolmap.Device.cpu,
                )
                stage["pairs"] = len(pairs)
            t3 = time.perf_counter()
            stage["matching"] = t3 - t2

            reconstruction = _known_pose_reconstruction(
                pycolmap, database, names, cals, model, upscale, offsets
            )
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
            stage["triangulation"] = time.perf_counter() - t3
    finally:
        pycolmap.logging.minloglevel = old_level

    if min_z is not None:
        points = points[points[:, 2] >= min_z]
    if dilated is not None and len(points):
        points = points[_in_masks(points, cals, dilated)]
    stage["total"] = time.perf_counter() - t_start
    if timings is not None:
        timings.update(stage)
    log.debug("sparse_cloud: %d points from %d views (%s)", len(points), len(cals), stage)
    return points


def _crop_box(mask: np.ndarray, margin: int) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1): the bounding box of a non-empty mask grown by ``margin`` pixels, within the image."""
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    return (
        max(int(xs.min()) - margin, 0),
        max(int(ys.min()) - margin, 0),
        min(int(xs.max()) + 1 + margin, w),
        min(int(ys.max()) + 1 + margin, h),
    )


def segment_side_views(
    images: Sequence[np.ndarray],
    *,
    threshold: float = SEGMENT_THRESHOLD,
    lightness_weight: float = SEGMENT_LIGHTNESS_WEIGHT,
    void_level: int = SEGMENT_VOID_LEVEL,
    opening_px: int = SEGMENT_OPENING_PX,
) -> list[np.ndarray]:
    """Bag masks of the side views by colour, for :func:`sparse_cloud` when no masks are given.

    The rule of :func:`iim_lerobot.perception.segmentation.segment_bag` (a pixel is bag when its CIELAB
    distance ``sqrt(w_L dL^2 + da^2 + db^2)`` to the table colour exceeds ``threshold``, OpenCV's 8-bit
    Lab) adapted to views that look across the table rather than down on it:

    * The table colour is the median Lab colour of all views together, leaving out the void above the
      table's far edge (pixels with Lab lightness at most ``void_level``): the table covers most of the
      pixels of the views together even where the bag fills one view, and the void is not a bag either.
    * Lightness counts with ``w_L = 0.1``: the table darkens towards its far edge in the low views, which
      ``segment_bag``'s 0.5 marks as bag, while the bags differ from the beige table in chroma.
    * An opening of ``opening_px`` removes the table's speckles and the anti-aliased line of its far edge.

    The masks are computed at half resolution (every other pixel) and enlarged back, which is plenty for
    a mask that :func:`sparse_cloud` dilates by several pixels and uses to crop and to keep features.

    Args:
        images: V RGB uint8 images (H, W, 3).

    Returns:
        V boolean (H, W) masks.
    """
    ims = [np.asarray(im) for im in images]
    labs = [
        cv2.cvtColor(cv2.resize(im, (im.shape[1] // 2, im.shape[0] // 2), interpolation=cv2.INTER_NEAREST),
                     cv2.COLOR_RGB2LAB)
        for im in ims
    ]  # fmt: skip
    lit = [lab[..., 0] > void_level for lab in labs]
    sample = np.concatenate([lab[m] for lab, m in zip(labs, lit, strict=True)])
    if len(sample) == 0:
        return [np.zeros(im.shape[:2], bool) for im in ims]
    ref = np.median(sample, axis=0).astype(np.float32)
    weight = np.array([lightness_weight, 1.0, 1.0], np.float32)
    half = max(1, (opening_px + 1) // 2)  # the opening at half resolution
    kernel = np.ones((half, half), np.uint8) if half > 1 else None
    out = []
    for im, lab, m in zip(ims, labs, lit, strict=True):
        d = lab.astype(np.float32) - ref
        bag = (((d * d) @ weight > threshold**2) & m).astype(np.uint8)
        if kernel is not None:
            bag = cv2.morphologyEx(bag, cv2.MORPH_OPEN, kernel)
        full = cv2.resize(bag, (im.shape[1], im.shape[0]), interpolation=cv2.INTER_NEAREST)
        out.append(full > 0)
    return out


def _opencv_features(
    pycolmap: Any,
    database: Path,
    names: Sequence[str],
    grays: Sequence[np.ndarray],
    masks: Sequence[np.ndarray | None],
    peak_threshold: float,
    max_features: int,
    sift_sigma: float,
    num_threads: int,
) -> None:
    """OpenCV SIFT of each image, written into the database as COLMAP keypoints and descriptors.

    OpenCV thresholds the DoG at ``contrastThreshold / nOctaveLayers`` where VLFeat (COLMAP) uses
    ``peak_threshold`` directly, so ``contrastThreshold = 3 * peak_threshold`` with OpenCV's 3 layers per
    octave. Keypoints move by half a pixel to COLMAP's convention (the first pixel's centre at 0.5);
    descriptors get COLMAP's L1-root normalization and its 8-bit quantization (``round(512 d)``, at most
    255), so COLMAP's matcher treats them like its own (only their mutual distances matter).
    """
    old_threads = cv2.getNumThreads()
    cv2.setNumThreads(num_threads)
    try:
        sift = cv2.SIFT_create(
            nfeatures=max_features, contrastThreshold=3.0 * peak_threshold, sigma=sift_sigma
        )
        with pycolmap.Database.open(database) as db:
            image_id = {im.name: im.image_id for im in db.read_all_images()}
            for name, gray, mask in zip(names, grays, masks, strict=True):
                kps, desc = sift.detectAndCompute(gray, mask)
                xy = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2) + 0.5
                d = np.zeros((0, 128), np.float64) if desc is None else desc.astype(np.float64)
                d = np.sqrt(d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12))
                d8 = np.minimum(np.round(512.0 * d), 255.0).astype(np.uint8)
                db.write_keypoints(image_id[name], xy)
                db.write_descriptors(
                    image_id[name], pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, d8)
                )
    finally:
        cv2.setNumThreads(old_threads)


def _epipolar_match(
    pycolmap: Any,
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


def _known_pose_reconstruction(
    pycolmap: Any,
    database: Path,
    names: Sequence[str],
    cals: Sequence[CameraCalibration],
    model: str,
    upscale: int,
    offsets: Sequence[tuple[int, int]],
) -> Any:
    """A reconstruction holding the database's cameras, rigs, frames and images, posed by our calibrations.

    The database ids are reused as they are, so ``triangulate_points`` finds every image where it expects
    it; the intrinsics in the database are overwritten with ours as well, since feature extraction only
    guessed them from the image size.
    """
    by_name = dict(zip(names, cals, strict=True))
    offset_of = dict(zip(names, offsets, strict=True))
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
            cam.params = _colmap_params(by_name[im.name], model, upscale, offset_of[im.name])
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
