"""Bag-versus-table segmentation of the top-down view I_right: the one segmentation of the project.

The paper segments I_right twice per step: before the spatial action maps (the bag is cut out of the
background) and for the placement rule (left / right bag areas). Both use :func:`segment_bag`.

Method (OpenCV, no learning): the bag is whatever differs enough in colour from the table.

1. The table colour is the median CIELAB colour of a thin frame of border pixels. C_right is centred on
   the bag (paper, section 3.1), so the frame is table almost everywhere; the median ignores a handle
   that reaches the edge, and estimating the colour per image follows lighting and a real table's colour
   instead of trusting the simulator's. A known colour can be passed instead (``background``).
2. A pixel is bag when its colour distance to the table exceeds ``threshold``:
   ``sqrt(w_L dL^2 + da^2 + db^2)`` in OpenCV's 8-bit Lab. Lightness counts with ``w_L = 0.5`` because
   shading on the table changes lightness far more than hue, while the grey bag on the beige table differs
   mainly in chroma (it would vanish in a lightness-only or a saturation-only rule).
3. A 3x3 opening drops isolated speckles of the table texture, a 3x3 closing fills pinholes in the
   bag's print, and components smaller than ``min_area_frac`` of the image are dropped.

Measured on rendered sim frames (``BagWorld(...).bag_mask('top')`` as ground truth, 160x120, two drops
per bag): IoU 0.99 white, 0.97-0.98 red, 0.98 black, 0.99 grey at the default threshold 12; without the
morphology the remaining false positives all lie within one pixel of the true silhouette (the rendered
film edge), none elsewhere.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

__all__ = ["segment_bag", "as_rgb_uint8", "background_lab", "lab_distance"]

DEFAULT_THRESHOLD = 12.0
LIGHTNESS_WEIGHT = 0.5
BORDER_PX = 3
MIN_AREA_FRAC = 0.002


def as_rgb_uint8(image: Any) -> np.ndarray:
    """An RGB image as (H, W, 3) uint8. Accepts HxWx3 or 3xHxW (LeRobot's layout), uint8 or float in
    [0, 1], numpy or torch (moved to the CPU)."""
    if hasattr(image, "detach"):
        image = image.detach().cpu().numpy()
    img = np.asarray(image)
    if img.ndim != 3:
        raise ValueError(f"segment_bag: image must be HxWx3 or 3xHxW, got shape {img.shape}")
    if img.shape[0] == 3 and img.shape[-1] != 3:
        img = np.moveaxis(img, 0, -1)
    if img.shape[-1] != 3:
        raise ValueError(f"segment_bag: image must have 3 colour channels, got shape {img.shape}")
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    if not np.issubdtype(img.dtype, np.floating):
        raise ValueError(f"segment_bag: image must be uint8 or float in [0, 1], got dtype {img.dtype}")
    if not np.all(np.isfinite(img)):
        raise ValueError("segment_bag: image contains NaN or infinite values")
    return np.ascontiguousarray(np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8))


def background_lab(lab: np.ndarray, border: int = BORDER_PX) -> np.ndarray:
    """Median Lab colour (3,) of the ``border``-pixel frame of an (H, W, 3) Lab image."""
    b = max(1, min(border, lab.shape[0] // 2, lab.shape[1] // 2))
    frame = np.concatenate(
        [
            lab[:b].reshape(-1, 3),
            lab[-b:].reshape(-1, 3),
            lab[:, :b].reshape(-1, 3),
            lab[:, -b:].reshape(-1, 3),
        ]
    )
    return np.median(frame.astype(np.float32), axis=0)


def lab_distance(lab: np.ndarray, ref: np.ndarray, lightness_weight: float = LIGHTNESS_WEIGHT) -> np.ndarray:
    """Per-pixel colour distance of an (H, W, 3) OpenCV 8-bit Lab image to one Lab colour (3,):
    ``sqrt(w_L dL^2 + da^2 + db^2)`` (the module docstring says why lightness counts less)."""
    d = lab - np.asarray(ref, dtype=np.float32).reshape(1, 1, 3)
    return np.sqrt(lightness_weight * d[..., 0] ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2)


def segment_bag(
    image: Any,
    *,
    background: Sequence[float] | None = None,
    threshold: float = DEFAULT_THRESHOLD,
    lightness_weight: float = LIGHTNESS_WEIGHT,
    border: int = BORDER_PX,
    min_area_frac: float = MIN_AREA_FRAC,
) -> np.ndarray:
    """Boolean (H, W) mask of the bag in a top-down image (see the module docstring for the method).

    Args:
        image: RGB image, HxWx3 or 3xHxW, uint8 or float in [0, 1] (numpy or torch).
        background: the table's RGB colour in [0, 1]; None estimates it from the image border.
        threshold: Lab colour distance above which a pixel is bag.
        lightness_weight: weight of the squared lightness difference in the distance.
        border: width (px) of the frame whose median colour is the table's.
        min_area_frac: components smaller than this fraction of the image are dropped.
    """
    rgb = as_rgb_uint8(image)
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB).astype(np.float32)
    if background is None:
        ref = background_lab(lab, border)
    else:
        bg = np.asarray(background, dtype=np.float32).reshape(1, 1, 3)
        if bg.size != 3 or not np.all((bg >= 0) & (bg <= 1)):
            raise ValueError(f"segment_bag: background must be an RGB colour in [0, 1], got {background!r}")
        ref = cv2.cvtColor(np.round(bg * 255).astype(np.uint8), cv2.COLOR_RGB2LAB).astype(np.float32)[0, 0]
    mask = (lab_distance(lab, ref, lightness_weight) > threshold).astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    min_area = min_area_frac * mask.size
    keep = np.zeros(n, dtype=bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area
    return keep[labels]
