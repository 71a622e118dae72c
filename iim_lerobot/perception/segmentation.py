"""Bag-versus-table segmentation by colour: the one segmentation of the project.

The paper segments the top-down view I_right twice per step: before the spatial action maps (the bag is
cut out of the background) and for the placement rule (left / right bag areas). Both use
:func:`segment_bag`. The sparse structure-from-motion of the side views (:mod:`iim_lerobot.perception.sfm`)
keeps features on the bag only; its masks come from :func:`segment_side_views`, the same rule with the
table colour and the lightness weight set for views that look across the table.

The rule (OpenCV, no learning): the bag is whatever differs enough in colour from the table.

1. The table colour. Top view: the median CIELAB colour of a thin frame of border pixels. C_right is
   centred on the bag (paper, section 3.1), so the frame is table almost everywhere; the median ignores a
   handle that reaches the edge, and estimating the colour per image follows lighting and a real table's
   colour instead of trusting the simulator's. A known colour can be passed instead (``background``).
   Side views: see below.
2. A pixel is bag when its colour distance to the table exceeds ``threshold``:
   ``sqrt(w_L dL^2 + da^2 + db^2)`` in OpenCV's 8-bit Lab (:func:`lab_distance`). Lightness counts with
   ``w_L = 0.5`` in the top view because shading on the table changes lightness far more than hue, while
   the grey bag on the beige table differs mainly in chroma (it would vanish in a lightness-only or a
   saturation-only rule).
3. Clean-up (:func:`clean_mask`): an opening drops isolated speckles of the table texture, a closing fills
   pinholes in the bag's print, and components smaller than ``min_area_frac`` of the image are dropped.
   The top view uses a 3x3 opening, a 3x3 closing and ``min_area_frac = 0.002``.

Measured on rendered sim frames (``BagWorld(...).bag_mask('top')`` as ground truth, 160x120, two drops
per bag): IoU 0.99 white, 0.97-0.98 red, 0.98 black, 0.99 grey at the default threshold 12; without the
morphology the remaining false positives all lie within one pixel of the true silhouette (the rendered
film edge), none elsewhere.

Side views (:func:`segment_side_views`, all h = 15 views of C_left together), where the rule differs in
three settings, each for a reason of the viewpoint:

* The table colour is the median Lab colour of all views together, leaving out the void above the
  table's far edge (pixels with Lab lightness at most ``void_level``): a side view's border is not table
  (its top rows look past the far edge), while the table covers most of the pixels of the views together
  even where the bag fills one view; the void is not bag either.
* Lightness counts with ``w_L = 0.1``: the table darkens towards its far edge in the low views, which
  ``w_L = 0.5`` marks as bag, while the bags differ from the beige table in chroma.
* The masks are computed at half resolution (every other pixel) with a 3x3 opening there (about
  ``opening_px = 5`` native pixels, which also removes the anti-aliased line of the table's far edge),
  no closing and no area filter, and enlarged back. The SfM dilates them by several pixels and uses them
  to crop the views and to keep features, so half resolution is plenty.

Against ``BagWorld.bag_mask`` on 16 drops (white and red bags, seeds 0-7) the side-view masks hold 98.6%
of the bag's pixels, at least 99.9% in every view once dilated by 5 px (:func:`dilate_mask`), and 99.98%
of what they hold lies within 3 px of the bag; 98.7%, 99.7% and 100% on 8 drops of the black and grey
bags.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

__all__ = [
    "segment_bag",
    "segment_side_views",
    "as_rgb_uint8",
    "background_lab",
    "views_table_lab",
    "lab_distance",
    "clean_mask",
    "dilate_mask",
]

DEFAULT_THRESHOLD = 12.0
LIGHTNESS_WEIGHT = 0.5
BORDER_PX = 3
MIN_AREA_FRAC = 0.002
SIDE_LIGHTNESS_WEIGHT = 0.1  # side views: the table's lightness falls off towards its far edge
VOID_LEVEL = 10  # side views: Lab lightness at or below which a pixel is the void past the table
SIDE_OPENING_PX = 5  # side views: opening size in native pixels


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


def views_table_lab(labs: Sequence[np.ndarray], void_level: int = VOID_LEVEL) -> np.ndarray | None:
    """Median Lab colour (3,) of the lit pixels (lightness above ``void_level``) of several (H, W, 3) Lab
    views together; None when no pixel is lit."""
    sample = np.concatenate([lab[lab[..., 0] > void_level] for lab in labs])
    if len(sample) == 0:
        return None
    return np.median(sample, axis=0).astype(np.float32)


def lab_distance(lab: np.ndarray, ref: np.ndarray, lightness_weight: float = LIGHTNESS_WEIGHT) -> np.ndarray:
    """Per-pixel colour distance of an (H, W, 3) OpenCV 8-bit Lab image to one Lab colour (3,):
    ``sqrt(w_L dL^2 + da^2 + db^2)`` (the module docstring says why lightness counts less)."""
    d = lab - np.asarray(ref, dtype=np.float32).reshape(1, 1, 3)
    return np.sqrt(lightness_weight * d[..., 0] ** 2 + d[..., 1] ** 2 + d[..., 2] ** 2)


def clean_mask(
    mask: np.ndarray, *, opening_px: int = 3, closing_px: int = 3, min_area_frac: float = 0.0
) -> np.ndarray:
    """Boolean mask after a square opening of ``opening_px``, a square closing of ``closing_px`` (sizes of
    1 or less skip the step) and dropping 8-connected components smaller than ``min_area_frac`` of it."""
    m = np.asarray(mask).astype(np.uint8)
    if opening_px > 1:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((opening_px, opening_px), np.uint8))
    if closing_px > 1:
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((closing_px, closing_px), np.uint8))
    if min_area_frac <= 0:
        return m > 0
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    keep = np.zeros(n, dtype=bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area_frac * m.size
    return keep[labels]


def dilate_mask(mask: np.ndarray, px: int) -> np.ndarray:
    """Boolean mask grown by ``px`` pixels (a square ``2 px + 1`` kernel); unchanged for ``px <= 0``."""
    m = np.asarray(mask).astype(np.uint8)
    if px > 0:
        m = cv2.dilate(m, np.ones((2 * px + 1, 2 * px + 1), np.uint8))
    return m > 0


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
    mask = lab_distance(lab, ref, lightness_weight) > threshold
    return clean_mask(mask, opening_px=3, closing_px=3, min_area_frac=min_area_frac)


def segment_side_views(
    images: Sequence[Any],
    *,
    threshold: float = DEFAULT_THRESHOLD,
    lightness_weight: float = SIDE_LIGHTNESS_WEIGHT,
    void_level: int = VOID_LEVEL,
    opening_px: int = SIDE_OPENING_PX,
    dilation_px: int = 0,
) -> list[np.ndarray]:
    """Bag masks of views that look across the table, one per view (module docstring, "Side views").

    Args:
        images: V RGB images (each as :func:`segment_bag` takes them), segmented together: the table
            colour is that of all of them.
        threshold: Lab colour distance above which a pixel is bag.
        lightness_weight: weight of the squared lightness difference in the distance.
        void_level: Lab lightness at or below which a pixel is the void past the table, never bag.
        opening_px: size of the opening in native pixels (applied at half resolution).
        dilation_px: grow each mask by this many native pixels (:func:`dilate_mask`) after segmenting.

    Returns:
        V boolean (H, W) masks; all empty when no pixel of any view is lit.
    """
    ims = [as_rgb_uint8(im) for im in images]
    labs = [
        cv2.cvtColor(cv2.resize(im, (im.shape[1] // 2, im.shape[0] // 2), interpolation=cv2.INTER_NEAREST),
                     cv2.COLOR_RGB2LAB)
        for im in ims
    ]  # fmt: skip
    ref = views_table_lab(labs, void_level)
    if ref is None:
        return [np.zeros(im.shape[:2], bool) for im in ims]
    half = max(1, (opening_px + 1) // 2)
    out = []
    for im, lab in zip(ims, labs, strict=True):
        lit = lab[..., 0] > void_level
        bag = (lab_distance(lab.astype(np.float32), ref, lightness_weight) > threshold) & lit
        bag = clean_mask(bag, opening_px=half, closing_px=1)
        full = cv2.resize(bag.astype(np.uint8), (im.shape[1], im.shape[0]), interpolation=cv2.INTER_NEAREST)
        out.append(dilate_mask(full, dilation_px))
    return out
