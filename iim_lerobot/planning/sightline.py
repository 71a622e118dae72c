"""Sight lines through the handle rings: the end step entered along a side camera's line of sight.

Why: a side view that sees the table through a ring's opening proves a free straight path through that
opening. Every point of the camera ray to that table pixel is free of film, so a finger moved along the ray
crosses the ring where the camera looked through it, and nothing lies across its approach. No plane is
fitted. That matters because a learned skeleton's rings come out collapsed (README, "Table 1 in
simulation"). Their centres are still good enough to tell which hole belongs to which ring and how deep
along the ray the ring lies. Their TLS normals are not.

The limit is geometric: a ring is only seen through from a view that looks along its opening towards open
table, and a T-shirt bag's loop is closed on its far side by the folded gusset (the finger that enters it
tucks the gusset in). So on the simulated T-shirt bags no side view sees the table through a loop and the
plan falls back to the TLS plan, which ``iim`` says in its end reason. The sight lines need loops open on
both sides.

A hole is a 4-connected patch of table-coloured pixels that does not touch the image border. The table
colour is the median of the view's bottom rows: a side view looks down onto the table, so its bottom edge is
table. The colour metric is the segmentation's (``perception.segmentation.lab_distance``). The hole's
deepest pixel (the centre of its largest inscribed circle) is where the line passes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from iim_lerobot.geometry.camera import CameraCalibration
from iim_lerobot.perception.segmentation import BORDER_PX, as_rgb_uint8, lab_distance
from iim_lerobot.task.actions import WORKSPACE_HIGH, WORKSPACE_LOW, MacroAction, Primitive
from iim_lerobot.task.skeleton import NUM_KEYPOINTS, RINGS

# Looser than the segmentation's 12: the table seen through a ring is often in the bag's shadow.
TABLE_THRESHOLD = 15.0
MIN_HOLE_AREA_PX = 6
# A line counts for a ring when it passes this close to the skeleton's ring centre. The learned skeleton is
# 50-70 mm off at the end states (median) while the two rings stand 10 cm or more apart (``standing_pose``).
MAX_RING_OFFSET = 0.05


@dataclass(frozen=True)
class Hole:
    """Table seen through the bag in one image: the deepest pixel (u, v), its inscribed radius, its area."""

    uv: np.ndarray
    radius_px: float
    area_px: int


@dataclass(frozen=True)
class SightLine:
    """A camera ray through a hole, as an insertion: ``aim`` is the ray's point nearest the ring centre,
    ``direction`` the ray's unit direction (away from the camera), ``radius`` the hole's inscribed radius
    (m) at the aim's depth, ``offset`` the aim's distance (m) from the ring centre."""

    view: int
    aim: np.ndarray
    direction: np.ndarray
    radius: float
    offset: float


def see_through_holes(
    image: Any, threshold: float = TABLE_THRESHOLD, min_area: int = MIN_HOLE_AREA_PX, border: int = BORDER_PX
) -> list[Hole]:
    """The holes of a side view (HxWx3 or 3xHxW RGB, uint8 or float [0, 1]), widest inscribed circle first."""
    rgb = as_rgb_uint8(image)
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB).astype(np.float32)
    table_lab = np.median(lab[-max(1, border) :].reshape(-1, 3), axis=0)
    table = (lab_distance(lab, table_lab) < threshold).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(table, connectivity=4)
    h, w = table.shape
    out = []
    for k in range(1, n):
        x, y, bw, bh, area = (int(v) for v in stats[k])
        if area < min_area or x == 0 or y == 0 or x + bw >= w or y + bh >= h:
            continue  # touching the border: the table round the bag, not seen through it
        patch = np.pad((labels[y : y + bh, x : x + bw] == k).astype(np.uint8), 1)
        dist = cv2.distanceTransform(patch, cv2.DIST_L2, 5)[1:-1, 1:-1]
        v, u = np.unravel_index(int(np.argmax(dist)), dist.shape)
        out.append(Hole(np.array([x + u, y + v], dtype=float), float(dist[v, u]), area))
    return sorted(out, key=lambda hole: -hole.radius_px)


def ring_sight_lines(
    holes_per_view: Sequence[Sequence[Hole]],
    cals: Sequence[CameraCalibration],
    centre: np.ndarray,
    max_offset: float = MAX_RING_OFFSET,
) -> list[SightLine]:
    """The sight lines of one ring (centre in the table frame) among the views' holes: the lines that pass
    within ``max_offset`` of the centre, widest first."""
    if len(holes_per_view) != len(cals):
        raise ValueError(
            f"ring_sight_lines: {len(holes_per_view)} views of holes for {len(cals)} calibrations"
        )
    centre = np.asarray(centre, dtype=float)
    lines = []
    for i, (holes, cam) in enumerate(zip(holes_per_view, cals, strict=True)):
        origin = cam.camera_center
        for hole in holes:
            d = cam.backproject(hole.uv[None], np.array([1.0]))[0] - origin
            d /= np.linalg.norm(d)
            t = float((centre - origin) @ d)
            aim = origin + t * d
            offset = float(np.linalg.norm(aim - centre))
            if t <= 0 or offset > max_offset:
                continue
            depth = float(cam.world_to_camera(aim[None])[0, 2])
            lines.append(SightLine(i, aim, d, hole.radius_px * depth / float(cam.K[0, 0]), offset))
    return sorted(lines, key=lambda s: -s.radius)


def end_action_from_sight_lines(
    points19: np.ndarray, images: Sequence[Any], cals: Sequence[CameraCalibration]
) -> tuple[MacroAction | None, str]:
    """Insert-and-lift along the widest sight line of each ring (``ring_sight_lines``), aimed at the line's
    point nearest the ring centre. ``points19`` (19, 3) is the triangulated skeleton; only its ring
    centres are used (to pick each ring's lines and their depth). The right arm takes the ring on the
    table's right (larger x), as in ``planning.insertion``.

    Returns the action, or None and the reason when a ring has under 3 finite points or no sight line."""
    pts = np.asarray(points19, dtype=float)
    if pts.shape != (NUM_KEYPOINTS, 3):
        raise ValueError(
            f"end_action_from_sight_lines: points19 must be ({NUM_KEYPOINTS}, 3), got {pts.shape}"
        )
    if len(images) != len(cals):
        raise ValueError(f"end_action_from_sight_lines: {len(images)} images for {len(cals)} calibrations")
    holes = [see_through_holes(im) for im in images]
    best: dict[str, SightLine] = {}
    for name, idx in RINGS.items():
        ring = pts[list(idx)]
        ring = ring[np.all(np.isfinite(ring), axis=1)]
        if len(ring) < 3:
            return None, f"{name} ring: only {len(ring)} finite keypoints"
        lines = ring_sight_lines(holes, cals, ring.mean(axis=0))
        if not lines:
            return None, f"no side view sees the table through the {name} ring"
        best[name] = lines[0]
        if not np.all((best[name].aim >= WORKSPACE_LOW) & (best[name].aim <= WORKSPACE_HIGH)):
            aim = np.round(best[name].aim, 3).tolist()
            return None, f"{name} ring sight line aim {aim} is outside the workspace"
    on_right, on_left = sorted(best, key=lambda h: -best[h].aim[0])
    act = MacroAction(
        Primitive.END,
        R=best[on_right].aim,
        L=best[on_left].aim,
        n_R=best[on_right].direction,
        n_L=best[on_left].direction,
    )
    return act, "ok"
