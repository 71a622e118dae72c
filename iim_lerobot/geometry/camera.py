"""Camera calibrations: the one calibration format of iim-lerobot, and pinhole projection helpers.

Every camera of the simulator exports a :class:`CameraCalibration`; the SfM and triangulation code consume
them. This module is the single documented calibration format of the project.

Conventions
-----------
* **Camera frame (OpenCV).** x points right in the image, y points down, z points forward (along the optical
  axis). A point in front of the camera has z > 0; ``depth`` always means this z (not the Euclidean range).
* **Pose.** ``T_world_camera`` is the 4x4 homogeneous *camera-to-world* transform: a point ``X_c`` in the
  camera frame maps to ``X_w = R_wc @ X_c + t_wc`` where ``R_wc = T[:3, :3]`` and ``t_wc = T[:3, 3]`` (the
  camera centre in world coordinates). The world-to-camera transform is ``R_cw = R_wc.T``,
  ``t_cw = -R_wc.T @ t_wc``.
* **Intrinsics.** ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels (``s`` is the skew, 0 in the sim).
* **Pixel coordinates are continuous.** Pixel ``(col, row)`` of an image array ``img[row, col]`` covers
  ``u in [col, col + 1)`` and ``v in [row, row + 1)``; its centre is ``(col + 0.5, row + 0.5)``. The image
  spans ``[0, width) x [0, height)``, and the image centre is ``(width / 2, height / 2)``. OpenCV's
  projection functions compute with whatever K they are given, so they agree with this module numerically;
  only when reading a value of an array at ``(u, v)`` with a routine whose pixel centres are integers (e.g.
  ``cv2.remap``) subtract 0.5 from u and v.
* **Distortion.** ``dist = (k1, k2, p1, p2, k3)``, the OpenCV radial-tangential model; all zeros in the sim.
  :meth:`CameraCalibration.project` applies it (matching ``cv2.projectPoints``); ``projection_matrix`` is
  the distortion-free pinhole part only.

File format ``iim-camera-v1``
----------------------------
One UTF-8 JSON file holds any number of cameras::

    {
      "format": "iim-camera-v1",
      "convention": "opencv camera-to-world",
      "cameras": {
        "<name>": {
          "name": "<name>",                        # must equal the key
          "width": 640, "height": 480,             # image size in pixels (positive integers)
          "K": [[fx, s, cx], [0, fy, cy], [0, 0, 1]],
          "T_world_camera": [[r00, r01, r02, tx], [r10, r11, r12, ty], [r20, r21, r22, tz], [0, 0, 0, 1]],
          "dist": [k1, k2, p1, p2, k3]
        },
        ...
      }
    }

All numbers are plain JSON numbers (finite; no NaN/Infinity). Every camera field is required and no other
field is allowed; :func:`load_calibrations` raises a ``ValueError`` naming the offending key, camera or
field otherwise. A file that another convention produced must not claim this format: change ``format``
when the layout or a convention changes.

MuJoCo cameras
--------------
MuJoCo cameras look along their local -z axis with +y up. :func:`from_mujoco_camera` converts a MuJoCo
camera pose (``data.cam_xpos``, ``data.cam_xmat``) and vertical field of view (``model.cam_fovy``) to this
convention; :func:`from_mujoco_model` reads those arrays for you.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FORMAT",
    "CONVENTION",
    "CameraCalibration",
    "from_mujoco_camera",
    "from_mujoco_model",
    "intrinsics_from_fovy",
    "save_calibrations",
    "load_calibrations",
]

FORMAT = "iim-camera-v1"
"""Value of the ``format`` key of a calibration file."""

CONVENTION = "opencv camera-to-world"
"""Value of the ``convention`` key of a calibration file."""

_FIELDS = ("name", "width", "height", "K", "T_world_camera", "dist")

# MuJoCo camera axes (x right, y up, z backward) -> OpenCV camera axes (x right, y down, z forward).
_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])

_ROT_TOL = 1e-6


def _as_float_array(value: Any, field: str, shape: tuple[int, ...], who: str) -> np.ndarray:
    """Convert ``value`` to a read-only float64 copy of the given shape, or raise a ValueError naming it."""
    try:
        arr = np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{who}: field {field!r} must be numeric with shape {shape}: {exc}") from exc
    if arr.shape != shape:
        raise ValueError(f"{who}: field {field!r} must have shape {shape}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{who}: field {field!r} must be finite, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def _as_points(points: Any, cols: int, what: str) -> np.ndarray:
    """Convert ``points`` to a float64 (N, cols) array, or raise a ValueError naming ``what``."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise ValueError(f"{what} must have shape (N, {cols}), got shape {arr.shape}")
    return arr


