"""Spatial-action-map bookkeeping and the paper's selection rule, shared by ``iim_sam`` and the IIM loop.

Rotations
---------
φ sees ``NUM_ROTATIONS`` = 16 rotated copies of the top-down image, at ``a_k = k * 22.5°`` (k = 0..15).
Angles are yaws in the table frame of :mod:`iim_lerobot.task.actions` (counter-clockwise seen from above,
from +x). C_right maps table +x to image right and table +y to image up (``task.cameras.TOP_XYAXES``), so a
table yaw is the same counter-clockwise angle on the screen; in image coordinates (u right, v down) a
direction of yaw a is ``(cos a, -sin a)``.

Copy k is the image turned by ``-a_k`` about its centre: what lies along yaw ``a_k`` in the image lies
along yaw 0 in copy k. The network therefore always scores one gripper orientation (yaw 0 in its input),
and the pixel p of map k, after turning the map back by ``+a_k``, scores "grasp at p with the gripper at
yaw a_k". The copies live on a square canvas of side :func:`canvas_side` (at least the image diagonal, a
multiple of 8), centred on it, so no pixel of the image leaves the canvas under any rotation and every
pixel has a score in every map.

A parallel-jaw grasp at yaw a and at a + 180° is the same grasp, and the demonstrations store yaws in
[-90°, 90°); maps k and k + 8 therefore describe the same physical grasp (:func:`theta_to_bins`), and
:func:`bin_to_theta` reports the yaw of map k wrapped into [-90°, 90°).

Pixels are continuous (``geometry.camera``): pixel (col, row) covers [col, col + 1) x [row, row + 1) and
its centre is (col + 0.5, row + 0.5).

Selection rule (paper, section 3.3)
-----------------------------------
R = the best pixel over all 16 maps. For p2, blank a disc of 5 pixels radius around R in all 16 maps
and take the best remaining pixel as L if its *value* exceeds 0.8, else fall back to p1. The value is
defined by :func:`heatmap_values`: the softmax probability of the physical grasp a (map, pixel) candidate
stands for (maps k and k + 8 summed: the same grasp) divided by the largest such probability, so R has
value 1 and L passes when φ finds it at least 0.8 times as likely as R to be the demonstrated grasp.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np

from iim_lerobot.geometry.camera import CameraCalibration
from iim_lerobot.task.actions import WORKSPACE_HIGH, WORKSPACE_LOW, Primitive

if TYPE_CHECKING:  # torch is imported inside the functions that need it: the rule itself is numpy only
    from torch import Tensor

__all__ = [
    "NUM_ROTATIONS",
    "BLANK_RADIUS_PX",
    "P2_MIN_VALUE",
    "GraspPixel",
    "GraspChoice",
    "rotation_angles",
    "bin_to_theta",
    "theta_to_bins",
    "canvas_side",
    "image_to_canvas",
    "canvas_to_image",
    "rotated_pixel",
    "original_pixel",
    "rotate_to_copies",
    "copies_to_maps",
    "heatmap_values",
    "reach_mask",
    "reachable_bag",
    "select_grasps",
    "assign_arms",
    "pixel_to_table_point",
    "table_point_to_pixel",
    "grasp_point",
    "DepthFn",
]

NUM_ROTATIONS = 16
BLANK_RADIUS_PX = 5.0
P2_MIN_VALUE = 0.8


# ----------------------------------------------------------------------------------------- angles
def rotation_angles(n: int = NUM_ROTATIONS) -> np.ndarray:
    """(n,) yaw a_k = k * 360° / n of map k, in radians."""
    return np.arange(n) * (2.0 * math.pi / n)


def _wrap_half_turn(theta: float) -> float:
    """Yaw modulo 180°, in [-90°, 90°) (radians)."""
    return float((theta + math.pi / 2) % math.pi - math.pi / 2)


def bin_to_theta(k: int, n: int = NUM_ROTATIONS) -> float:
    """Gripper yaw (rad, in [-pi/2, pi/2)) of map k."""
    return _wrap_half_turn(float(rotation_angles(n)[int(k) % n]))


def theta_to_bins(theta: float, n: int = NUM_ROTATIONS) -> tuple[int, int]:
    """The two maps whose yaw equals ``theta`` modulo 180° (nearest bin): (k, k + n/2), k < n/2."""
    if n % 2:
        raise ValueError(f"theta_to_bins needs an even number of rotations, got {n}")
    step = 2.0 * math.pi / n
    k = int(round(float(theta) / step)) % (n // 2)
    return k, k + n // 2


# ----------------------------------------------------------------------------------------- canvas
def canvas_side(size: tuple[int, int]) -> int:
    """Side of the square canvas of an (H, W) image: >= its diagonal, a multiple of 8 (the FCN's stride)."""
    h, w = size
    return int(math.ceil(math.hypot(h, w) / 8.0) * 8)


def _offset(size: tuple[int, int]) -> np.ndarray:
    """(du, dv) from image pixel coordinates to canvas coordinates (the image sits centred)."""
    h, w = size
    s = canvas_side(size)
    return np.array([(s - w) // 2, (s - h) // 2], dtype=np.float64)


def image_to_canvas(uv: Any, size: tuple[int, int]) -> np.ndarray:
    return np.asarray(uv, dtype=np.float64) + _offset(size)


def canvas_to_image(uv: Any, size: tuple[int, int]) -> np.ndarray:
    return np.asarray(uv, dtype=np.float64) - _offset(size)


def _screen_rotation(a: float) -> np.ndarray:
    """2x2 matrix turning an image-coordinate vector (u right, v down) by table yaw ``a`` (CCW on screen)."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, s], [-s, c]])


def rotated_pixel(uv: Any, k: int, size: tuple[int, int], n: int = NUM_ROTATIONS) -> np.ndarray:
    """Where image point(s) ``uv`` (..., 2) of an (H, W) image land in rotated copy k (canvas coordinates)."""
    s = canvas_side(size)
    c = np.array([s / 2.0, s / 2.0])
    q = image_to_canvas(uv, size)
    return c + (q - c) @ _screen_rotation(-rotation_angles(n)[k]).T


def original_pixel(uv_rot: Any, k: int, size: tuple[int, int], n: int = NUM_ROTATIONS) -> np.ndarray:
    """Inverse of :func:`rotated_pixel`: canvas point(s) of copy k -> image coordinates."""
    s = canvas_side(size)
    c = np.array([s / 2.0, s / 2.0])
    q = np.asarray(uv_rot, dtype=np.float64)
    return canvas_to_image(c + (q - c) @ _screen_rotation(rotation_angles(n)[k]).T, size)


def _pixel_centres(h: int, w: int) -> np.ndarray:
    """(h, w, 2) continuous (u, v) centres of every pixel."""
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    return np.stack([u, v], axis=-1)


@lru_cache(maxsize=16)
def _grids(size: tuple[int, int], n: int) -> tuple[np.ndarray, np.ndarray]:
    """``grid_sample`` grids (normalised, align_corners=False), built from the two functions above so the
    tensors and the bookkeeping cannot disagree:

    * ``to_copies`` (n, S, S, 2): for each canvas pixel of copy k, where to read the image;
    * ``to_maps`` (n, H, W, 2): for each image pixel, where to read the canvas of copy k.
    """
    h, w = size
    s = canvas_side(size)
    canvas = _pixel_centres(s, s).reshape(-1, 2)
    image = _pixel_centres(h, w).reshape(-1, 2)
    to_copies = np.stack([original_pixel(canvas, k, size, n) for k in range(n)])
    to_copies = to_copies / np.array([w, h]) * 2.0 - 1.0
    to_maps = np.stack([rotated_pixel(image, k, size, n) for k in range(n)]) / s * 2.0 - 1.0
    return (
        to_copies.reshape(n, s, s, 2).astype(np.float32),
        to_maps.reshape(n, h, w, 2).astype(np.float32),
    )


def rotate_to_copies(images: Tensor, n: int = NUM_ROTATIONS) -> Tensor:
    """(B, C, H, W) -> (B * n, C, S, S): the n rotated copies of each image on its canvas (zeros outside
    the image), copy k of image b at index b * n + k. Bilinear, differentiable."""
    import torch
    import torch.nn.functional as F

    b, c, h, w = images.shape
    grid = torch.from_numpy(_grids((h, w), n)[0]).to(images.device, images.dtype)
    x = images.repeat_interleave(n, dim=0)
    return F.grid_sample(
        x, grid.repeat(b, 1, 1, 1), mode="bilinear", padding_mode="zeros", align_corners=False
    )


def copies_to_maps(maps: Tensor, size: tuple[int, int], n: int = NUM_ROTATIONS) -> Tensor:
    """(B * n, 1, s, s) scores on the canvas of each copy (any resolution s: a stride-r map of the canvas
    is read bilinearly at the image's pixel centres) -> (B, n, H, W) in the original image frame."""
    import torch
    import torch.nn.functional as F

    bn = maps.shape[0]
    if bn % n or maps.shape[1] != 1:
        raise ValueError(f"copies_to_maps: expected (B * {n}, 1, s, s) maps, got {tuple(maps.shape)}")
    grid = torch.from_numpy(_grids(tuple(size), n)[1]).to(maps.device, maps.dtype)
    out = F.grid_sample(maps, grid.repeat(bn // n, 1, 1, 1), mode="bilinear", padding_mode="border",
                        align_corners=False)  # fmt: skip
    return out.view(bn // n, n, *size)


# ---------------------------------------------------------------------------------- selection rule
@dataclass(frozen=True)
class GraspPixel:
    """One candidate: pixel (col, row), map k, the gripper yaw of map k, and its value."""

    col: int
    row: int
    k: int
    theta: float
    value: float

    @property
    def uv(self) -> np.ndarray:
        """The pixel's centre in continuous image coordinates."""
        return np.array([self.col + 0.5, self.row + 0.5])


@dataclass(frozen=True)
class GraspChoice:
    """The rule's outcome: ``kind`` P1 (``L`` None) or P2; ``p2_refused`` when p2 was asked for and the best
    remaining pixel failed the threshold (its candidate is kept in ``L_candidate`` for inspection)."""

    kind: Primitive
    R: GraspPixel
    L: GraspPixel | None = None
    p2_refused: bool = False
    L_candidate: GraspPixel | None = None


@lru_cache(maxsize=8)
def reach_mask(calib: CameraCalibration) -> np.ndarray:
    """(H, W) bool: the pixels of top view ``calib`` whose ray meets the table (z = 0) inside the arms'
    workspace (x, y of ``actions.WORKSPACE_LOW/HIGH``), the ones a grasp may be chosen at. C_right's view
    reaches past the workspace (``task.cameras.TOP_FIELD``), and a grasp clipped to its edge closes on the
    table. Cached per calibration and read-only: callers intersect it, never edit it."""
    u, v = np.meshgrid(np.arange(calib.width) + 0.5, np.arange(calib.height) + 0.5)
    xy = calib.ray_plane_points(np.stack([u.ravel(), v.ravel()], axis=1), 0.0)[:, :2]
    with np.errstate(invalid="ignore"):  # a ray that never meets the table is NaN: outside
        inside = np.all((xy >= WORKSPACE_LOW[:2]) & (xy <= WORKSPACE_HIGH[:2]), axis=1)
    mask = inside.reshape(calib.height, calib.width)
    mask.flags.writeable = False
    return mask


def reachable_bag(bag_mask: Any, reach: Any) -> np.ndarray:
    """The pixels a grasp may be chosen at: the bag's (``bag_mask``) inside the arms' reach (``reach``,
    ``reach_mask``); when no part of the bag is in reach, every pixel in reach (the grasp
    then closes on the table at the workspace edge, the nearest the arms come to the bag)."""
    m, r = np.asarray(bag_mask, dtype=bool), np.asarray(reach, dtype=bool)
    if m.shape != r.shape:
        raise ValueError(f"reachable_bag: bag mask shape {m.shape} differs from the reach mask's {r.shape}")
    both = m & r
    return both if both.any() else r


def heatmap_values(logits: Any, mask: Any = None, yaw_symmetric: bool = True) -> np.ndarray:
    """(n, H, W) logits -> values in [0, 1].

    ``p = exp(logit - max logit)`` is the softmax over all maps and pixels up to its normaliser. With
    ``yaw_symmetric`` (n even) maps k and k + n/2 are one physical grasp (yaw modulo 180°), and the value of
    each is the sum of the two, which is what the loss of ``iim_sam`` trains (it constrains only that
    sum); then every value is divided by the largest, so the best candidate has value 1. With a (H, W)
    ``mask`` only pixels inside it are candidates (value 0 elsewhere); an empty mask is ignored.
    """
    lg = np.asarray(logits, dtype=np.float64)
    if lg.ndim != 3:
        raise ValueError(f"heatmap_values: logits must be (n, H, W), got shape {lg.shape}")
    if not np.all(np.isfinite(lg)):
        raise ValueError("heatmap_values: logits contain NaN or infinite values")
    allowed = np.ones(lg.shape[1:], dtype=bool)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != lg.shape[1:]:
            raise ValueError(f"heatmap_values: mask shape {m.shape} differs from the maps' {lg.shape[1:]}")
        if m.any():
            allowed = m
    p = np.where(allowed[None], np.exp(lg - lg[:, allowed].max()), 0.0)
    if yaw_symmetric:
        if lg.shape[0] % 2:
            raise ValueError(f"heatmap_values: yaw_symmetric needs an even number of maps, got {lg.shape[0]}")
        p = p + np.roll(p, lg.shape[0] // 2, axis=0)
    return p / p.max()


def _best(values: np.ndarray) -> GraspPixel:
    k, row, col = np.unravel_index(int(np.argmax(values)), values.shape)
    return GraspPixel(
        int(col), int(row), int(k), bin_to_theta(int(k), values.shape[0]), float(values[k, row, col])
    )


def blank_refused(
    values: Any, pixels: Sequence[tuple[int, int]], radius: float = BLANK_RADIUS_PX
) -> np.ndarray:
    """(n, H, W) values with every pixel within ``radius`` of a refused grasp pixel (row, col) zeroed in all
    maps, rescaled so the best remaining value is 1 again (the selection rule's 0.8 is relative to R).

    Why: a robot that refuses a pick (``dual_kinova`` with ``on_refusal=skip``) leaves the world as it was,
    so the same maps would choose the same grasp again; the next best grasp away from it is what is left."""
    v = np.array(values, dtype=np.float64)
    rows, cols = np.ogrid[: v.shape[1], : v.shape[2]]
    for r, c in pixels:
        v[:, (rows - r) ** 2 + (cols - c) ** 2 <= radius**2] = 0.0
    top = v.max()
    return v / top if top > 0 else v


def select_grasps(
    values: Any,
    want_p2: bool,
    radius: float = BLANK_RADIUS_PX,
    threshold: float = P2_MIN_VALUE,
) -> GraspChoice:
    """The paper's selection rule on (n, H, W) values (see :func:`heatmap_values`).

    R is the best pixel over all maps (ties: the first in (map, row, col) order). Unless p2 is wanted the
    choice is p1. For p2, every pixel within ``radius`` of R (centre distance <= radius) is blanked in all
    maps; the best remaining pixel becomes L when its value is > ``threshold``, else the choice falls back
    to p1 (``p2_refused``).
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 3 or v.size == 0:
        raise ValueError(f"select_grasps: values must be a non-empty (n, H, W) array, got shape {v.shape}")
    r = _best(v)
    if not want_p2:
        return GraspChoice(Primitive.P1, r)
    rows, cols = np.ogrid[: v.shape[1], : v.shape[2]]
    near = (rows - r.row) ** 2 + (cols - r.col) ** 2 <= radius**2
    rest = np.where(near[None], -np.inf, v)
    if not np.isfinite(rest).any():
        return GraspChoice(Primitive.P1, r, p2_refused=True)
    cand = _best(rest)
    if cand.value > threshold:
        return GraspChoice(Primitive.P2, r, cand)
    return GraspChoice(Primitive.P1, r, p2_refused=True, L_candidate=cand)


def assign_arms(choice: GraspChoice) -> GraspChoice:
    """For p2, give the right arm the grasp further right in the image (larger u, table +x), so the arms
    never cross; the two pixels the rule chose stay the same. A no-op for p1. (The paper names the best
    pixel R; which arm takes which of the two grasps is left open there.)"""
    if choice.kind is not Primitive.P2 or choice.L is None or choice.L.col <= choice.R.col:
        return choice
    return GraspChoice(Primitive.P2, choice.L, choice.R)


# ------------------------------------------------------------------------------------ pixel <-> point
def pixel_to_table_point(uv: Any, height: float, calib: CameraCalibration) -> np.ndarray:
    """Where the viewing ray of image point ``uv`` (2,) crosses the plane z = ``height`` (table frame), (3,).

    The ray, not a vertical line: C_right is a perspective camera, so a grasp seen at a pixel lies further
    from the image centre the lower it is (about 4 cm at the edge of the view for 10 cm of height)."""
    uv = np.asarray(uv, dtype=np.float64).reshape(1, 2)
    point = calib.ray_plane_points(uv, height)[0]
    if not np.isfinite(point).all():
        raise ValueError(
            f"pixel_to_table_point: the ray of pixel {uv[0].tolist()} of camera {calib.name!r} never "
            f"reaches z={height} in front of the camera"
        )
    return point


def table_point_to_pixel(points: Any, calib: CameraCalibration) -> np.ndarray:
    """(N, 3) table points -> (N, 2) continuous image coordinates (NaN behind the camera)."""
    uv, _ = calib.project(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    return uv


DepthFn = Callable[[np.ndarray], float]


def grasp_point(
    uv: Any,
    calib: CameraCalibration,
    depth_fn: DepthFn,
    placeholder_height: float,
    iterations: int = 2,
) -> tuple[np.ndarray, bool]:
    """Grasp point (3,) of pixel ``uv`` with its height from ``depth_fn`` (table xy (2,) -> z, NaN if
    unknown; at run time the SfM cylinder rule, ``perception.sfm.grasp_depth``).

    The pixel's ray first meets the plane z = ``placeholder_height``; the depth is read at that xy and the
    ray re-intersected at the height found, ``iterations`` times (the xy moves with the height, see
    :func:`pixel_to_table_point`). xy is clipped to the workspace. Returns the point and whether the depth
    was known; when it was not (NaN), the placeholder height is kept and the flag is False.
    """
    z = float(placeholder_height)
    p = pixel_to_table_point(uv, z, calib)
    ok = True
    for _ in range(max(1, iterations)):
        z_new = float(depth_fn(np.clip(p[:2], WORKSPACE_LOW[:2], WORKSPACE_HIGH[:2])))
        if not math.isfinite(z_new):
            ok = False
            break
        z = z_new
        p = pixel_to_table_point(uv, z, calib)
    p = np.clip(p, WORKSPACE_LOW, WORKSPACE_HIGH)
    return p, ok
