"""Tests of iim_lerobot.geometry.camera: projection maths, the MuJoCo convention (by rendering), files."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported anywhere

import json  # noqa: E402

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from iim_lerobot.geometry.camera import (  # noqa: E402
    CONVENTION,
    FORMAT,
    CameraCalibration,
    from_mujoco_camera,
    from_mujoco_model,
    load_calibrations,
    save_calibrations,
)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about ``axis`` by ``angle`` radians (Rodrigues)."""
    R, _ = cv2.Rodrigues(np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis) * angle)
    return R


def _example_camera(name: str = "cam0", dist: np.ndarray | None = None) -> CameraCalibration:
    """A tilted, off-origin camera with a non-centred principal point and a little skew-free anisotropy."""
    T = np.eye(4)
    T[:3, :3] = _rotation(np.array([0.3, -0.8, 0.5]), 2.1)
    T[:3, 3] = [0.4, -1.2, 0.9]
    K = np.array([[610.5, 0.0, 322.25], [0.0, 605.0, 236.75], [0.0, 0.0, 1.0]])
    return CameraCalibration(
        name=name, width=640, height=480, K=K, T_world_camera=T, dist=np.zeros(5) if dist is None else dist
    )


def _points_in_front(cam: CameraCalibration, n: int, rng: np.random.Generator) -> np.ndarray:
    """N random world points 0.3-4 m in front of ``cam``, roughly inside its view."""
    uv = rng.uniform([0, 0], [cam.width, cam.height], size=(n, 2))
    depth = rng.uniform(0.3, 4.0, size=n)
    xy = (uv - cam.K[:2, 2]) / np.diag(cam.K)[:2]
    pc = np.column_stack([xy * depth[:, None], depth])
    return pc @ cam.T_world_camera[:3, :3].T + cam.T_world_camera[:3, 3]


# ------------------------------------------------------------------------------------------- maths


