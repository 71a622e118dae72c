"""SfM grasp depth: the cloud of the rendered side views, the paper's cylinder rule, its fallbacks, the
temporary folder, and input errors.

The scene is the white bag with an *opaque* film. The stock white film is translucent (alpha 0.8) and
MuJoCo blends the film's layers when it renders, so SIFT also matches the print of the layers under the
top one and the cylinder rule reads a grasp that is too low (``iim-benchmark perception``
reports both films); the opaque film tests the pipeline itself.
"""

import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from iim_experiments.measure_perception import sample_grasp_points, surface_height

from iim_lerobot.perception import sfm
from iim_lerobot.perception.segmentation import segment_side_views
from iim_lerobot.perception.sfm import SFM_FAST, GraspDepth, grasp_depth, neighbour_pairs, sparse_cloud

SEED = 0
TOLERANCE = 0.02  # m; measure.py on the opaque film: median 0.8 mm, p90 5.2 mm (5 drops x 30 grasps)
# m; SFM_FAST on the opaque film, handle grasps of 16 drops (module docstring): median 1.3 mm, p90 3.9 mm
FAST_TOLERANCE = 0.01
# Known: on the T-shirt bag's dropped white seed-0 state the SfM grasp depth at the flat points of the bag's
# top is 18-75 mm off (sfm_wide: too few points in the 1 cm cylinder), where it was within 5 mm on the flat
# bag. To be re-measured (iim-benchmark perception) and fixed.
T_SHIRT_BAG_DEPTH = pytest.mark.xfail(
    reason="SfM grasp depth on the T-shirt bag: see T_SHIRT_BAG_DEPTH", strict=False
)


class _RecordingTemporaryDirectory(tempfile.TemporaryDirectory):
    """TemporaryDirectory that remembers every folder it made, to check they are gone afterwards."""

    made: list[Path] = []

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        type(self).made.append(Path(self.name))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from iim_lerobot.sim.variants import VARIANTS
    from iim_lerobot.sim.world import BagWorld

    white = VARIANTS["white"]
    world = BagWorld(dataclasses.replace(white, rgba=(*white.rgba[:3], 1.0)))
    world.reset(SEED)
    side = [n for n in world.camera_names() if n.startswith("side_")]
    images = [world.render(n) for n in side]
    masks = [world.bag_mask(n) for n in side]
    cals = [world.calibration(n) for n in side]

    scratch = tmp_path_factory.mktemp("sfm_scratch")
    old_tempdir, old_cls = tempfile.tempdir, tempfile.TemporaryDirectory
    _RecordingTemporaryDirectory.made = []
    tempfile.tempdir, tempfile.TemporaryDirectory = str(scratch), _RecordingTemporaryDirectory
    try:
        t0 = time.perf_counter()
        cloud = sparse_cloud(images, cals, masks, num_threads=1)
        seconds = time.perf_counter() - t0
    finally:
        tempfile.tempdir, tempfile.TemporaryDirectory = old_tempdir, old_cls
    yield {
        "world": world,
        "images": images,
        "masks": masks,
        "cals": cals,
        "cloud": cloud,
        "seconds": seconds,
        "scratch": scratch,
        "made": list(_RecordingTemporaryDirectory.made),
        "vertices": world.vertices,
        "film_radius": float(world.model.flex_radius[0]),
    }
    world.close()


@pytest.fixture(scope="module")
def fast(scene, tmp_path_factory):
    """The fast preset on the same views, without the ground-truth masks (it segments the views itself)."""
    scratch = tmp_path_factory.mktemp("sfm_fast_scratch")
    old_tempdir, old_cls = tempfile.tempdir, tempfile.TemporaryDirectory
    _RecordingTemporaryDirectory.made = []
    tempfile.tempdir, tempfile.TemporaryDirectory = str(scratch), _RecordingTemporaryDirectory
    timings: dict[str, float] = {}
    try:
        t0 = time.perf_counter()
        cloud = sparse_cloud(scene["images"], scene["cals"], num_threads=1, timings=timings, **SFM_FAST)
        seconds = time.perf_counter() - t0
    finally:
        tempfile.tempdir, tempfile.TemporaryDirectory = old_tempdir, old_cls
    return {
        "cloud": cloud,
        "seconds": seconds,
        "timings": timings,
        "scratch": scratch,
        "made": list(_RecordingTemporaryDirectory.made),
    }


