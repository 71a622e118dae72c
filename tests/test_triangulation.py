"""Multi-view triangulation: exactness, agreement with OpenCV, outlier views, input errors, ring planes."""

import cv2
import numpy as np
import pytest

from iim_lerobot.geometry.camera import CameraCalibration
from iim_lerobot.geometry.planes import fit_ring_plane
from iim_lerobot.geometry.triangulation import ring_planes, skeleton_3d, triangulate_points
from iim_lerobot.task.skeleton import BODY, LEFT_RING, NUM_KEYPOINTS, RIGHT_RING


def look_at(name, eye, target=(0.0, 0.0, 0.1), size=(320, 240), f=380.0, dist=None):
    """A synthetic OpenCV camera at ``eye`` looking at ``target`` (world z up)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # image y points down, i.e. towards -world z for a camera above
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = eye
    w, h = size
    K = [[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]]
    return CameraCalibration(name, w, h, K, T, np.zeros(5) if dist is None else np.asarray(dist, float))


def ring_of_cameras(n, radius=0.6, height=0.4, dist=None):
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return [
        look_at(f"cam{i}", (radius * np.cos(a), radius * np.sin(a), height + 0.1 * (i % 2)), dist=dist)
        for i, a in enumerate(az)
    ]


def project_all(cals, X):
    return np.stack([c.project(X)[0] for c in cals])


@pytest.fixture
def points():
    return np.random.default_rng(0).uniform([-0.1, -0.1, 0.0], [0.1, 0.1, 0.2], size=(30, 3))


# ------------------------------------------------------------------------------------- accuracy


def test_noise_free_recovery_is_sub_micrometre(points):
    cals = ring_of_cameras(6)
    tri = triangulate_points(project_all(cals, points), cals)
    assert tri.valid.all() and tri.status == ("ok",) * len(points)
    assert np.abs(tri.points - points).max() < 1e-6  # metres: far below a millimetre
    assert tri.inliers.all() and (tri.num_views == 6).all()
    assert np.nanmax(tri.reprojection_error) < 1e-3


def test_distorted_cameras_are_undistorted_first(points):
    cals = ring_of_cameras(5, dist=[-0.12, 0.03, 0.001, -0.0005, 0.002])
    uv = project_all(cals, points)
    tri = triangulate_points(uv, cals, refine=False)  # the DLT alone is exact once undistorted
    assert np.abs(tri.points - points).max() < 1e-6


def test_two_views_agree_with_opencv(points):
    cals = ring_of_cameras(6)[:2]
    uv = project_all(cals, points)
    rng = np.random.default_rng(1)
    noisy = uv + rng.normal(0.0, 0.5, uv.shape)
    h = cv2.triangulatePoints(cals[0].projection_matrix, cals[1].projection_matrix, noisy[0].T, noisy[1].T)
    ref = (h[:3] / h[3]).T

    exact = triangulate_points(uv, cals)
    h0 = cv2.triangulatePoints(cals[0].projection_matrix, cals[1].projection_matrix, uv[0].T, uv[1].T)
    np.testing.assert_allclose(exact.points, (h0[:3] / h0[3]).T, atol=1e-7)

    tri = triangulate_points(noisy, cals, refine=False)  # both linear: the same estimate
    np.testing.assert_allclose(tri.points, ref, atol=2e-4)
    refined = triangulate_points(noisy, cals)
    # refinement minimizes the pixel error, so it never reprojects worse than OpenCV's linear estimate
    ref_err = np.mean([np.linalg.norm(c.project(ref)[0] - noisy[v], axis=1) for v, c in enumerate(cals)], 0)
    assert np.all(refined.reprojection_error <= ref_err + 1e-9)
    assert np.abs(refined.points - points).max() < 5e-3


@pytest.mark.parametrize("noise_px", [0.0, 0.3])
def test_one_gross_outlier_view_of_six_is_rejected(points, noise_px):
    cals = ring_of_cameras(6)
    uv = project_all(cals, points)
    uv = uv + np.random.default_rng(2).normal(0.0, noise_px, uv.shape)
    uv[3] += np.array([35.0, -25.0])  # view 3 latched onto the wrong thing for every point
    tri = triangulate_points(uv, cals)
    assert tri.valid.all()
    assert not tri.inliers[3].any() and tri.outlier_views[3].all()
    assert (tri.num_views == 5).all()
    # exactly what the five good views give on their own
    good = [0, 1, 2, 4, 5]
    alone = triangulate_points(uv[good], [cals[v] for v in good])
    np.testing.assert_allclose(tri.points, alone.points, atol=1e-9)
    err = np.linalg.norm(tri.points - points, axis=1)
    assert err.max() < (1e-6 if noise_px == 0 else 3e-3), f"max error {err.max() * 1e3:.3f} mm"
    plain = triangulate_points(uv, cals, robust=False)
    assert np.linalg.norm(plain.points - points, axis=1).mean() > 5e-3  # the outlier does matter


def test_confidence_weights_and_ignores_views():
    cals = ring_of_cameras(4)
    X = np.array([[0.02, -0.01, 0.08]])
    uv = project_all(cals, X)
    uv[2] += 3.0  # within the inlier threshold, so only the weights can discount it
    conf = np.array([[1.0], [1.0], [0.01], [1.0]])
    weighted = triangulate_points(uv, cals, conf)
    flat = triangulate_points(uv, cals)
    assert np.linalg.norm(weighted.points - X) < 0.2 * np.linalg.norm(flat.points - X)
    # zero confidence: the view is not used at all, so NaN coordinates are fine there
    uv[2] = np.nan
    conf[2] = 0.0
    ignored = triangulate_points(uv, cals, conf)
    assert ignored.valid[0] and not ignored.usable[2, 0] and ignored.num_views[0] == 3
    assert np.linalg.norm(ignored.points - X) < 1e-6


def test_points_with_fewer_than_two_views_are_nan_and_flagged():
    cals = ring_of_cameras(3)
    X = np.array([[0.0, 0.0, 0.1], [0.05, 0.0, 0.05], [0.0, 0.05, 0.1]])
    uv = project_all(cals, X)
    conf = np.ones((3, 3))
    conf[:, 1] = [1.0, 0.0, 0.0]  # one view only
    conf[:, 2] = 0.0  # never seen
    tri = triangulate_points(uv, cals, conf)
    assert tri.valid.tolist() == [True, False, False]
    assert np.isnan(tri.points[1:]).all() and np.isnan(tri.reprojection_error[1:]).all()
    assert tri.status[1] == tri.status[2] == "fewer than 2 usable views"
    assert tri.num_views.tolist() == [3, 0, 0]


def test_world_keypoints_are_recovered_from_ground_truth_2d(white_world):
    w = white_world
    w.reset(0)
    side = [n for n in w.camera_names() if n.startswith("side_")]
    kp = np.stack([w.keypoints_2d(n) for n in side])
    tri = skeleton_3d(kp, [w.calibration(n) for n in side])
    X = w.keypoints_3d()
    seen = (kp[..., 2] > 0).sum(axis=0) >= 2
    assert (tri.valid == seen).all()
    assert np.linalg.norm(tri.points[seen] - X[seen], axis=1).max() < 1e-4  # 0.1 mm from exact 2D


# ----------------------------------------------------------------------------------------- errors


def test_nan_keypoints_raise_naming_uv():
    cals = ring_of_cameras(3)
    uv = project_all(cals, np.zeros((2, 3)) + [0.0, 0.0, 0.1])
    uv[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"uv .*\(1, 0\)"):
        triangulate_points(uv, cals)
    with pytest.raises(ValueError, match="uv"):
        triangulate_points(uv, cals, np.ones((3, 2)))
    kp = np.concatenate([np.zeros((3, NUM_KEYPOINTS, 2)), np.ones((3, NUM_KEYPOINTS, 1))], axis=2)
    kp[0, 5, 1] = np.nan
    with pytest.raises(ValueError, match="uv"):
        skeleton_3d(kp, cals)


def test_wrong_shapes_raise_naming_the_argument_and_shape():
    cals = ring_of_cameras(3)
    with pytest.raises(ValueError, match=r"uv must have shape \(V, N, 2\), got shape \(3, 4\)"):
        triangulate_points(np.zeros((3, 4)), cals)
    with pytest.raises(ValueError, match=r"uv must have shape .*\(3, 4, 3\)"):
        triangulate_points(np.zeros((3, 4, 3)), cals)
    with pytest.raises(ValueError, match=r"confidence must have shape .*\(3, 4\).*\(4, 3\)"):
        triangulate_points(np.zeros((3, 4, 2)), cals, np.ones((4, 3)))
    with pytest.raises(ValueError, match="confidence must be finite"):
        triangulate_points(np.zeros((3, 4, 2)), cals, np.full((3, 4), np.nan))
    with pytest.raises(ValueError, match=r"keypoints_views must have shape \(V, 19, 3\)"):
        skeleton_3d(np.zeros((3, 19, 2)), cals)
    with pytest.raises(ValueError, match=r"points19 must have shape \(19, 3\)"):
        ring_planes(np.zeros((12, 3)))


def test_missing_calibration_raises_naming_calibrations():
    cals = ring_of_cameras(3)
    uv = np.zeros((3, 2, 2))
    with pytest.raises(ValueError, match=r"calibrations.*got 2 calibrations for uv of shape \(3, 2, 2\)"):
        triangulate_points(uv, cals[:2])
    with pytest.raises(ValueError, match=r"calibrations\[1\].*missing"):
        triangulate_points(uv, [cals[0], None, cals[2]])


# ------------------------------------------------------------------------------------ ring planes


def _synthetic_skeleton():
    """19 points: two tilted hexagonal rings with known planes, the body below them."""
    pts = np.zeros((NUM_KEYPOINTS, 3))
    t = np.linspace(0, 2 * np.pi, 6, endpoint=False)
    circle = np.column_stack([0.03 * np.cos(t), 0.03 * np.sin(t), np.zeros(6)])
    planes = {}
    for name, idx, centre, axis in (
        ("left", LEFT_RING, np.array([-0.1, 0.0, 0.2]), np.array([1.0, 0.3, 0.2])),
        ("right", RIGHT_RING, np.array([0.1, 0.0, 0.2]), np.array([-0.2, 1.0, 0.5])),
    ):
        n = axis / np.linalg.norm(axis)
        u = np.cross(n, [0.0, 0.0, 1.0])
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        pts[list(idx)] = centre + circle[:, :1] * u + circle[:, 1:2] * v
        planes[name] = (centre, n)
    pts[list(BODY)] = np.array([0.0, 0.0, 0.0]) + np.random.default_rng(3).normal(0, 0.01, (len(BODY), 3))
    return pts, planes


def test_ring_planes_recover_synthetic_planes():
    pts, planes = _synthetic_skeleton()
    got = ring_planes(pts)
    body = pts[list(BODY)].mean(axis=0)
    for name, (centre, n) in planes.items():
        r = got[name]
        assert r.ok and r.n_points == 6
        np.testing.assert_allclose(r.centre, centre, atol=1e-12)
        assert abs(abs(np.dot(r.normal, n)) - 1.0) < 1e-12
        assert np.dot(r.normal, r.centre - body) > 0  # oriented away from the body, like the ground truth
        assert r.rms < 1e-12
        assert r.area == pytest.approx(1.5 * np.sqrt(3) * 0.03**2, rel=1e-9)  # regular hexagon
        ref = fit_ring_plane(pts[list(LEFT_RING if name == "left" else RIGHT_RING)], away_from=body)
        np.testing.assert_allclose(r.normal, ref["normal"], atol=1e-12)


def test_ring_planes_skip_nan_points_and_flag_short_rings():
    pts, planes = _synthetic_skeleton()
    pts[LEFT_RING[0]] = np.nan
    pts[list(RIGHT_RING[:4])] = np.nan
    got = ring_planes(pts)
    assert got["left"].ok and got["left"].n_points == 5
    assert abs(abs(np.dot(got["left"].normal, planes["left"][1])) - 1.0) < 1e-12
    assert not got["right"].ok and got["right"].n_points == 2 and np.isnan(got["right"].normal).all()