def test_pose_inverse_and_camera_axes():
    cam = _example_camera()
    T_cw = cam.T_camera_world
    np.testing.assert_allclose(T_cw @ cam.T_world_camera, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(cam.R_camera_world @ cam.camera_center + cam.t_camera_world, 0.0, atol=1e-12)
    # A point 2 m along the camera's optical axis (third column of R_wc) has depth 2 and lands on (cx, cy).
    on_axis = cam.camera_center + 2.0 * cam.T_world_camera[:3, 2]
    uv, depth = cam.project(on_axis[None])
    np.testing.assert_allclose(depth, [2.0], atol=1e-12)
    np.testing.assert_allclose(uv[0], cam.K[:2, 2], atol=1e-9)
    # One metre to the camera's right (+x) moves u by fx / 2 at 2 m; one metre down (+y) moves v by fy / 2.
    right = on_axis + cam.T_world_camera[:3, 0]
    down = on_axis + cam.T_world_camera[:3, 1]
    uv2, _ = cam.project(np.stack([right, down]))
    np.testing.assert_allclose(uv2[0], cam.K[:2, 2] + [cam.K[0, 0] / 2.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(uv2[1], cam.K[:2, 2] + [0.0, cam.K[1, 1] / 2.0], atol=1e-9)


def test_project_backproject_round_trip():
    rng = np.random.default_rng(0)
    cam = _example_camera()
    X = _points_in_front(cam, 500, rng)
    uv, depth = cam.project(X)
    assert uv.shape == (500, 2) and depth.shape == (500,)
    assert np.all(depth > 0.29)
    np.testing.assert_allclose(cam.backproject(uv, depth), X, rtol=0, atol=1e-9)
    # and pixels -> points -> pixels
    uv0 = rng.uniform([0, 0], [640, 480], size=(100, 2))
    d0 = rng.uniform(0.5, 3.0, size=100)
    uv1, d1 = cam.project(cam.backproject(uv0, d0))
    np.testing.assert_allclose(uv1, uv0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(d1, d0, rtol=0, atol=1e-12)


def test_round_trip_with_distortion():
    rng = np.random.default_rng(1)
    cam = _example_camera(dist=np.array([-0.12, 0.03, 0.001, -0.0015, -0.004]))
    X = _points_in_front(cam, 300, rng)
    uv, depth = cam.project(X)
    np.testing.assert_allclose(cam.backproject(uv, depth), X, rtol=0, atol=1e-9)


def test_points_behind_camera():
    cam = _example_camera()
    behind = cam.camera_center - np.stack([0.5 * cam.T_world_camera[:3, 2], 3.0 * cam.T_world_camera[:3, 2]])
    at_centre = cam.camera_center[None]
    uv, depth = cam.project(np.vstack([behind, at_centre]))
    np.testing.assert_allclose(depth, [-0.5, -3.0, 0.0], atol=1e-12)
    assert np.all(np.isnan(uv))
    assert not cam.in_image(uv).any()


def test_ray_plane_points_lie_on_the_plane_and_project_back_to_their_pixels():
    """Each pixel's ray meets z = h at a point on that plane which projects to the same pixel; a plane
    behind the camera gives NaN, not a point on the ray's backward extension."""
    rng = np.random.default_rng(3)
    cam = _example_camera(dist=np.array([-0.12, 0.03, 0.001, -0.0015, -0.004]))
    X = _points_in_front(cam, 200, rng)
    uv, _ = cam.project(X)
    for h in (0.0, -0.35):
        P = cam.ray_plane_points(uv, h)
        ok = np.isfinite(P).all(axis=1)
        # the camera's optical axis points down (its centre is 0.9 m up): rays going down meet the planes
        going_down = (cam.backproject(uv, np.ones(len(uv))) - cam.camera_center)[:, 2] < 0
        assert ok.tolist() == going_down.tolist() and ok.sum() > 20 and (~ok).sum() > 20
        np.testing.assert_allclose(P[ok, 2], h, atol=1e-12)
        np.testing.assert_allclose(cam.project(P[ok])[0], uv[ok], atol=1e-7)
        assert np.isnan(P[~ok]).all()


def test_in_image_edges():
    cam = _example_camera()
    uv = np.array(
        [[0.0, 0.0], [639.999, 479.999], [640.0, 10.0], [10.0, 480.0], [-1e-9, 5.0], [320.0, 240.0], [5, 5]]
    )
    assert cam.in_image(uv).tolist() == [True, True, False, False, False, True, True]
    assert cam.in_image(uv, margin=10.0).tolist() == [False, False, False, False, False, True, False]


@pytest.mark.parametrize("with_dist", [False, True])
def test_projection_matches_opencv(with_dist):
    rng = np.random.default_rng(2)
    dist = np.array([-0.2, 0.05, 0.002, -0.001, 0.01]) if with_dist else np.zeros(5)
    cam = _example_camera(dist=dist)
    X = _points_in_front(cam, 200, rng)
    rvec, _ = cv2.Rodrigues(cam.R_camera_world)
    uv_cv, _ = cv2.projectPoints(X, rvec, cam.t_camera_world, cam.K, cam.dist)
    uv, _ = cam.project(X)
    np.testing.assert_allclose(uv, uv_cv.reshape(-1, 2), rtol=0, atol=1e-7)
    if not with_dist:
        x = np.hstack([X, np.ones((len(X), 1))]) @ cam.projection_matrix.T
        np.testing.assert_allclose(x[:, :2] / x[:, 2:], uv_cv.reshape(-1, 2), rtol=0, atol=1e-7)
        np.testing.assert_allclose(x[:, 2], cam.project(X)[1], rtol=0, atol=1e-9)
    assert cam.projection_matrix.shape == (3, 4)


# ------------------------------------------------------------------------------ MuJoCo, rendered


def _look_at_xyaxes(pos: np.ndarray, target: np.ndarray, roll_deg: float) -> np.ndarray:
    """MuJoCo camera x and y axes (6 numbers) looking from ``pos`` at ``target``, rolled by ``roll_deg``."""
    back = (pos - target) / np.linalg.norm(pos - target)  # MuJoCo camera +z points backwards
    x = np.cross([0.0, 0.0, 1.0], back)
    x /= np.linalg.norm(x)
    y = np.cross(back, x)
    a = np.radians(roll_deg)
    x, y = np.cos(a) * x + np.sin(a) * y, -np.sin(a) * x + np.cos(a) * y
    return np.concatenate([x, y])


_COLOURS = ("1 0 0 1", "0 1 0 1", "0 0 1 1")


def _scene_xml(camera_attrs: str, spheres: list[np.ndarray] | None = None, radius: float = 0.012) -> str:
    """A black, unlit world with one camera and up to three self-lit (emissive) spheres: red, green, blue."""
    geoms = "".join(
        f'<geom type="sphere" size="{radius}" pos="{" ".join(repr(float(c)) for c in p)}" material="m{i}"/>'
        for i, p in enumerate(spheres or [])
    )
    materials = "".join(
        f'<material name="m{i}" rgba="{c}" emission="1" specular="0" shininess="0" reflectance="0"/>'
        for i, c in enumerate(_COLOURS)
    )
    return f"""
    <mujoco>
      <visual>
        <headlight ambient="0 0 0" diffuse="0 0 0" specular="0 0 0"/>
        <rgba haze="0 0 0 1"/>
      </visual>
      <asset>{materials}</asset>
      <worldbody>
        <camera name="cam" {camera_attrs}/>
        {geoms}
      </worldbody>
    </mujoco>
    """


def _render(model: mujoco.MjModel, data: mujoco.MjData, width: int, height: int) -> np.ndarray:
    try:
        renderer = mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # no OpenGL context (EGL) on this machine
        pytest.skip(
            f"MuJoCo offscreen rendering unavailable (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {exc}"
        )
    try:
        renderer.update_scene(data, camera="cam")
        return renderer.render().astype(np.float64)
    finally:
        renderer.close()


@pytest.mark.parametrize(
    ("pos", "target", "roll_deg", "fovy", "width", "height"),
    [
        ((0.9, -0.7, 0.8), (0.05, 0.1, 0.0), 23.0, 55.0, 320, 240),
        ((-0.3, 0.4, 1.5), (0.1, -0.2, 0.1), -61.0, 38.0, 200, 260),
    ],
)
def test_mujoco_convention_matches_render(pos, target, roll_deg, fovy, width, height):
    """Spheres placed where the calibration says pixels (u, v) are must render with their centroid there."""
    xyaxes = " ".join(repr(float(v)) for v in _look_at_xyaxes(np.array(pos), np.array(target), roll_deg))
    camera_attrs = f'pos="{pos[0]} {pos[1]} {pos[2]}" xyaxes="{xyaxes}" fovy="{fovy}"'

    # 1. The camera pose as MuJoCo computes it, and our calibration of it.
    model0 = mujoco.MjModel.from_xml_string(_scene_xml(camera_attrs))
    data0 = mujoco.MjData(model0)
    mujoco.mj_forward(model0, data0)
    cam = from_mujoco_camera("cam", width, height, fovy, data0.cam_xpos[0], data0.cam_xmat[0])
    R_mj = data0.cam_xmat[0].reshape(3, 3)
    assert np.min(np.abs(R_mj[np.abs(R_mj) > 1e-9])) < 0.9, "camera must be tilted, not axis-aligned"
    assert np.sum(np.abs(R_mj) > 0.1) >= 6, "camera must be tilted, not axis-aligned"
    assert from_mujoco_model(model0, data0, "cam", width, height) == cam

    # 2. Three spheres at off-centre target pixels (continuous coordinates), at different depths.
    targets = np.array(
        [[0.22 * width, 0.27 * height], [0.81 * width, 0.36 * height], [0.43 * width, 0.78 * height]]
    )
    depths = np.array([0.7, 1.1, 0.9])
    X = cam.backproject(targets, depths)
    uv, depth = cam.project(X)
    np.testing.assert_allclose(uv, targets, atol=1e-9)
    assert cam.in_image(uv, margin=10).all()

    model = mujoco.MjModel.from_xml_string(_scene_xml(camera_attrs, list(X)))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.cam_xmat[0], data0.cam_xmat[0], atol=1e-12)
    img = _render(model, data, width, height)
    assert img.shape == (height, width, 3)

    rows, cols = np.mgrid[0:height, 0:width]
    for i in range(3):
        other = np.delete(img, i, axis=2).max(axis=2)
        weight = np.where((img[:, :, i] > 20) & (other < 20), img[:, :, i], 0.0)
        n_pixels = int(np.count_nonzero(weight))
        assert n_pixels >= 8, f"sphere {i} not visible ({n_pixels} pixels)"
        centroid = np.array(
            [np.sum(weight * (cols + 0.5)) / weight.sum(), np.sum(weight * (rows + 0.5)) / weight.sum()]
        )
        err = np.linalg.norm(centroid - uv[i])
        # Measured error is ~0.05 px; 0.3 px (tighter than the 1 px asked for) also catches a half-pixel slip.
        assert err < 0.3, f"sphere {i}: rendered centroid {centroid} vs projected {uv[i]} ({err:.3f} px)"
    # The background really is black apart from the three spheres.
    assert np.count_nonzero(img.max(axis=2) > 20) < 0.05 * width * height


def test_from_mujoco_camera_conventions():
    # A MuJoCo camera at the origin with identity orientation looks down world -z with +y up.
    cam = from_mujoco_camera("c", 640, 480, 60.0, np.zeros(3), np.eye(3).ravel())
    f = 240.0 / np.tan(np.radians(30.0))
    np.testing.assert_allclose(cam.K, [[f, 0, 320.0], [0, f, 240.0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(cam.T_world_camera[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=0)
    uv, depth = cam.project(np.array([[0.0, 0.0, -2.0], [0.0, 1.0, -2.0], [1.0, 0.0, -2.0]]))
    np.testing.assert_allclose(depth, [2.0, 2.0, 2.0])
    np.testing.assert_allclose(uv, [[320.0, 240.0], [320.0, 240.0 - f / 2], [320.0 + f / 2, 240.0]])
    # 3x3 and flat 9 give the same calibration.
    R = _rotation(np.array([1.0, 2.0, 3.0]), 0.7)
    a = from_mujoco_camera("c", 64, 48, 45.0, [1, 2, 3], R)
    b = from_mujoco_camera("c", 64, 48, 45.0, [1, 2, 3], R.ravel())
    assert a == b
    with pytest.raises(ValueError, match=r"cam_xmat.*\(4,\)"):
        from_mujoco_camera("c", 64, 48, 45.0, [1, 2, 3], np.zeros(4))
    with pytest.raises(ValueError, match=r"cam_xpos.*\(2,\)"):
        from_mujoco_camera("c", 64, 48, 45.0, [1, 2], R)
    with pytest.raises(ValueError, match="fovy"):
        from_mujoco_camera("c", 64, 48, 180.0, [1, 2, 3], R)


# ------------------------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    ("field", "value", "pattern"),
    [
        ("K", np.eye(3)[:, :2], r"'K'.*\(3, 2\)"),
        ("K", np.eye(4), r"'K'.*\(4, 4\)"),
        ("T_world_camera", np.eye(3), r"'T_world_camera'.*\(3, 3\)"),
        ("T_world_camera", np.zeros(16), r"'T_world_camera'.*\(16,\)"),
        ("dist", np.zeros(4), r"'dist'.*\(4,\)"),
        ("dist", np.zeros((1, 5)), r"'dist'.*\(1, 5\)"),
        ("width", 0, "'width'"),
        ("height", 2.5, "'height'"),
        ("name", "", "'name'"),
        ("K", np.array([[500.0, 0, 1], [0, 500, 1], [0, 0, 2]]), "'K'"),
        ("K", np.array([[np.nan, 0, 1], [0, 500, 1], [0, 0, 1]]), "'K'.*finite"),
        ("T_world_camera", np.diag([1.0, 1.0, -1.0, 1.0]), "'T_world_camera'.*rotation"),
        ("T_world_camera", np.diag([2.0, 1.0, 1.0, 1.0]), "'T_world_camera'.*rotation"),
    ],
)
def test_bad_fields_raise_naming_them(field, value, pattern):
    good = _example_camera().to_dict()
    good[field] = value
    with pytest.raises(ValueError, match=pattern):
        CameraCalibration(**good)


def test_arrays_are_frozen_copies():
    K = np.array([[500.0, 0, 32], [0, 500, 24], [0, 0, 1]])
    cam = CameraCalibration("c", 64, 48, K, np.eye(4), np.zeros(5))
    K[0, 0] = 1.0
    assert cam.K[0, 0] == 500.0
    with pytest.raises(ValueError):
        cam.K[0, 0] = 2.0
    assert cam.K.dtype == np.float64 and cam.dist.dtype == np.float64


def test_bad_point_shapes():
    cam = _example_camera()
    with pytest.raises(ValueError, match=r"points_world.*\(3,\)"):
        cam.project(np.zeros(3))
    with pytest.raises(ValueError, match=r"uv.*\(4, 3\)"):
        cam.backproject(np.zeros((4, 3)), np.ones(4))
    with pytest.raises(ValueError, match=r"depth.*\(3,\)"):
        cam.backproject(np.zeros((4, 2)), np.ones(3))


# ----------------------------------------------------------------------------------------- files


def test_dict_round_trip_is_json_safe_and_exact():
    cam = _example_camera(dist=np.array([0.1, -0.01, 0.0, 0.0, 0.001]))
    d = cam.to_dict()
    text = json.dumps(d, allow_nan=False)
    back = CameraCalibration.from_dict(json.loads(text))
    assert back == cam
    assert hash(back) == hash(cam)
    assert isinstance(d["K"], list) and isinstance(d["K"][0][0], float) and isinstance(d["width"], int)


def test_save_load_round_trip(tmp_path):
    cams = {"left": _example_camera("left"), "right": _example_camera("right", dist=np.full(5, 1e-3))}
    path = tmp_path / "calib.json"
    save_calibrations(path, cams)
    doc = json.loads(path.read_text())
    assert doc["format"] == FORMAT == "iim-camera-v1"
    assert doc["convention"] == CONVENTION == "opencv camera-to-world"
    assert list(doc["cameras"]) == ["left", "right"]
    loaded = load_calibrations(path, required=["right", "left"])
    assert list(loaded) == ["left", "right"]
    for name in cams:
        assert loaded[name] == cams[name]
        np.testing.assert_array_equal(loaded[name].projection_matrix, cams[name].projection_matrix)


def test_load_rejects_wrong_format_missing_fields_and_views(tmp_path):
    path = tmp_path / "calib.json"
    save_calibrations(path, {"left": _example_camera("left")})
    doc = json.loads(path.read_text())

    with pytest.raises(ValueError, match=r"missing required camera view\(s\) \['wrist'\]"):
        load_calibrations(path, required=["left", "wrist"])

    def write(d: dict) -> None:
        path.write_text(json.dumps(d))

    write({**doc, "format": "iim-camera-v0"})
    with pytest.raises(ValueError, match="'format'.*iim-camera-v0"):
        load_calibrations(path)
    write({k: v for k, v in doc.items() if k != "format"})
    with pytest.raises(ValueError, match="'format'"):
        load_calibrations(path)
    write({**doc, "convention": "opengl"})
    with pytest.raises(ValueError, match="'convention'.*opengl"):
        load_calibrations(path)

    for field in ("K", "T_world_camera", "dist", "width", "height", "name"):
        entry = {k: v for k, v in doc["cameras"]["left"].items() if k != field}
        write({**doc, "cameras": {"left": entry}})
        with pytest.raises(ValueError, match=rf"camera 'left'.*missing field\(s\) \['{field}'\]"):
            load_calibrations(path)

    entry = {**doc["cameras"]["left"], "K": [[1.0, 0.0], [0.0, 1.0]]}
    write({**doc, "cameras": {"left": entry}})
    with pytest.raises(ValueError, match=r"camera 'left'.*'K'.*\(2, 2\)"):
        load_calibrations(path)

    entry = {**doc["cameras"]["left"], "fx": 500.0}
    write({**doc, "cameras": {"left": entry}})
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['fx'\]"):
        load_calibrations(path)

    write({**doc, "cameras": {"right": doc["cameras"]["left"]}})
    with pytest.raises(ValueError, match="'right' differs from its name 'left'"):
        load_calibrations(path)


def test_save_rejects_mismatched_key(tmp_path):
    with pytest.raises(ValueError, match="'wrist' differs"):
        save_calibrations(tmp_path / "c.json", {"wrist": _example_camera("left")})
    assert not list(tmp_path.iterdir())


def test_from_mujoco_model_refuses_what_it_cannot_describe():
    xml = """
    <mujoco><worldbody>
      <camera name="fov" pos="0 0 1" fovy="40"/>
      <camera name="sensor" pos="0 0 1" sensorsize="0.004 0.003" focal="0.004 0.004" resolution="640 480"/>
    </worldbody></mujoco>
    """
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = from_mujoco_model(model, data, 0, 64, 48)
    assert cam.name == "fov"
    np.testing.assert_allclose(cam.K[1, 1], 24.0 / np.tan(np.radians(20.0)))
    with pytest.raises(ValueError, match="sensorsize"):
        from_mujoco_model(model, data, "sensor", 64, 48)
    with pytest.raises(ValueError, match="'nope'"):
        from_mujoco_model(model, data, "nope", 64, 48)