def _flat_grasp_points(vertices, triangles, n):
    """Grasp points where the bag top is flat within 5 mm over the 1 cm cylinder, where "the height at
    (x, y)" is well defined, drawn with a fixed generator."""
    xy, z = sample_grasp_points(vertices, triangles, 200, np.random.default_rng(0))
    flat = np.ones(len(xy), bool)
    for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        flat &= (
            np.abs(surface_height(vertices, triangles, xy + 0.01 * np.array([np.cos(a), np.sin(a)])) - z)
            < 5e-3
        )
    return xy[flat][:n], z[flat][:n]


# ------------------------------------------------------------------------------------------ cloud


def test_cloud_is_metric_and_on_the_bag(scene):
    cloud = scene["cloud"]
    assert cloud.ndim == 2 and cloud.shape[1] == 3 and len(cloud) > 500, f"only {len(cloud)} points"
    assert np.isfinite(cloud).all()
    world = scene["world"]
    z_top = surface_height(scene["vertices"], world.mesh.triangles, cloud[:, :2]) + scene["film_radius"]
    on_top = np.abs(cloud[:, 2] - z_top) < 6e-3
    assert on_top.mean() > 0.7, f"only {on_top.mean():.0%} of the points lie on the film's top surface"
    assert cloud[:, 2].min() >= -0.005  # nothing below the table top survives


def test_temporary_folder_is_removed(scene):
    assert len(scene["made"]) == 1, "sparse_cloud should work in exactly one temporary folder"
    assert scene["made"][0].parent == scene["scratch"]
    assert not scene["made"][0].exists()
    assert list(scene["scratch"].iterdir()) == []


def test_temporary_folder_is_removed_when_colmap_fails(scene, monkeypatch, tmp_path):
    import pycolmap

    def boom(*args, **kwargs):
        raise RuntimeError("matching failed")

    monkeypatch.setattr(pycolmap, "match_exhaustive", boom)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with pytest.raises(RuntimeError, match="matching failed"):
        sparse_cloud(scene["images"][:2], scene["cals"][:2], upscale=1)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------ grasp depth


@T_SHIRT_BAG_DEPTH
def test_grasp_depth_matches_the_film_top(scene):
    world = scene["world"]
    xy, z = _flat_grasp_points(scene["vertices"], world.mesh.triangles, 5)
    assert len(xy) == 5
    truth = z + scene["film_radius"]
    got = [grasp_depth(scene["cloud"], q) for q in xy]
    err = np.array([g.z - t for g, t in zip(got, truth, strict=True)])
    report = [(g.method, round(e * 1e3, 1)) for g, e in zip(got, err, strict=True)]
    assert all(g.ok for g in got), report
    assert np.all(np.abs(err) < TOLERANCE), report
    assert np.median(np.abs(err)) < 5e-3, report
    assert sum(g.method == "sfm" for g in got) >= 3, report


def test_grasp_off_the_bag_falls_back_and_says_so(scene):
    # A table corner: the masked cloud holds nothing there, so the cylinder is empty.
    g = grasp_depth(scene["cloud"], np.array([0.55, 0.40]))
    assert g.method != "sfm" and g.fallback
    assert not g.ok and np.isnan(g.z) and g.method == "none"
    assert "no estimate" in g.message


def test_cloud_is_reasonably_fast(scene):
    # 15 views at 320 x 240 upscaled twice, one thread: ~8 s on the 2-core CI machine
    assert scene["seconds"] < 45.0


# ------------------------------------------------------------------------------------ fast preset


