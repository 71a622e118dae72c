"""``planning.sightline``: holes seen through the bag, the rays through them, the end step along them."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import cv2
import numpy as np
import pytest

from iim_lerobot.planning.sightline import (
    Hole,
    ring_sight_lines,
    see_through_holes,
)
from iim_lerobot.task.cameras import side_calibrations

TABLE = (150, 120, 90)  # a beige table
BAG = (235, 235, 240)


def _bag_image() -> np.ndarray:
    """A white bag on the table: one round hole (centre (100, 80), radius 9) in it, a slot open to the table
    round the bag (not a hole), a shadowed hole (table 10 % darker) and a speck too small to count."""
    img = np.full((240, 320, 3), TABLE, np.uint8)
    cv2.rectangle(img, (40, 30), (280, 200), BAG, -1)
    cv2.circle(img, (100, 80), 9, TABLE, -1)
    cv2.rectangle(img, (200, 150), (215, 200), TABLE, -1)  # reaches the bag's lower edge: table round it
    cv2.circle(img, (160, 120), 6, tuple(int(0.9 * c) for c in TABLE), -1)
    img[60, 240] = TABLE
    return img


def test_holes_are_table_seen_through_the_bag_not_the_table_round_it() -> None:
    holes = see_through_holes(_bag_image())
    assert len(holes) == 2, holes
    big, shadowed = holes  # widest first
    np.testing.assert_allclose(big.uv, (100, 80), atol=1.0)
    assert 8.0 <= big.radius_px <= 10.0
    np.testing.assert_allclose(shadowed.uv, (160, 120), atol=1.0)
    assert 5.0 <= shadowed.radius_px <= 7.0
    # the same picture channel-first and as floats in [0, 1], as LeRobot hands the side views over
    again = see_through_holes(np.moveaxis(_bag_image(), -1, 0).astype(np.float32) / 255.0)
    assert [tuple(h.uv) for h in again] == [tuple(h.uv) for h in holes]


def _ray(cam, uv) -> tuple[np.ndarray, np.ndarray]:
    o = cam.camera_center
    d = cam.backproject(np.asarray(uv, float)[None], np.array([1.0]))[0] - o
    return o, d / np.linalg.norm(d)


def test_a_lone_sight_line_aims_where_it_passes_the_ring_centre() -> None:
    cams = side_calibrations()
    cam = cams["side_03"]
    o, d = _ray(cam, (150.0, 100.0))
    side = np.cross(d, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    on_ray = o + 0.6 * d
    hole = Hole(np.array([150.0, 100.0]), 10.0, 300)
    none = [[] for _ in range(15)]
    views = list(none)
    views[3] = [hole]
    cals = [cams[f"side_{i:02d}"] for i in range(15)]
    (line,) = ring_sight_lines(views, cals, on_ray + 0.02 * side)
    np.testing.assert_allclose(line.aim, on_ray, atol=1e-9)  # the ray's point nearest the centre
    np.testing.assert_allclose(line.direction, d, atol=1e-12)
    assert line.view == 3
    assert line.offset == pytest.approx(0.02, abs=1e-9)
    depth = cam.world_to_camera(on_ray[None])[0, 2]
    assert line.radius == pytest.approx(10.0 * depth / cam.K[0, 0])  # 10 px at that depth, in metres
    assert ring_sight_lines(views, cals, on_ray + 0.08 * side) == []  # too far from the ring to be its line
