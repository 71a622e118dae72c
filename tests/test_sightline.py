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
    end_action_from_sight_lines,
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


def test_sight_lines_lift_a_standing_bag_whose_skeleton_has_no_ring_planes(white_world) -> None:
    """The learned skeleton's failure, made on purpose: each ring collapsed onto its long axis (half its
    length) and moved 2.3 cm. Its TLS planes are then arbitrary and the paper's end step misses, but the
    ring centres still pick the side views' lines through the openings, and those lift the bag. The sight
    lines' action is checked on every bag tried; the two lifts are rates over chaotic rollouts: upright
    seeds 2, 0, 1 in order, stopped once the sight lines have lifted 2 bags and the TLS action has failed
    on 2, so one seed may go either way."""
    from iim_lerobot.planning.insertion import end_action_from_skeleton
    from iim_lerobot.task.actions import decode, encode
    from iim_lerobot.task.skeleton import RINGS

    w = white_world
    names = [f"side_{i:02d}" for i in range(15)]
    seeds, need, outcomes = (2, 0, 1), 2, {}
    for seed in seeds:
        w.reset(seed, pose="upright")
        snap = w.snapshot()
        images, cals = [w.render(n) for n in names], [w.calibration(n) for n in names]
        kp = w.keypoints_3d().copy()
        for idx in RINGS.values():
            ring = kp[list(idx)]
            c = ring.mean(axis=0)
            axis = np.linalg.svd(ring - c)[2][0]
            kp[list(idx)] = c + 0.5 * np.outer((ring - c) @ axis, axis) + np.array([0.015, -0.015, 0.01])
        act, reason = end_action_from_sight_lines(kp, images, cals)
        assert act is not None, (seed, reason)
        act = decode(encode(act))  # a well-formed action vector
        centres = {h: w.keypoints_3d()[list(idx)].mean(axis=0) for h, idx in RINGS.items()}
        right = max(centres, key=lambda h: centres[h][0])
        # the right arm takes the ring on the right
        assert np.linalg.norm(act.R - centres[right]) < 0.05, seed
        for n in (act.n_R, act.n_L):
            assert n[2] < -0.2, seed  # along a camera ray, down from a side view 25-55 degrees up
        sight = w.insert_and_lift(act.rings())
        w.restore(snap)
        tls, _ = end_action_from_skeleton(kp)
        tls_out = None if tls is None else w.insert_and_lift(tls.rings())
        outcomes[seed] = {"sight_lines": sight, "tls": tls_out}
        lifted = sum(o["sight_lines"]["success"] for o in outcomes.values())
        missed = sum(o["tls"] is None or not o["tls"]["success"] for o in outcomes.values())
        left = len(seeds) - len(outcomes)
        if (lifted >= need and missed >= need) or lifted + left < need or missed + left < need:
            break
    assert lifted >= need and missed >= need, outcomes