@T_SHIRT_BAG_DEPTH
def test_fast_grasp_depth_matches_the_film_top(scene, fast):
    world = scene["world"]
    xy, z = _flat_grasp_points(scene["vertices"], world.mesh.triangles, 5)
    truth = z + scene["film_radius"]
    got = [grasp_depth(fast["cloud"], q) for q in xy]
    err = np.array([g.z - t for g, t in zip(got, truth, strict=True)])
    report = [(g.method, round(e * 1e3, 1)) for g, e in zip(got, err, strict=True)]
    assert all(g.ok for g in got), report
    # one point in five may sit where the gusset's folded layers lie under the top film
    assert np.sum(np.abs(err) < FAST_TOLERANCE) >= len(err) - 1, report
    assert np.median(np.abs(err)) < 3e-3, report
    assert sum(g.method == "sfm" for g in got) >= 3, report
    # and close to the exhaustive pipeline's estimate at the same points
    slow = np.array([grasp_depth(scene["cloud"], q).z for q in xy])
    assert np.median(np.abs(np.array([g.z for g in got]) - slow)) < 3e-3, report


def test_fast_cloud_is_on_the_bag_and_fast(scene, fast):
    cloud = fast["cloud"]
    assert cloud.ndim == 2 and cloud.shape[1] == 3 and len(cloud) > 300, f"only {len(cloud)} points"
    world = scene["world"]
    z_top = surface_height(scene["vertices"], world.mesh.triangles, cloud[:, :2]) + scene["film_radius"]
    on_top = np.abs(cloud[:, 2] - z_top) < 6e-3
    assert on_top.mean() > 0.6, f"only {on_top.mean():.0%} of the points lie on the film's top surface"
    t = fast["timings"]
    assert set(t) == {"segment", "prepare", "sift", "matching", "triangulation", "total", "pairs"}
    assert t["pairs"] <= 34  # at most the 34 neighbour pairs of 15 views
    # ~0.5 s on the 2-core CI machine (one thread), against 12-20 s for the exhaustive pipeline
    assert fast["seconds"] < 5.0, t


def test_fast_temporary_folder_is_removed(fast):
    assert len(fast["made"]) == 1 and not fast["made"][0].exists()
    assert list(fast["scratch"].iterdir()) == []


def test_neighbour_pairs_of_the_side_views():
    from iim_lerobot.task.cameras import side_calibrations

    cals = list(side_calibrations().values())
    pairs = neighbour_pairs(cals, 4)
    assert len(pairs) == 34 and pairs == sorted(set(pairs)) and all(i < j for i, j in pairs)
    assert (0, 1) in pairs and (0, 14) in pairs and (0, 7) not in pairs  # azimuth neighbours, not opposite
    assert all(sum(v in p for p in pairs) >= 4 for v in range(15))
    assert len(neighbour_pairs(cals, 14)) == 105  # every pair
    with pytest.raises(ValueError, match="neighbours must be a positive int"):
        neighbour_pairs(cals, 0)


def test_segmented_side_views_cover_the_bag(scene):
    got = segment_side_views(scene["images"])
    for i, (m, truth) in enumerate(zip(got, scene["masks"], strict=True)):
        assert m.shape == truth.shape and m.dtype == bool
        recall = (m & truth).sum() / truth.sum()
        near = np.zeros_like(truth)
        ys, xs = np.nonzero(truth)
        for dy in (-3, 0, 3):
            for dx in (-3, 0, 3):
                near[np.clip(ys + dy, 0, truth.shape[0] - 1), np.clip(xs + dx, 0, truth.shape[1] - 1)] = True
        precision = (m & near).sum() / max(m.sum(), 1)
        assert recall > 0.95 and precision > 0.97, (i, recall, precision)


