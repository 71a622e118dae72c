"""PBPose's labels: camera placement, the mesh's mirror symmetries, the view-canonical keypoints, their
projection with COCO visibility and the bounding box."""

from __future__ import annotations

from typing import Any

import numpy as np

from iim_lerobot.perception.pbpose.config import DEPTH_TOLERANCE, OCCLUDED, VISIBLE
from iim_lerobot.task import cameras as rig
from iim_lerobot.task.skeleton import KEYPOINT_INDEX, LEFT_RING, RIGHT_RING

_LEFT_GROUP = (*LEFT_RING, KEYPOINT_INDEX["left_side_mid"], KEYPOINT_INDEX["bottom_left"])
_RIGHT_GROUP = (*RIGHT_RING, KEYPOINT_INDEX["right_side_mid"], KEYPOINT_INDEX["bottom_right"])


def look_at_quat(pos: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) at ``pos`` looking at ``target``, rolled by ``roll`` rad."""
    import mujoco

    xy = rig.look_at_xyaxes(pos, target)
    x, y = xy[:3], xy[3:]
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    mat = np.stack([x, y, np.cross(x, y)], axis=1)  # columns: camera axes in the world
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, mat.reshape(-1))
    return q


def mirror_permutations(points: np.ndarray) -> dict[str, np.ndarray]:
    """Vertex permutations of the rest mesh under its symmetries (``SYMMETRIES``): vertex ``i`` maps to
    the vertex at its mirror image (x -> -x: left-right, y -> -y: front-back layer)."""

    def match(q: np.ndarray) -> np.ndarray:
        d = np.linalg.norm(q[:, None, :] - points[None, :, :], axis=2)
        j = d.argmin(axis=1)
        if d[np.arange(len(q)), j].max() > 1e-6:
            raise ValueError("bag mesh is not mirror-symmetric: PBPose's canonical labels need it to be")
        return j

    px = match(points * [-1.0, 1.0, 1.0])
    py = match(points * [1.0, -1.0, 1.0])
    ident = np.arange(len(points))
    return {"identity": ident, "left_right": px, "front_back": py, "both": px[py]}


def canonical_keypoint_vertices(
    vertices: np.ndarray, keypoint_vertex: np.ndarray, perms: dict[str, np.ndarray], cal: Any
) -> tuple[np.ndarray, int]:
    """The view-canonical keypoint vertices (see the package docstring) and the ``SYMMETRIES`` index used.

    Front/back: the film layer nearer the camera (mean camera depth of the front layer's own vertices
    against their mirror images) is the front. Left/right: the side whose ring, side point and bottom
    corner project further left is the left."""
    front = np.flatnonzero(perms["front_back"] != np.arange(len(vertices)))
    front = front[front < perms["front_back"][front]]  # one vertex of each front/back pair
    zc = cal.world_to_camera(vertices)[:, 2]
    flip_fb = zc[perms["front_back"][front]].mean() < zc[front].mean()
    kv = perms["front_back"][keypoint_vertex] if flip_fb else keypoint_vertex
    uv, _ = cal.project(vertices[kv])
    u = np.nan_to_num(uv[:, 0], nan=0.0)
    flip_lr = u[list(_LEFT_GROUP)].mean() > u[list(_RIGHT_GROUP)].mean()
    if flip_lr:
        kv = perms["left_right"][kv]
    return kv, int(flip_lr) + 2 * int(flip_fb)


def project_keypoints(points: np.ndarray, cal: Any, depth: np.ndarray) -> np.ndarray:
    """(N, 3) float32: pixel x, y and COCO visibility (2 seen, 1 hidden inside the image, 0 outside),
    by the same depth test as ``BagWorld.keypoints_2d``."""
    uv, z = cal.project(points)
    out = np.zeros((len(points), 3), dtype=np.float32)
    out[:, :2] = np.nan_to_num(uv, nan=-1.0)
    inside = cal.in_image(uv) & (z > 0)
    for i in np.flatnonzero(inside):
        u, v = int(uv[i, 0]), int(uv[i, 1])
        out[i, 2] = VISIBLE if z[i] <= depth[v, u] + DEPTH_TOLERANCE else OCCLUDED
    return out


def bbox_from(keypoints: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """COCO box (x, y, width, height) float32: the bag mask's box joined with the keypoints inside the
    image (a ring can be hidden behind the filler, the mask alone would cut it), clipped to the image."""
    h, w = mask.shape
    xs, ys = [], []
    if mask.any():
        rows, cols = np.nonzero(mask)
        xs += [cols.min(), cols.max() + 1]
        ys += [rows.min(), rows.max() + 1]
    inside = keypoints[:, 2] > 0
    xs += list(keypoints[inside, 0])
    ys += list(keypoints[inside, 1])
    if not xs:
        return np.zeros(4, dtype=np.float32)
    x0, x1 = np.clip([min(xs), max(xs)], 0, w)
    y0, y1 = np.clip([min(ys), max(ys)], 0, h)
    return np.array([x0, y0, x1 - x0, y1 - y0], dtype=np.float32)
