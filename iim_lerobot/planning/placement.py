"""The paper's placement rule on the segmented top-down view."""

from __future__ import annotations

import numpy as np

from iim_lerobot.task.actions import PlaceSide


def placement_side(mask: np.ndarray, low: float = 0.5, high: float = 2.0) -> PlaceSide:
    """Compare the bag area left and right of the image centre column: if left/right < ``low`` or > ``high``
    the bag goes to the smaller side's place point, otherwise it is released in place."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"placement mask must be 2-D (H, W), got shape {m.shape}")
    half = m.shape[1] // 2
    left, right = float(m[:, :half].sum()), float(m[:, half:].sum())
    if left + right == 0:
        return PlaceSide.STAY
    ratio = left / max(right, 1.0)
    if ratio < low:
        return PlaceSide.LEFT
    if ratio > high:
        return PlaceSide.RIGHT
    return PlaceSide.STAY
