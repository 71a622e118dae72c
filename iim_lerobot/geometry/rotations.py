"""Quaternion helpers in MuJoCo's convention (w, x, y, z), on scipy's ``Rotation``."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of the quaternion (w, x, y, z)."""
    return Rotation.from_quat(q, scalar_first=True).as_matrix()


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical interpolation between quaternions (w, x, y, z) at fraction s."""
    if np.allclose(q0, q1):
        return q0
    key = Rotation.from_quat(np.stack([q0, q1]), scalar_first=True)
    return Slerp([0.0, 1.0], key)([s]).as_quat(scalar_first=True)[0]


def quat_from_minus_z(n: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) that maps the body's -z axis onto the unit vector n."""
    n = np.asarray(n, float) / np.linalg.norm(n)
    rot, _ = Rotation.align_vectors([n], [[0.0, 0.0, -1.0]])
    return rot.as_quat(scalar_first=True)