@dataclass(frozen=True)
class CameraCalibration:
    """Intrinsics and pose of one camera, in the OpenCV convention (see the module docstring).

    The array fields are stored as read-only float64 copies, so a calibration can be shared safely.

    Attributes:
        name: Camera name (the key in a calibration file).
        width: Image width in pixels.
        height: Image height in pixels.
        K: 3x3 intrinsic matrix in pixels, ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
        T_world_camera: 4x4 camera-to-world transform (camera frame: x right, y down, z forward).
        dist: The 5 OpenCV distortion coefficients ``(k1, k2, p1, p2, k3)``; zeros in the sim.
    """

    name: str
    width: int
    height: int
    K: np.ndarray
    T_world_camera: np.ndarray
    dist: np.ndarray

    def __post_init__(self) -> None:
        """Validate every field and freeze the arrays; raise ValueError naming the bad field and shape."""
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"CameraCalibration: field 'name' must be a non-empty str, got {self.name!r}")
        who = f"CameraCalibration {self.name!r}"
        for field in ("width", "height"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value <= 0:
                raise ValueError(f"{who}: field {field!r} must be a positive int, got {value!r}")
            object.__setattr__(self, field, int(value))

        K = _as_float_array(self.K, "K", (3, 3), who)
        if K[1, 0] != 0.0 or K[2, 0] != 0.0 or K[2, 1] != 0.0 or K[2, 2] != 1.0:
            raise ValueError(f"{who}: field 'K' must be upper triangular with K[2, 2] = 1, got {K.tolist()}")
        if K[0, 0] <= 0.0 or K[1, 1] <= 0.0:
            raise ValueError(f"{who}: field 'K' must have positive focal lengths, got {K.tolist()}")

        T = _as_float_array(self.T_world_camera, "T_world_camera", (4, 4), who)
        if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError(
                f"{who}: field 'T_world_camera' must have last row [0, 0, 0, 1], got {T[3].tolist()}"
            )
        R = T[:3, :3]
        ortho_err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        if ortho_err > _ROT_TOL or np.linalg.det(R) <= 0.0:
            raise ValueError(
                f"{who}: field 'T_world_camera' must hold a proper rotation (orthonormal, det +1); "
                f"max |R^T R - I| = {ortho_err:.3g}, det = {np.linalg.det(R):.6g}"
            )

        dist = _as_float_array(self.dist, "dist", (5,), who)

        object.__setattr__(self, "K", K)
        object.__setattr__(self, "T_world_camera", T)
        object.__setattr__(self, "dist", dist)

    def __eq__(self, other: object) -> bool:
        """Exact equality of every field (arrays compared element-wise)."""
        if not isinstance(other, CameraCalibration):
            return NotImplemented
        return (
            self.name == other.name
            and self.width == other.width
            and self.height == other.height
            and np.array_equal(self.K, other.K)
            and np.array_equal(self.T_world_camera, other.T_world_camera)
            and np.array_equal(self.dist, other.dist)
        )

    def __hash__(self) -> int:
        """Hash consistent with :meth:`__eq__` (the arrays are read-only, so this is stable)."""
        return hash(
            (
                self.name,
                self.width,
                self.height,
                self.K.tobytes(),
                self.T_world_camera.tobytes(),
                self.dist.tobytes(),
            )
        )

    # ----------------------------------------------------------------------------------------- pose

    @property
    def R_world_camera(self) -> np.ndarray:
        """3x3 camera-to-world rotation (its columns are the camera x, y, z axes in world coordinates)."""
        return self.T_world_camera[:3, :3].copy()

    @property
    def camera_center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return self.T_world_camera[:3, 3].copy()

    @property
    def R_camera_world(self) -> np.ndarray:
        """3x3 world-to-camera rotation ``R_cw = R_wc.T``."""
        return self.T_world_camera[:3, :3].T.copy()

    @property
    def t_camera_world(self) -> np.ndarray:
        """(3,) world-to-camera translation ``t_cw = -R_wc.T @ t_wc`` (so ``X_c = R_cw @ X_w + t_cw``)."""
        return -self.T_world_camera[:3, :3].T @ self.T_world_camera[:3, 3]

    @property
    def T_camera_world(self) -> np.ndarray:
        """4x4 world-to-camera transform, the inverse of ``T_world_camera``."""
        T = np.eye(4)
        T[:3, :3] = self.R_camera_world
        T[:3, 3] = self.t_camera_world
        return T

    @property
    def projection_matrix(self) -> np.ndarray:
        """3x4 pinhole projection ``P = K [R_cw | t_cw]`` (ignores ``dist``; continuous pixel coordinates)."""
        return self.K @ np.hstack([self.R_camera_world, self.t_camera_world[:, None]])

    @property
    def has_distortion(self) -> bool:
        """True when any distortion coefficient is non-zero."""
        return bool(np.any(self.dist != 0.0))

    # ----------------------------------------------------------------------------------- projection

    def world_to_camera(self, points_world: Any) -> np.ndarray:
        """Transform (N, 3) world points to (N, 3) points in the OpenCV camera frame."""
        pts = _as_points(points_world, 3, "points_world")
        return pts @ self.R_camera_world.T + self.t_camera_world

    def camera_to_world(self, points_camera: Any) -> np.ndarray:
        """Transform (N, 3) points in the OpenCV camera frame to (N, 3) world points."""
        pts = _as_points(points_camera, 3, "points_camera")
        return pts @ self.T_world_camera[:3, :3].T + self.T_world_camera[:3, 3]

    def project(self, points_world: Any) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to pixels.

        Args:
            points_world: (N, 3) points in world coordinates.

        Returns:
            ``(uv, depth)``: ``uv`` (N, 2) continuous pixel coordinates (distortion applied; equal to
            ``cv2.projectPoints`` with the same K and dist), and ``depth``
            (N,) the z coordinate in the camera frame. Points at or behind the camera have ``depth <= 0``
            and ``uv`` NaN (so :meth:`in_image` rejects them).
        """
        pc = self.world_to_camera(points_world)
        depth = pc[:, 2].copy()
        front = depth > 0.0
        xy = np.full((pc.shape[0], 2), np.nan)
        xy[front] = pc[front, :2] / depth[front, None]
        if self.has_distortion:
            xy = self._distort(xy)
        uv = xy @ self.K[:2, :2].T + self.K[:2, 2]
        return uv, depth

    def backproject(self, uv: Any, depth: Any) -> np.ndarray:
        """Lift pixels with known depth back to world points (the inverse of :meth:`project`).

        Args:
            uv: (N, 2) continuous pixel coordinates.
            depth: (N,) z coordinate in the camera frame of each point (not the Euclidean range).

        Returns:
            (N, 3) world points. With non-zero ``dist`` the distortion is inverted by fixed-point iteration
            (as ``cv2.undistortPoints`` does), which is exact to ~1e-12 for moderate lens distortion.
        """
        uv = _as_points(uv, 2, "uv")
        depth = np.asarray(depth, dtype=np.float64)
        if depth.shape != (uv.shape[0],):
            raise ValueError(f"depth must have shape ({uv.shape[0]},) to match uv, got shape {depth.shape}")
        K_inv = np.linalg.inv(self.K)
        xy = uv @ K_inv[:2, :2].T + K_inv[:2, 2]
        if self.has_distortion:
            xy = self._undistort(xy)
        pc = np.column_stack([xy * depth[:, None], depth])
        return self.camera_to_world(pc)

    def ray_plane_points(self, uv: Any, z: float) -> np.ndarray:
        """(N, 2) pixels -> (N, 3) world points where each pixel's viewing ray crosses the plane z = ``z``.

        NaN rows for rays parallel to the plane or meeting it behind the camera: a pixel of a perspective
        view lies further from the image centre the lower its point is, so the plane's height matters.
        """
        uv = _as_points(uv, 2, "uv")
        centre = self.camera_center
        rays = self.backproject(uv, np.ones(uv.shape[0])) - centre
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (float(z) - centre[2]) / rays[:, 2]
        t = np.where(np.isfinite(t) & (t > 0) & (np.abs(rays[:, 2]) > 1e-9), t, np.nan)
        return centre + t[:, None] * rays

    def in_image(self, uv: Any, margin: float = 0.0) -> np.ndarray:
        """Boolean (N,) mask of pixels inside the image, ``margin <= u < width - margin`` (same for v).

        NaN coordinates (points behind the camera, see :meth:`project`) are outside.
        """
        uv = _as_points(uv, 2, "uv")
        u, v = uv[:, 0], uv[:, 1]
        with np.errstate(invalid="ignore"):
            return (u >= margin) & (u < self.width - margin) & (v >= margin) & (v < self.height - margin)

    def _distort(self, xy: np.ndarray) -> np.ndarray:
        """Apply the OpenCV (k1, k2, p1, p2, k3) model to normalized image coordinates."""
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.column_stack([xd, yd])

    def _undistort(self, xy_d: np.ndarray, iterations: int = 100) -> np.ndarray:
        """Invert :meth:`_distort` by fixed-point iteration (the scheme of ``cv2.undistortPoints``)."""
        k1, k2, p1, p2, k3 = self.dist
        xd, yd = xy_d[:, 0], xy_d[:, 1]
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            x_new, y_new = (xd - dx) / radial, (yd - dy) / radial
            step = max(
                float(np.max(np.abs(x_new - x), initial=0.0)), float(np.max(np.abs(y_new - y), initial=0.0))
            )
            x, y = x_new, y_new
            if step < 1e-15:
                break
        return np.column_stack([x, y])

    # -------------------------------------------------------------------------------- serialization

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict of plain lists, ints, floats and str: one camera entry of the file format."""
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "T_world_camera": self.T_world_camera.tolist(),
            "dist": self.dist.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CameraCalibration:
        """Build a calibration from :meth:`to_dict` output; ValueError names a missing or unknown field."""
        if not isinstance(data, Mapping):
            raise ValueError(f"camera entry must be a JSON object, got {type(data).__name__}")
        who = f"camera {data.get('name', '<unnamed>')!r}"
        missing = [f for f in _FIELDS if f not in data]
        if missing:
            raise ValueError(f"{who}: missing field(s) {missing} (required: {list(_FIELDS)})")
        unknown = sorted(set(data) - set(_FIELDS))
        if unknown:
            raise ValueError(f"{who}: unknown field(s) {unknown} (allowed: {list(_FIELDS)})")
        return cls(
            name=data["name"],
            width=data["width"],
            height=data["height"],
            K=data["K"],
            T_world_camera=data["T_world_camera"],
            dist=data["dist"],
        )


# ------------------------------------------------------------------------------------------- MuJoCo


def intrinsics_from_fovy(width: int, height: int, fovy_deg: float) -> np.ndarray:
    """3x3 K of a MuJoCo-style perspective camera with vertical field of view ``fovy_deg`` and square pixels.

    ``fy = (height / 2) / tan(fovy / 2)``, ``fx = fy``, ``cx = width / 2``, ``cy = height / 2``, in continuous
    pixel coordinates (pixel ``(col, row)`` covers ``[col, col + 1) x [row, row + 1)``).
    """
    fovy = float(fovy_deg)
    if not 0.0 < fovy < 180.0:
        raise ValueError(f"fovy_deg must be in (0, 180), got {fovy_deg!r}")
    f = (height / 2.0) / math.tan(math.radians(fovy) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def from_mujoco_camera(
    name: str,
    width: int,
    height: int,
    fovy_deg: float,
    cam_xpos: Any,
    cam_xmat: Any,
) -> CameraCalibration:
    """Calibration of a MuJoCo perspective camera, converted to the OpenCV convention.

    MuJoCo cameras look along their local -z axis with +y up; ``cam_xmat`` is their 3x3 camera-to-world
    rotation (``data.cam_xmat[i]``: row-major, flat 9 or 3x3) and ``cam_xpos`` their world position
    (``data.cam_xpos[i]``). The OpenCV rotation is ``R_wc = cam_xmat @ diag(1, -1, -1)``.

    The intrinsics follow MuJoCo's renderer for a camera defined by ``fovy`` (vertical field of view, in
    degrees, ``model.cam_fovy[i]``) and square pixels: ``fy = (height / 2) / tan(fovy / 2)``, ``fx = fy``,
    ``cx = width / 2``, ``cy = height / 2``. These are *continuous* pixel coordinates: pixel ``(col, row)``
    of the rendered array ``img[row, col]`` covers ``u in [col, col + 1)``, ``v in [row, row + 1)`` (its
    centre is ``(col + 0.5, row + 0.5)``). Cameras defined by ``sensorsize``/``focal`` are not covered (use
    :func:`from_mujoco_model`, which refuses them).

    Args:
        name: Camera name.
        width: Rendered image width in pixels.
        height: Rendered image height in pixels.
        fovy_deg: Vertical field of view in degrees.
        cam_xpos: (3,) camera position in world coordinates.
        cam_xmat: (9,) or (3, 3) camera-to-world rotation in MuJoCo's camera convention.
    """
    who = f"from_mujoco_camera({name!r})"
    xpos = np.asarray(cam_xpos, dtype=np.float64)
    if xpos.shape != (3,):
        raise ValueError(f"{who}: cam_xpos must have shape (3,), got shape {xpos.shape}")
    xmat = np.asarray(cam_xmat, dtype=np.float64)
    if xmat.shape not in ((9,), (3, 3)):
        raise ValueError(f"{who}: cam_xmat must have shape (9,) or (3, 3), got shape {xmat.shape}")
    T = np.eye(4)
    T[:3, :3] = xmat.reshape(3, 3) @ _MJ_TO_CV
    T[:3, 3] = xpos
    return CameraCalibration(
        name=name,
        width=width,
        height=height,
        K=intrinsics_from_fovy(width, height, fovy_deg),
        T_world_camera=T,
        dist=np.zeros(5),
    )


def from_mujoco_model(model: Any, data: Any, camera: str | int, width: int, height: int) -> CameraCalibration:
    """Calibration of camera ``camera`` (name or id) of a MuJoCo model, at the pose held in ``data``.

    ``data`` must be up to date (after ``mj_forward`` or ``mj_step``). Raises ValueError for an unknown
    camera, an orthographic camera, or one whose intrinsics come from ``sensorsize``/``focal``, not ``fovy``.
    """
    import mujoco  # local import: the rest of this module does not need MuJoCo

    if isinstance(camera, str):
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise ValueError(f"MuJoCo model has no camera named {camera!r}")
    else:
        cam_id = int(camera)
        if not 0 <= cam_id < model.ncam:
            raise ValueError(f"MuJoCo camera id {cam_id} out of range [0, {model.ncam})")
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, cam_id) or f"camera{cam_id}"
    projection = getattr(model, "cam_projection", None)
    if projection is not None and int(projection[cam_id]) != 0:
        raise ValueError(f"MuJoCo camera {name!r} is not a perspective camera")
    orthographic = getattr(model, "cam_orthographic", None)
    if orthographic is not None and int(orthographic[cam_id]) != 0:
        raise ValueError(f"MuJoCo camera {name!r} is orthographic")
    if np.any(np.asarray(model.cam_sensorsize[cam_id]) != 0.0):
        raise ValueError(f"MuJoCo camera {name!r} uses sensorsize/focal intrinsics, not fovy")
    return from_mujoco_camera(
        name, width, height, float(model.cam_fovy[cam_id]), data.cam_xpos[cam_id], data.cam_xmat[cam_id]
    )


# ---------------------------------------------------------------------------------------------- files


def save_calibrations(path: str | os.PathLike[str], cams: Mapping[str, CameraCalibration]) -> None:
    """Write ``cams`` to one ``iim-camera-v1`` JSON file (see the module docstring), atomically.

    Each key must equal its camera's ``name``.
    """
    entries: dict[str, Any] = {}
    for key, cam in cams.items():
        if not isinstance(cam, CameraCalibration):
            raise ValueError(f"camera {key!r}: expected a CameraCalibration, got {type(cam).__name__}")
        if key != cam.name:
            raise ValueError(f"camera key {key!r} differs from its name {cam.name!r}")
        entries[key] = cam.to_dict()
    doc = {"format": FORMAT, "convention": CONVENTION, "cameras": entries}
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; calibration files are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_calibrations(
    path: str | os.PathLike[str], required: Iterable[str] | None = None
) -> dict[str, CameraCalibration]:
    """Read an ``iim-camera-v1`` JSON file written by :func:`save_calibrations`.

    Args:
        path: The file.
        required: Camera names that must be present.

    Returns:
        ``{name: CameraCalibration}`` in file order.

    Raises:
        ValueError: naming the problem: a wrong or missing ``format`` / ``convention`` key, a camera with a
            missing, unknown or malformed field, a key that differs from its camera's name, or a required view
            that is missing.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: top level must be a JSON object, got {type(doc).__name__}")
    if doc.get("format") != FORMAT:
        raise ValueError(f"{path}: key 'format' must be {FORMAT!r}, got {doc.get('format')!r}")
    if doc.get("convention") != CONVENTION:
        raise ValueError(f"{path}: key 'convention' must be {CONVENTION!r}, got {doc.get('convention')!r}")
    entries = doc.get("cameras")
    if not isinstance(entries, dict):
        raise ValueError(f"{path}: key 'cameras' must be a JSON object of cameras, got {entries!r}")
    cams: dict[str, CameraCalibration] = {}
    for key, entry in entries.items():
        try:
            cam = CameraCalibration.from_dict(entry)
        except ValueError as exc:
            raise ValueError(f"{path}: camera {key!r}: {exc}") from exc
        if cam.name != key:
            raise ValueError(f"{path}: camera key {key!r} differs from its name {cam.name!r}")
        cams[key] = cam
    if required is not None:
        missing = [name for name in required if name not in cams]
        if missing:
            raise ValueError(f"{path}: missing required camera view(s) {missing}; file has {sorted(cams)}")
    return cams
