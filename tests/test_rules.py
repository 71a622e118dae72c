"""The paper's rules: the placement side from the top-view mask, TLS ring planes, ring clearance."""

import numpy as np
import pytest

from iim_lerobot.geometry.planes import fit_ring_plane, point_in_polygon, ring_aim_point
from iim_lerobot.planning.placement import placement_side
from iim_lerobot.task.actions import PlaceSide


def _mask(left_px: int, right_px: int, h: int = 20, w: int = 40) -> np.ndarray:
    m = np.zeros((h, w), dtype=bool)
    m[:, : w // 2].flat[:left_px] = True
    right = np.zeros((h, w - w // 2), dtype=bool)
    right.flat[:right_px] = True
    m[:, w // 2 :] = right
    assert m[:, : w // 2].sum() == left_px and m[:, w // 2 :].sum() == right_px
    return m


@pytest.mark.parametrize(
    "left,right,want",
    [(40, 100, PlaceSide.LEFT), (100, 100, PlaceSide.STAY), (250, 100, PlaceSide.RIGHT)],
)
def test_placement_side_by_area_ratio(left, right, want):
    assert placement_side(_mask(left, right)) is want


def test_placement_side_rejects_non_2d():
    with pytest.raises(ValueError, match="2-D"):
        placement_side(np.zeros((4, 4, 3), dtype=bool))


def _hexagon(normal: np.ndarray, centre: np.ndarray, r: float) -> np.ndarray:
    n = normal / np.linalg.norm(normal)
    e1 = np.cross(n, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    t = np.arange(6) * np.pi / 3
    return centre + r * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)


def test_fit_ring_plane_recovers_tilted_plane_and_hexagon_area():
    n = np.array([0.3, -0.5, 0.8])
    n /= np.linalg.norm(n)
    c = np.array([0.1, -0.05, 0.2])
    r = 0.04
    ring = _hexagon(n, c, r)
    plane = fit_ring_plane(ring)
    assert abs(abs(float(np.dot(plane["normal"], n))) - 1.0) < 1e-9
    assert np.linalg.norm(np.cross(plane["normal"], n)) < 1e-9
    np.testing.assert_allclose(plane["centre"], c, atol=1e-12)
    assert plane["area"] == pytest.approx(3 * np.sqrt(3) / 2 * r**2, rel=0, abs=1e-12)
    assert plane["rms"] < 1e-12
    # oriented away from a point behind the plane
    oriented = fit_ring_plane(ring, away_from=c - 0.1 * n)
    np.testing.assert_allclose(oriented["normal"], n, atol=1e-9)
    oriented = fit_ring_plane(ring, away_from=c + 0.1 * n)
    np.testing.assert_allclose(oriented["normal"], -n, atol=1e-9)


def test_point_in_polygon_sign_and_clearance():
    n = np.array([0.0, 0.6, 0.8])
    c = np.array([0.0, 0.0, 0.15])
    r = 0.05
    ring = _hexagon(n, c, r)
    plane = fit_ring_plane(ring)
    apothem = r * np.sqrt(3) / 2
    assert point_in_polygon(c, ring, plane) == pytest.approx(apothem, abs=1e-9)
    # off the plane along the normal: the projection is still the centre
    assert point_in_polygon(c + 0.03 * n, ring, plane) == pytest.approx(apothem, abs=1e-9)
    inside_near_rim = c + 0.9 * (ring[0] - c)
    assert 0 < point_in_polygon(inside_near_rim, ring, plane) < apothem
    outside = c + 2.0 * (ring[0] - c)
    assert point_in_polygon(outside, ring, plane) == pytest.approx(-r, abs=1e-9)
    assert point_in_polygon(c + 1.5 * (ring[1] - c), ring, plane) < 0


def test_fit_ring_plane_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        fit_ring_plane(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="NaN"):
        fit_ring_plane(np.full((6, 3), np.nan))


def _circle_ring(centre: np.ndarray, r: float, n: int = 48) -> np.ndarray:
    """A ring of n points on a circle in the vertical x-z plane (y constant)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return centre + r * np.stack([np.cos(a), np.zeros(n), np.sin(a)], axis=1)


def test_ring_aim_point_is_the_centre_of_a_circle_and_respects_bounds():
    c, r = np.array([0.39, 0.0, 0.12]), 0.04
    ring = _circle_ring(c, r)
    aim, clear = ring_aim_point(ring)
    assert np.linalg.norm(aim - c) < 2e-3 and clear == pytest.approx(r * np.cos(np.pi / 48), abs=2e-3)
    # only x <= 0.375 allowed: the deepest allowed point is on that edge at the centre's height, and its
    # clearance is the rim distance from there, r - 0.015 on a circle
    lo, hi = np.array([-1.0, -1.0, 0.0]), np.array([0.375, 1.0, 1.0])
    aim_b, clear_b = ring_aim_point(ring, bounds=(lo, hi))
    assert aim_b[0] <= 0.375 and aim_b[0] > 0.37
    assert abs(aim_b[2] - c[2]) < 3e-3 and abs(aim_b[1]) < 1e-9
    assert clear_b == pytest.approx(r - 0.015, abs=2e-3)
    assert clear_b == pytest.approx(point_in_polygon(aim_b, ring, fit_ring_plane(ring)), abs=1e-12)
    # a box that misses the opening entirely
    _, none = ring_aim_point(ring, bounds=(np.array([0.5, -1, 0]), np.array([0.6, 1, 1])))
    assert none == -np.inf


def test_expert_aims_inside_the_workspace_and_finds_a_clear_insertion_path():
    from iim_lerobot.expert.expert import _MESH, aim_in_reach, film_crosses, insertion_path
    from iim_lerobot.task.actions import WORKSPACE_HIGH

    ring = _circle_ring(np.array([0.39, 0.0, 0.12]), 0.04)
    aim, clear = aim_in_reach(ring, fit_ring_plane(ring))
    _, deepest = ring_aim_point(ring, fit_ring_plane(ring))  # the whole opening, workspace or not
    assert aim[0] <= WORKSPACE_HIGH[0] and clear > 0.02
    assert deepest == pytest.approx(0.04 * np.cos(np.pi / 48), abs=2e-3) and deepest > clear  # the centre
    # a film triangle set across the approach of a level insertion blocks it; the path search turns away
    verts = np.zeros((_MESH.triangles.max() + 1, 3))
    verts[:] = [5.0, 5.0, 5.0]  # every film vertex far away ...
    t = _MESH.triangles[0]
    aim = np.array([0.0, 0.0, 0.12])
    verts[t] = aim + np.array([[0.05, -0.03, -0.03], [0.05, 0.03, -0.03], [0.05, 0.0, 0.03]])  # but one
    normal = np.array([1.0, 0.0, 0.0])  # outward: the level finger comes from +x, through the wall
    assert film_crosses(verts, aim + 0.1 * normal, aim, np.array([], int))
    n = insertion_path(verts, "left", aim, normal)
    assert n is not None and not np.allclose(n, -normal)
    start = aim - 0.1 * n
    assert not film_crosses(verts, start, aim, np.array([], int))
    assert abs(float(n @ normal)) >= 0.4  # still crosses the loop's plane steeply enough


def _narrow_skeleton() -> np.ndarray:
    """Two handle loops standing in the planes x = -0.12 and x = +0.12 (their normals along x, as at a
    standing bag's end state): tall (8 cm) and narrow (2.4 cm across), the body between them."""
    from iim_lerobot.task.skeleton import BODY, NUM_KEYPOINTS, RINGS

    pts = np.zeros((NUM_KEYPOINTS, 3))
    loop = np.array(
        [[-0.012, 0.00], [-0.012, 0.05], [-0.006, 0.08], [0.006, 0.08], [0.012, 0.05], [0.012, 0.0]]
    )
    for x0, ring in ((-0.12, RINGS["left"]), (0.12, RINGS["right"])):
        pts[list(ring)] = np.column_stack([np.full(6, x0), loop[:, 0], 0.30 + loop[:, 1]])
    pts[list(BODY)] = np.column_stack(
        [np.linspace(-0.1, 0.1, len(BODY)), np.zeros(len(BODY)), np.full(len(BODY), 0.15)]
    )
    return pts


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def test_ring_axis_insertion_is_steady_where_the_tls_normal_of_a_narrow_loop_is_not():
    from iim_lerobot.planning.insertion import end_action_from_skeleton

    exact = _narrow_skeleton()
    tls, _ = end_action_from_skeleton(exact)
    axis, _ = end_action_from_skeleton(exact, normal="ring_axis")
    # exact points: both enter each loop along x, towards the other loop, at the same aim points
    np.testing.assert_allclose(tls.n_R, [-1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(tls.n_L, [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(axis.n_R, tls.n_R, atol=1e-9)
    np.testing.assert_allclose(axis.n_L, tls.n_L, atol=1e-9)
    np.testing.assert_allclose(axis.R, tls.R, atol=1e-9)
    # 1 cm noise per coordinate, about what a triangulated learned skeleton carries
    rng = np.random.default_rng(0)
    err = {"tls": [], "ring_axis": []}
    for _ in range(50):
        noisy = exact + rng.normal(0.0, 0.01, exact.shape)
        for how in err:
            act, why = end_action_from_skeleton(noisy, normal=how)
            assert act is not None, why
            err[how].append((_angle_deg(act.n_R, tls.n_R) + _angle_deg(act.n_L, tls.n_L)) / 2)
    tls_err, axis_err = float(np.mean(err["tls"])), float(np.mean(err["ring_axis"]))
    assert axis_err < 6.0 and tls_err > 3 * axis_err, (tls_err, axis_err)
    with pytest.raises(ValueError, match="normal='pca'"):
        end_action_from_skeleton(exact, normal="pca")
