"""The paper's rules: the placement side from the top-view mask, TLS ring planes, ring clearance."""

import numpy as np
import pytest

from iim_lerobot.actions import PlaceSide
from iim_lerobot.geometry.planes import fit_ring_plane, point_in_polygon
from iim_lerobot.planning.placement import placement_side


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
