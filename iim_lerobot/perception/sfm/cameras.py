"""Our calibrations as COLMAP cameras, and the COLMAP reconstruction posed by them.

The views are triangulated at their *known* poses, so the cloud is metric and in the world frame; COLMAP
estimates no pose. Cropping and upscaling a view before feature extraction changes its COLMAP intrinsics
(:func:`colmap_params`), never its pose.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from iim_lerobot.geometry.camera import CameraCalibration

__all__ = ["colmap_model", "colmap_params", "known_pose_reconstruction"]


def colmap_model(calibrations: Sequence[CameraCalibration]) -> str:
    """The simplest COLMAP camera model that represents every calibration's OpenCV distortion exactly."""
    if any(c.dist[4] != 0.0 for c in calibrations):
        return "FULL_OPENCV"  # the rational model with k4 = k5 = k6 = 0 is OpenCV's 5-parameter model
    if any(c.has_distortion for c in calibrations):
        return "OPENCV"
    return "PINHOLE"


def colmap_params(
    cal: CameraCalibration, model: str, scale: int, offset: tuple[int, int] = (0, 0)
) -> list[float]:
    """COLMAP parameters of one camera for an image cropped at ``offset`` (x0, y0) and upscaled by ``scale``.

    In continuous pixel coordinates (COLMAP and this project both put the first pixel's centre at 0.5) a
    crop starting at pixel (x0, y0) moves the principal point by (-x0, -y0), and an upscaled image has
    ``K' = diag(s, s, 1) K``; distortion acts on normalized coordinates and is unchanged by either.
    """
    fx, fy = cal.K[0, 0] * scale, cal.K[1, 1] * scale
    cx, cy = (cal.K[0, 2] - offset[0]) * scale, (cal.K[1, 2] - offset[1]) * scale
    k1, k2, p1, p2, k3 = (float(v) for v in cal.dist)
    if model == "PINHOLE":
        return [fx, fy, cx, cy]
    if model == "OPENCV":
        return [fx, fy, cx, cy, k1, k2, p1, p2]
    return [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]


def known_pose_reconstruction(
    database: Path,
    names: Sequence[str],
    cals: Sequence[CameraCalibration],
    model: str,
    upscale: int,
    offsets: Sequence[tuple[int, int]],
) -> Any:
    """A reconstruction holding the database's cameras, rigs, frames and images, posed by our calibrations.

    The database ids are reused as they are, so ``triangulate_points`` finds every image where it expects
    it; the intrinsics in the database are overwritten with ours as well, since feature extraction only
    guessed them from the image size.
    """
    import pycolmap

    by_name = dict(zip(names, cals, strict=True))
    offset_of = dict(zip(names, offsets, strict=True))
    rec = pycolmap.Reconstruction()
    with pycolmap.Database.open(database) as db:
        images = db.read_all_images()
        missing = sorted(set(names) - {im.name for im in images})
        if missing:
            raise RuntimeError(f"COLMAP did not import views {missing}")
        image_of_frame = {im.frame_id: im for im in images}
        if len(image_of_frame) != len(images):  # PER_IMAGE cameras: one trivial rig and frame per image
            raise RuntimeError("COLMAP grouped several views into one frame; expected one frame per view")
        for im in images:
            cam = db.read_camera(im.camera_id)
            cam.params = colmap_params(by_name[im.name], model, upscale, offset_of[im.name])
            db.update_camera(cam)
            rec.add_camera(cam)
        for rig in db.read_all_rigs():
            rec.add_rig(rig)
        for frame in db.read_all_frames():
            cal = by_name[image_of_frame[frame.frame_id].name]
            # Each view is its own trivial rig, so rig_from_world is the camera's world-to-camera pose.
            frame.rig_from_world = pycolmap.Rigid3d(
                np.hstack([cal.R_camera_world, cal.t_camera_world[:, None]])
            )
            rec.add_frame(frame)
        for im in images:
            rec.add_image(im)
    return rec