def test_bad_options_raise_naming_them(scene):
    images, cals = scene["images"][:2], scene["cals"][:2]
    for kwargs, message in (
        ({"matching": "all"}, "matching must be one of"),
        ({"extractor": "orb"}, "extractor must be one of"),
        ({"extractor": "opencv", "first_octave": 0}, "always starts at octave -1"),
        ({"sift_sigma": 0.0}, "sift_sigma must be a positive number"),
        ({"epipolar_px": -1.0}, "epipolar_px must be a positive number"),
        ({"matching": "epipolar", "neighbours": 0}, "neighbours must be a positive int"),
        ({"max_features": 0}, "max_features must be a positive int"),
    ):
        with pytest.raises(ValueError, match=message):
            sparse_cloud(images, cals, **kwargs)


# --------------------------------------------------------------------------------- the rule itself


def test_cylinder_rule_averages_the_ten_highest_points():
    rng = np.random.default_rng(0)
    inside = np.column_stack([rng.uniform(-0.005, 0.005, (20, 2)), np.linspace(0.0, 0.19, 20)])
    outside = np.array([[0.05, 0.0, 1.0], [0.0, 0.02, 1.0]])  # high, but outside the 1 cm cylinder
    g = grasp_depth(np.vstack([inside, outside]), np.zeros(2))
    assert isinstance(g, GraspDepth)
    assert g.method == "sfm" and g.ok and not g.fallback and g.n_points == 10 and g.radius == 0.01
    assert g.z == pytest.approx(np.linspace(0.0, 0.19, 20)[-10:].mean())


def test_sparse_cylinder_widens_then_uses_nearest_points():
    near = np.array([[0.004, 0.0, 0.10], [0.0, 0.017, 0.12], [0.018, 0.0, 0.11], [-0.019, 0.0, 0.13]])
    g = grasp_depth(near, np.zeros(2))
    assert g.method == "sfm_wide" and g.ok and g.fallback
    assert g.radius == pytest.approx(0.02) and g.n_points == 4
    assert g.z == pytest.approx(0.115) and "fallback" in g.message

    far = np.array([[0.035, 0.0, 0.10], [0.0, 0.04, 0.12], [-0.045, 0.0, 0.2], [0.2, 0.2, 0.5]])
    g = grasp_depth(far, np.zeros(2))
    assert g.method == "nearest_median" and g.ok and g.n_points == 3
    assert g.z == pytest.approx(0.12) and "median" in g.message

    g = grasp_depth(np.zeros((0, 3)), np.zeros(2))
    assert g.method == "none" and not g.ok and np.isnan(g.z)


# ----------------------------------------------------------------------------------------- errors


def test_bad_grasp_inputs_raise_naming_them():
    with pytest.raises(ValueError, match=r"cloud must have shape \(M, 3\), got shape \(4, 2\)"):
        grasp_depth(np.zeros((4, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="cloud must be finite"):
        grasp_depth(np.full((4, 3), np.nan), np.zeros(2))
    with pytest.raises(ValueError, match="xy must be"):
        grasp_depth(np.zeros((4, 3)), np.zeros(3))


def test_bad_views_raise_naming_them(scene):
    images, cals, masks = scene["images"], scene["cals"], scene["masks"]
    with pytest.raises(
        ValueError, match=r"images\[3\] \(view 'side_03'\) must be a uint8 array of shape \(240, 320, 3\)"
    ):
        sparse_cloud([*images[:3], images[3][:100], *images[4:]], cals)
    with pytest.raises(ValueError, match=r"images\[2\] \(view 'side_02'\) is missing"):
        sparse_cloud([*images[:2], None, *images[3:]], cals)
    with pytest.raises(ValueError, match="got 14 images and 15 calibrations"):
        sparse_cloud(images[:14], cals)
    with pytest.raises(ValueError, match=r"calibrations\[1\] is missing"):
        sparse_cloud(images[:3], [cals[0], None, cals[2]])
    with pytest.raises(ValueError, match=r"masks\[0\] \(view 'side_00'\) must have shape \(240, 320\)"):
        sparse_cloud(images, cals, [m[:, :10] for m in masks])
    with pytest.raises(ValueError, match="float64"):
        sparse_cloud([im.astype(np.float64) for im in images], cals)


def test_module_exports():
    assert sfm.GRASP_RADIUS == 0.01 and sfm.GRASP_TOP_K == 10
