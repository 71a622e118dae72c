"""Feature stage of the SfM: the views as COLMAP reads them, and their SIFT features in its database.

:func:`prepare_views` writes each view as a grey image (cut to its mask's bounding box when cropping,
enlarged when upscaling) and its mask (COLMAP looks for ``<image name>.png`` in the mask folder);
:func:`extract_features` fills a new COLMAP database with one camera per view and the SIFT keypoints and
descriptors of either COLMAP's extractor or OpenCV's (:func:`_opencv_features`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

__all__ = ["CROP_MARGIN_PX", "PreparedViews", "prepare_views", "extract_features"]

CROP_MARGIN_PX = 8  # native pixels around a mask's bounding box: SIFT drops features near an image's border


@dataclass
class PreparedViews:
    """The views as written for COLMAP.

    Attributes:
        image_dir: Folder of the grey images.
        mask_dir: Folder of the masks; None when the views have no masks.
        names: Image file names, ``names[v]`` for view v (indices only: view names may hold any character).
        grays: The grey images as written (cropped and upscaled).
        masks: The masks as written (uint8, 0 or 255, cropped and upscaled like the images); None entries
            when the views have no masks.
        offsets: ``(x0, y0)`` of each crop in native pixels; ``(0, 0)`` for an uncropped view.
    """

    image_dir: Path
    mask_dir: Path | None
    names: list[str]
    grays: list[np.ndarray]
    masks: list[np.ndarray | None]
    offsets: list[tuple[int, int]]


def prepare_views(
    root: Path,
    images: Sequence[np.ndarray],
    masks: Sequence[np.ndarray] | None,
    *,
    crop: bool,
    upscale: int,
) -> PreparedViews:
    """Write the views under ``root`` (``images/``, and ``masks/`` when ``masks`` are given).

    Args:
        root: An existing, empty folder.
        images: V RGB uint8 images.
        masks: V boolean masks of the native size (already dilated), or None.
        crop: Cut each view to the bounding box of its mask grown by :data:`CROP_MARGIN_PX`; a view with
            no mask or an empty one is kept whole.
        upscale: Integer factor the images (cubic) and masks (nearest) are enlarged by.
    """
    image_dir = root / "images"
    image_dir.mkdir()
    mask_dir = None
    if masks is not None:
        mask_dir = root / "masks"
        mask_dir.mkdir()
    views = PreparedViews(image_dir, mask_dir, [f"{i:03d}.png" for i in range(len(images))], [], [], [])
    for i, (name, img) in enumerate(zip(views.names, images, strict=True)):
        gray = cv2.cvtColor(np.asarray(img), cv2.COLOR_RGB2GRAY)
        m = None if masks is None else masks[i].astype(np.uint8) * 255
        x0 = y0 = 0
        if crop and m is not None and m.any():
            x0, y0, x1, y1 = _crop_box(m, CROP_MARGIN_PX)
            gray, m = gray[y0:y1, x0:x1], m[y0:y1, x0:x1]
        if upscale > 1:
            gray = cv2.resize(gray, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_CUBIC)
            if m is not None:
                m = cv2.resize(m, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_NEAREST)
        cv2.imwrite(str(image_dir / name), gray)
        if m is not None:
            cv2.imwrite(str(mask_dir / f"{name}.png"), m)
        views.grays.append(gray)
        views.masks.append(m)
        views.offsets.append((x0, y0))
    return views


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


def extract_features(
    database: Path,
    views: PreparedViews,
    model: str,
    *,
    extractor: str,
    peak_threshold: float,
    first_octave: int,
    max_features: int,
    sift_sigma: float,
    num_threads: int,
) -> None:
    """Create the COLMAP database with one camera of ``model`` per view and the views' SIFT features.

    ``extractor="colmap"`` runs COLMAP's SIFT (``peak_threshold``, ``first_octave``, ``max_features``);
    ``"opencv"`` imports the images into the database and adds OpenCV's SIFT of them
    (:func:`_opencv_features`; ``sift_sigma``). Features are only kept inside the masks, if any.
    """
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = model
    if views.mask_dir is not None:
        reader.mask_path = str(views.mask_dir)
    if extractor == "colmap":
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = num_threads
        extraction.use_gpu = False
        extraction.sift.peak_threshold = peak_threshold
        extraction.sift.first_octave = first_octave
        extraction.sift.max_num_features = max_features
        pycolmap.extract_features(
            database,
            views.image_dir,
            image_names=views.names,
            camera_mode=pycolmap.CameraMode.PER_IMAGE,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
        return
    with pycolmap.Database.open(database):
        pass  # import_images wants an existing database; opening one creates its tables
    pycolmap.import_images(
        database,
        views.image_dir,
        camera_mode=pycolmap.CameraMode.PER_IMAGE,
        image_names=views.names,
        options=reader,
    )
    _opencv_features(database, views, peak_threshold, max_features, sift_sigma, num_threads)


def _opencv_features(
    database: Path,
    views: PreparedViews,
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
    import pycolmap

    old_threads = cv2.getNumThreads()
    cv2.setNumThreads(num_threads)
    try:
        sift = cv2.SIFT_create(
            nfeatures=max_features, contrastThreshold=3.0 * peak_threshold, sigma=sift_sigma
        )
        with pycolmap.Database.open(database) as db:
            image_id = {im.name: im.image_id for im in db.read_all_images()}
            for name, gray, mask in zip(views.names, views.grays, views.masks, strict=True):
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
