"""The two presets of :func:`~iim_lerobot.perception.sfm.sparse_cloud` and the checks of its inputs.

The presets are keyword arguments: ``sparse_cloud(images, cals, **SFM_FAST)``; the package docstring
(:mod:`iim_lerobot.perception.sfm`) says what each does and gives their measured figures.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from iim_lerobot.geometry.camera import CameraCalibration

__all__ = ["SFM_EXHAUSTIVE", "SFM_FAST", "MATCHING_MODES", "EXTRACTORS", "check_views", "check_options"]

MATCHING_MODES = ("exhaustive", "neighbours", "epipolar")
EXTRACTORS = ("colmap", "opencv")

# The exhaustive pipeline, and the defaults of sparse_cloud: COLMAP's SIFT on images upscaled twice,
# every pair matched and verified by COLMAP.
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
# masks (it segments the views itself); the package docstring says what it does and gives its figures.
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


def check_views(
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


def check_options(
    *,
    matching: str,
    extractor: str,
    upscale: int,
    first_octave: int,
    max_features: int,
    sift_sigma: float,
    epipolar_px: float,
) -> None:
    """Raise a ValueError naming the option for any bad option of ``sparse_cloud``."""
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
