"""Selection rule, rotation bookkeeping, pixel <-> table point, placement and segmentation
(``iim_lerobot.planning.grasp_selection``, ``planning.placement``, ``perception.segmentation``)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from iim_lerobot.perception.segmentation import segment_bag
from iim_lerobot.planning import grasp_selection as gs
from iim_lerobot.planning.placement import placement_side
from iim_lerobot.task.actions import PlaceSide, Primitive
from iim_lerobot.task.cameras import TOP_SIZE, top_calibration

torch.set_num_threads(1)
N = gs.NUM_ROTATIONS
H, W = TOP_SIZE


def maps_with(peaks: list[tuple[int, int, int, float]], size=(H, W), floor: float = 0.01) -> np.ndarray:
    """Hand-made (16, H, W) values: a small floor everywhere and the given (k, row, col, value) peaks."""
    v = np.full((N, *size), floor)
    for k, row, col, val in peaks:
        v[k, row, col] = val
    return v


# ----------------------------------------------------------------------------------- selection rule
def test_r_is_the_best_pixel_over_all_maps_and_p1_by_default() -> None:
    v = maps_with([(3, 40, 50, 1.0), (9, 80, 120, 0.99)])
    c = gs.select_grasps(v, want_p2=False)
    assert c.kind is Primitive.P1 and c.L is None and not c.p2_refused
    assert (c.R.col, c.R.row, c.R.k) == (50, 40, 3)
    assert c.R.theta == pytest.approx(gs.bin_to_theta(3)) == pytest.approx(math.radians(67.5))
    np.testing.assert_allclose(c.R.uv, [50.5, 40.5])


def test_p2_takes_the_best_pixel_outside_the_5px_disc() -> None:
    # second-best at exactly 5 px (blanked, even though it is in another map), third at sqrt(26) > 5 px
    v = maps_with([(2, 60, 80, 1.0), (7, 60, 85, 0.97), (11, 61, 75, 0.96), (5, 20, 20, 0.9)])
    c = gs.select_grasps(v, want_p2=True)
    assert c.kind is Primitive.P2
    assert (c.L.col, c.L.row, c.L.k) == (75, 61, 11)
    assert c.L.theta == pytest.approx(gs.bin_to_theta(11))
    # a disc of 5 px: (3, 4) away is blanked as well, in all maps
    v = maps_with([(2, 60, 80, 1.0), (0, 63, 84, 0.99), (15, 64, 83, 0.98), (5, 20, 20, 0.9)])
    c = gs.select_grasps(v, want_p2=True)
    assert (c.L.col, c.L.row, c.L.k) == (20, 20, 5)


def test_p2_threshold_is_strictly_above_0_8_else_p1() -> None:
    at = maps_with([(0, 30, 30, 1.0), (4, 90, 140, 0.8)])
    c = gs.select_grasps(at, want_p2=True)
    assert c.kind is Primitive.P1 and c.L is None and c.p2_refused
    assert (c.L_candidate.col, c.L_candidate.row) == (140, 90) and c.L_candidate.value == pytest.approx(0.8)
    assert (c.R.col, c.R.row) == (30, 30)  # the fallback p1 keeps R
    above = maps_with([(0, 30, 30, 1.0), (4, 90, 140, 0.81)])
    assert gs.select_grasps(above, want_p2=True).kind is Primitive.P2
    # the threshold and radius are parameters of the rule
    assert gs.select_grasps(at, want_p2=True, threshold=0.7).kind is Primitive.P2
    near = maps_with([(0, 30, 30, 1.0), (4, 30, 36, 0.95), (1, 100, 10, 0.5)])
    assert gs.select_grasps(near, want_p2=True).L.col == 36
    assert gs.select_grasps(near, want_p2=True, radius=6).kind is Primitive.P1


def test_select_rejects_bad_maps() -> None:
    with pytest.raises(ValueError, match=r"\(n, H, W\)"):
        gs.select_grasps(np.zeros((H, W)), want_p2=False)


def test_heatmap_values_softmax_over_max_with_yaw_pairs_and_mask() -> None:
    lg = np.zeros((N, 4, 5))
    lg[3, 1, 2] = math.log(4.0)  # p = 4 there, 1 elsewhere; its twin map 11 adds 1
    lg[11, 1, 2] = 0.0
    v = gs.heatmap_values(lg)
    assert v[3, 1, 2] == pytest.approx(1.0) and v[11, 1, 2] == pytest.approx(1.0)
    assert v[0, 0, 0] == pytest.approx(2.0 / 5.0)
    v_raw = gs.heatmap_values(lg, yaw_symmetric=False)
    assert v_raw[0, 0, 0] == pytest.approx(0.25)
    mask = np.zeros((4, 5), bool)
    mask[3, 4] = True
    vm = gs.heatmap_values(lg, mask)
    assert vm[:, 3, 4].max() == pytest.approx(1.0) and vm[:, 1, 2].max() == 0.0
    np.testing.assert_allclose(gs.heatmap_values(lg, np.zeros((4, 5), bool)), v)  # empty mask: ignored


def test_a_grasp_is_chosen_on_the_bag_in_reach_not_at_its_best_pixel_beyond_it() -> None:
    """φ's best pixel lies on a handle beyond the workspace: the rule takes the best one in reach; with no
    film in reach it takes the best pixel in reach, never one the arms would clip to the edge."""
    from iim_lerobot.task.cameras import top_calibration

    reach = gs.reach_mask(top_calibration((H, W)))
    cols = np.flatnonzero(reach.any(axis=0))
    bag = np.zeros((H, W), bool)
    bag[50:70, cols[-1] - 5 : cols[-1] + 10] = True  # a bag across the workspace's right edge
    lg = np.zeros((N, H, W))
    lg[2, 60, cols[-1] + 5] = 5.0  # the best pixel: out of reach
    lg[6, 55, cols[-1] - 2] = 3.0  # the best in reach
    choice = gs.select_grasps(gs.heatmap_values(lg, gs.reachable_bag(bag, reach)), False)
    assert (choice.R.row, choice.R.col, choice.R.k) == (55, cols[-1] - 2, 6)
    outside = np.zeros((H, W), bool)
    outside[50:70, cols[-1] + 3 :] = True  # all of the bag beyond reach
    np.testing.assert_array_equal(gs.reachable_bag(outside, reach), reach)
    choice = gs.select_grasps(gs.heatmap_values(lg, gs.reachable_bag(outside, reach)), False)
    assert reach[choice.R.row, choice.R.col] and (choice.R.row, choice.R.col) == (55, cols[-1] - 2)
    with pytest.raises(ValueError, match=r"bag mask shape \(4, 5\).*\(120, 160\)"):
        gs.reachable_bag(np.zeros((4, 5), bool), reach)


def test_assign_arms_gives_the_right_arm_the_grasp_on_the_right() -> None:
    v = maps_with([(0, 50, 30, 1.0), (4, 50, 130, 0.9)])
    c = gs.assign_arms(gs.select_grasps(v, want_p2=True))
    assert (c.R.col, c.L.col) == (130, 30) and c.R.k == 4
    p1 = gs.select_grasps(v, want_p2=False)
    assert gs.assign_arms(p1) is p1


# ------------------------------------------------------------------------------ rotation bookkeeping
def test_angle_bins() -> None:
    assert [gs.bin_to_theta(k) for k in (0, 4, 8, 12)] == pytest.approx(
        [0, math.pi / 2 - math.pi, 0, -math.pi / 2]
    )
    for k in range(N):
        a, b = gs.theta_to_bins(gs.bin_to_theta(k))
        assert k in (a, b) and b == a + N // 2
    assert gs.theta_to_bins(math.radians(44)) == (2, 10)
    assert gs.theta_to_bins(math.radians(-89)) == (4, 12)  # -90° == +90° for parallel jaws


@pytest.mark.parametrize("k", [0, 1, 3, 5, 8, 12, 15])
def test_peak_in_rotation_k_maps_back_to_its_pixel_and_angle(k: int) -> None:
    s = gs.canvas_side((H, W))
    assert s >= math.hypot(H, W) and s % 8 == 0
    col, row = 117, 23  # off-centre, so a wrong rotation sense would land elsewhere
    q = gs.rotated_pixel(np.array([col + 0.5, row + 0.5]), k, (H, W))
    np.testing.assert_allclose(gs.original_pixel(q, k, (H, W)), [col + 0.5, row + 0.5], atol=1e-9)
    # a smooth peak centred on q (a one-pixel spike would be smeared by the bilinear read-back)
    rows, cols = np.mgrid[0:s, 0:s] + 0.5
    copies = torch.full((N, 1, s, s), -8.0)
    copies[k, 0] = torch.from_numpy(8.0 * np.exp(-((cols - q[0]) ** 2 + (rows - q[1]) ** 2) / 4.5))
    logits = gs.copies_to_maps(copies, (H, W))[0].numpy()
    choice = gs.select_grasps(gs.heatmap_values(logits, yaw_symmetric=False), want_p2=False)
    assert (choice.R.col, choice.R.row, choice.R.k) == (col, row, k)
    assert choice.R.theta == pytest.approx(gs.bin_to_theta(k))


@pytest.mark.parametrize("k", [1, 3, 6, 13])
def test_copy_k_turns_yaw_a_k_into_yaw_0(k: int) -> None:
    """Handedness: a bar drawn along table yaw a_k (image direction (cos a, -sin a)) lies along +u in copy k,
    at the place rotated_pixel predicts."""
    a = gs.rotation_angles()[k]
    img = np.zeros((H, W), np.float32)
    c = np.array([100.0, 40.0])
    d = np.array([math.cos(a), -math.sin(a)])
    p0, p1 = np.round(c - 15 * d - 0.5).astype(int), np.round(c + 15 * d - 0.5).astype(int)
    cv2.line(img, tuple(int(x) for x in p0), tuple(int(x) for x in p1), 1.0, 1)
    copy = gs.rotate_to_copies(torch.from_numpy(img)[None, None])[k, 0].numpy()
    rows, cols = np.nonzero(copy > 0.3)
    pts = np.stack([cols + 0.5, rows + 0.5], axis=1)
    centred = pts - pts.mean(axis=0)
    axis = np.linalg.eigh(centred.T @ centred)[1][:, -1]
    assert abs(axis[0]) > 0.99, axis  # horizontal
    np.testing.assert_allclose(pts.mean(axis=0), gs.rotated_pixel(c, k, (H, W)), atol=1.0)


def test_copies_keep_every_pixel_on_the_canvas() -> None:
    img = torch.ones(1, 1, H, W)
    copies = gs.rotate_to_copies(img)
    # the whole image survives every rotation (area preserved up to interpolation at the border)
    assert torch.allclose(copies.sum(dim=(1, 2, 3)), torch.full((N,), float(H * W)), rtol=0.02)


# ------------------------------------------------------------------------------------ pixel <-> point
def test_pixel_to_table_point_inverts_projection_at_the_given_height() -> None:
    cal = top_calibration()
    pts = np.array([[0.2, -0.15, 0.0], [-0.3, 0.2, 0.12], [0.05, 0.05, 0.3]])
    uv = gs.table_point_to_pixel(pts, cal)
    for p, q in zip(pts, uv, strict=True):
        np.testing.assert_allclose(gs.pixel_to_table_point(q, p[2], cal), p, atol=1e-9)
    # perspective: the same pixel seen higher up is nearer the optical axis
    high = gs.pixel_to_table_point(uv[0], 0.1, cal)
    assert 0 < high[0] < pts[0, 0]


def test_grasp_point_reads_depth_on_the_ray() -> None:
    cal = top_calibration()
    uv = np.array([130.5, 25.5])  # near a corner of the workspace, where the ray leans most
    seen = []

    def depth(xy: np.ndarray) -> float:
        seen.append(xy.copy())
        return 0.08

    p, ok = gs.grasp_point(uv, cal, depth, placeholder_height=0.0)
    assert ok and p[2] == pytest.approx(0.08)
    np.testing.assert_allclose(gs.table_point_to_pixel(p[None], cal)[0], uv, atol=1e-6)
    np.testing.assert_allclose(seen[0], gs.pixel_to_table_point(uv, 0.0, cal)[:2])  # first read: placeholder
    p, ok = gs.grasp_point(uv, cal, lambda xy: float("nan"), placeholder_height=0.03)
    assert not ok and p[2] == pytest.approx(0.03)


# ----------------------------------------------------------------------------------------- placement
def _mask_with_areas(left: int, right: int) -> np.ndarray:
    """A (H, W) mask with ``left`` pixels in the left half and ``right`` in the right half (row by row)."""
    halves = [np.zeros(H * (W // 2), bool), np.zeros(H * (W // 2), bool)]
    halves[0][:left], halves[1][:right] = True, True
    return np.concatenate([h.reshape(H, W // 2) for h in halves], axis=1)


@pytest.mark.parametrize(
    ("ratio", "side"), [(0.4, PlaceSide.LEFT), (1.0, PlaceSide.STAY), (2.5, PlaceSide.RIGHT)]
)
def test_placement_rule_on_synthetic_masks(ratio: float, side: PlaceSide) -> None:
    right = 2000
    m = _mask_with_areas(int(round(ratio * right)), right)
    assert m[:, : W // 2].sum() / m[:, W // 2 :].sum() == pytest.approx(ratio)
    assert placement_side(m) is side


def test_placement_through_segmentation_of_a_drawn_bag() -> None:
    rng = np.random.default_rng(0)
    img = np.clip(np.array([0.62, 0.55, 0.46]) + rng.normal(0, 0.01, (H, W, 3)), 0, 1)
    img[30:90, 95:150] = (0.93, 0.93, 0.95)  # all on the right: left / right = 0 -> the left place point
    mask = segment_bag(img)
    assert mask[30:90, 95:150].mean() > 0.95 and mask.sum() < 1.05 * 60 * 55
    assert placement_side(mask) is PlaceSide.LEFT


# -------------------------------------------------------------------------------------- segmentation
def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_segmentation_matches_the_rendered_bag_mask(white_world) -> None:
    for seed in (0, 1):
        white_world.reset(seed)
        img = white_world.render("top")
        truth = white_world.bag_mask("top")
        assert _iou(segment_bag(img), truth) > 0.95
        chw = torch.from_numpy(img).permute(2, 0, 1).float() / 255  # LeRobot's layout gives the same mask
        assert np.array_equal(segment_bag(chw), segment_bag(img))


@pytest.mark.slow
@pytest.mark.parametrize("bag", ["red", "black", "grey"])
def test_segmentation_on_every_bag_colour(bag: str) -> None:
    from iim_lerobot.sim.variants import VARIANTS
    from iim_lerobot.sim.world import BagWorld

    world = BagWorld(VARIANTS[bag])
    try:
        for seed in (0, 1):
            world.reset(seed)
            assert _iou(segment_bag(world.render("top")), world.bag_mask("top")) > 0.95
    finally:
        world.close()


def test_segmentation_input_errors() -> None:
    with pytest.raises(ValueError, match="HxWx3 or 3xHxW"):
        segment_bag(np.zeros((H, W)))
    with pytest.raises(ValueError, match="NaN"):
        segment_bag(np.full((H, W, 3), np.nan))


def test_refused_grasps_are_blanked_in_every_map_and_the_rest_rescaled() -> None:
    v = np.zeros((16, 40, 50))
    v[3, 10, 10] = 1.0  # the refused grasp
    v[7, 10, 15] = 0.95  # exactly 5 px from it, in another map: blanked too
    v[9, 14, 14] = 0.45  # 5.7 px away: kept
    v[12, 30, 40] = 0.5
    out = gs.blank_refused(v, [(10, 10)])
    assert out[3, 10, 10] == 0 and out[7, 10, 15] == 0
    assert out[12, 30, 40] == 1.0 and out[9, 14, 14] == pytest.approx(
        0.9
    )  # rescaled: the rule's 0.8 is relative
    choice = gs.select_grasps(out, want_p2=True)
    assert (choice.R.row, choice.R.col, choice.R.k) == (30, 40, 12)
    assert choice.kind is Primitive.P2 and (choice.L.row, choice.L.col) == (14, 14)
    assert gs.select_grasps(v, want_p2=False).R.col == 10  # without the refusal the same grasp again
    assert np.array_equal(gs.blank_refused(v, []), v)
