"""Cross-view correspondence of view-canonical keypoints: the schema's symmetries, recovery of random
per-view relabellings, the table-frame convention, a rendered world state, and input errors."""

import numpy as np
import pytest

from iim_lerobot.geometry.camera import CameraCalibration
from iim_lerobot.geometry.correspondence import NUM_SLOTS, SLOT_NAMES, relabel, skeleton_from_detections
from iim_lerobot.geometry.triangulation import triangulate_points
from iim_lerobot.perception.pbpose import (
    SYMMETRIES,
    canonical_keypoint_vertices,
    mirror_permutations,
    project_keypoints,
)
from iim_lerobot.task import skeleton as sk

K = sk.KEYPOINT_INDEX
BACK = {k: sk.NUM_KEYPOINTS + j for j, k in enumerate(sk.FRONT_LAYER_POINTS)}  # back-film slots
PERMS = np.array([sk.SYMMETRY_PERMUTATIONS[s] for s in sk.SYMMETRY_NAMES])


def look_at(name, eye, target=(0.0, 0.0, 0.15), size=(320, 240), f=280.0):
    """A synthetic OpenCV camera at ``eye`` looking at ``target`` (table frame, z up)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = eye
    w, h = size
    return CameraCalibration(name, w, h, [[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], T, np.zeros(5))


def side_rig(n=15, radius=0.62):
    """Like the env's side views: azimuths all round, elevations cycling 25 / 40 / 55 degrees."""
    az = np.radians(-90 + np.arange(n) * 360.0 / n)
    el = np.radians(np.array([25.0, 40.0, 55.0])[np.arange(n) % 3])
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    return [look_at(f"side_{i:02d}", np.array([0, 0, 0.15]) + radius * d[i]) for i in range(n)]


def standing_bag(rng, jitter=0.004):
    """21 slots (``SLOT_NAMES``) of a standing bag already in the table-frame labels: the right ring at
    larger x, the front film at smaller y (towards the robot)."""
    P = np.zeros((NUM_SLOTS, 3))
    for ring, x0 in (("left", -0.09), ("right", 0.09)):
        for p in sk.RING_POINTS:
            layer, level = p.split("_")
            z = {"foot": 0.20, "mid": 0.26, "top": 0.30}[level]
            y = {"foot": 0.035, "mid": 0.025, "top": 0.01}[level] * (-1 if layer == "front" else 1)
            dx = {"foot": 0.0, "mid": 0.025, "top": 0.0}[level] * (1 if ring == "right" else -1)
            P[K[f"{ring}_ring_{p}"]] = [x0 + dx, y, z]
    P[K["mouth_centre"]], P[BACK[K["mouth_centre"]]] = [0, -0.045, 0.2], [0, 0.045, 0.2]
    P[K["body_centre"]], P[BACK[K["body_centre"]]] = [0, -0.055, 0.1], [0, 0.055, 0.1]
    P[K["left_side_mid"]], P[K["right_side_mid"]] = [-0.13, 0, 0.1], [0.13, 0, 0.1]
    P[K["bottom_left"]], P[K["bottom_centre"]], P[K["bottom_right"]] = [-0.13, 0, 0], [0, 0, 0], [0.13, 0, 0]
    return P + rng.normal(0.0, jitter, P.shape)


def view_canonical(P, s):
    """The 19 points view ``s`` labels (``SYMMETRIES`` index): the physical slots permuted, and under
    front_back the front-layer labels naming the back film's points."""
    idx = PERMS[s].copy()
    if s & 2:
        for k, b in BACK.items():
            idx[k] = b
    return P[idx]


def render_views(cals, P, sym, noise_px, rng):
    uv = np.stack([c.project(view_canonical(P, int(s)))[0] for c, s in zip(cals, sym, strict=True)])
    return uv + rng.normal(0.0, noise_px, uv.shape)


# -------------------------------------------------------------------------------- the symmetries


def test_symmetry_permutations_are_the_mesh_mirrors():
    """The index permutations of skeleton.py are what pbpose's vertex mirrors do to the keypoint vertices;
    only the front-layer points go to vertices that carry no keypoint under front_back."""
    from iim_lerobot.sim.bag import build_bag_mesh
    from iim_lerobot.sim.variants import VARIANTS

    assert sk.SYMMETRY_NAMES == SYMMETRIES
    mesh = build_bag_mesh(VARIANTS["white"])
    mirrors = mirror_permutations(mesh.points)
    kv = mesh.keypoint_vertex
    for name, perm in sk.SYMMETRY_PERMUTATIONS.items():
        got, want = mirrors[name][kv], kv[list(perm)]
        differ = set(np.flatnonzero(got != want).tolist())
        assert differ == (set(sk.FRONT_LAYER_POINTS) if "front" in name or name == "both" else set()), name
        assert not np.isin(got[list(differ)], kv).any()


def test_symmetries_are_commuting_involutions_composed_by_xor():
    for a in range(4):
        assert (PERMS[a][PERMS[a]] == np.arange(19)).all()
        for b in range(4):
            assert (PERMS[a][PERMS[b]] == PERMS[a ^ b]).all()
    assert sk.KEYPOINT_NAMES[PERMS[1][K["left_ring_front_top"]]] == "right_ring_front_top"
    assert sk.KEYPOINT_NAMES[PERMS[2][K["left_ring_front_top"]]] == "left_ring_back_top"
    assert sk.KEYPOINT_NAMES[PERMS[1][K["bottom_left"]]] == "bottom_right"
    assert SLOT_NAMES[BACK[K["mouth_centre"]]] == "mouth_centre_back_layer"


# ------------------------------------------------------------------------- synthetic recovery


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_relabellings_with_noise_and_an_outlier_view_are_undone(seed):
    rng = np.random.default_rng(seed)
    cals = side_rig()
    P = standing_bag(rng)
    sym = rng.integers(0, 4, len(cals))
    uv = render_views(cals, P, sym, 1.0, rng)
    bad = 6
    uv[bad] = uv[bad, ::-1] + rng.normal(0, 30, (19, 2))  # a detector that saw something else
    conf = np.ones((len(cals), 19))
    # as-labelled triangulation mixes the handles: the test below can tell right from wrong
    naive = triangulate_points(uv, cals, conf)
    assert np.nanmean(np.linalg.norm(naive.points - P[:19], axis=1)) > 0.02

    out = skeleton_from_detections(uv, conf, cals)
    good = np.arange(len(cals)) != bad
    # the truth is already in the table-frame labels, so the applied relabellings come back exactly
    np.testing.assert_array_equal(out.symmetry[good], sym[good])
    np.testing.assert_array_equal(out.permutations[good], PERMS[sym[good]])
    assert out.outlier_views.tolist() == (~good).tolist()
    shared = [i for i in range(19) if i not in BACK]  # the front-layer points split by the film seen
    assert out.valid.all() and (out.num_views[shared] >= 13).all()
    assert (out.num_views[list(BACK)] + out.triangulation.num_views[19:] >= 13).all()
    err_mm = np.linalg.norm(out.points - P[:19], axis=1) * 1e3
    assert err_mm.max() < 3.0, f"max 3-D error {err_mm.max():.2f} mm (1 px noise, 14 good views)"
    back_mm = np.linalg.norm(out.back_layer_points - P[19:], axis=1) * 1e3
    assert ((sym[good] & 2) > 0).sum() >= 2  # (this seed has views that saw the back film in front)
    assert back_mm.max() < 3.0, f"back-film points off by {back_mm} mm"
    assert np.nanmax(out.reprojection_error) < 3.0 and out.view_error[bad] > 10 * out.view_error[good].max()
    assert out.rings["right"].ok and out.rings["right"].centre[0] > out.rings["left"].centre[0]


def test_output_frame_is_the_table_frame_whatever_the_bag_heading():
    """Turn the bag by 180 degrees about z: its physical left ring is now on the robot's right and its front
    film away from the robot, so the output must name the points by the mirrored labels ("both")."""
    rng = np.random.default_rng(5)
    cals = side_rig()
    P = standing_bag(rng, jitter=0.002)
    turned = P * [-1.0, -1.0, 1.0]  # physical identities kept, now facing away
    sym = rng.integers(0, 4, len(cals))
    out = skeleton_from_detections(render_views(cals, turned, sym, 0.5, rng), None, cals)
    expect = view_canonical(turned, 3)  # the table-frame labelling of the turned bag
    np.testing.assert_array_equal(out.symmetry, sym ^ 3)
    assert np.linalg.norm(out.points - expect, axis=1).max() < 2e-3
    assert out.rings["right"].centre[0] > 0 > out.rings["left"].centre[0]
    front = [K[f"{r}_ring_front_{p}"] for r in ("left", "right") for p in ("foot", "mid", "top")]
    back = [K[f"{r}_ring_back_{p}"] for r in ("left", "right") for p in ("foot", "mid", "top")]
    assert out.points[front, 1].mean() < out.points[back, 1].mean()


def test_missing_observations_and_a_blank_view():
    rng = np.random.default_rng(3)
    cals = side_rig()
    P = standing_bag(rng)
    sym = rng.integers(0, 4, len(cals))
    uv = render_views(cals, P, sym, 0.5, rng)
    conf = rng.uniform(0.5, 1.0, uv.shape[:2])
    conf[rng.random(conf.shape) < 0.3] = 0.0  # 30 % unseen, as NaN pixels
    conf[2] = 0.0
    uv[conf == 0] = np.nan
    out = skeleton_from_detections(uv, conf, cals)
    seen = (conf > 0).sum(axis=1) > 0
    np.testing.assert_array_equal(out.symmetry[seen], sym[seen])
    assert not out.outlier_views.any() and np.isinf(out.view_error[2])
    assert np.linalg.norm(out.points - P[:19], axis=1).max() < 3e-3


# --------------------------------------------------------------------------- a rendered world state


def test_rendered_world_state_gives_the_true_ring_planes(white_world):
    """Ground-truth 2-D keypoints of the 15 side views, labelled view-canonically as PBPose labels them."""
    w = white_world
    w.reset(3)
    perms = mirror_permutations(w.mesh.points)
    verts = w.vertices
    names = [n for n in w.camera_names() if n.startswith("side_")]
    cals = [w.calibration(n) for n in names]
    uv, conf, sym = [], [], []
    for n, cal in zip(names, cals, strict=True):
        kv, s = canonical_keypoint_vertices(verts, w.mesh.keypoint_vertex, perms, cal)
        kp = project_keypoints(verts[kv], cal, w.render(n, "depth"))
        uv.append(kp[:, :2])
        conf.append((kp[:, 2] > 0).astype(float))  # every point inside the image, hidden or not
        sym.append(s)
    out = skeleton_from_detections(np.stack(uv), np.stack(conf), cals)
    sym = np.array(sym)
    G = out.symmetry ^ sym
    assert (G == G[0]).all(), f"views disagree: chosen {out.symmetry}, pbpose's {sym}"
    truth = w.ring_geometry()
    kp3 = w.keypoints_3d()[PERMS[G[0]]]
    assert np.linalg.norm(out.points - kp3, axis=1)[[i for i in range(19) if i not in BACK]].max() < 1e-3
    right_is = max(truth, key=lambda r: truth[r]["centre"][0])
    for name, ring in out.rings.items():
        ref = truth[right_is if name == "right" else ({"left", "right"} - {right_is}).pop()]
        angle = np.degrees(np.arccos(np.clip(np.dot(ring.normal, ref["normal"]), -1, 1)))
        assert angle < 1.0, f"{name} ring normal off by {angle:.2f} deg"
        assert np.linalg.norm(ring.centre - ref["centre"]) < 1e-3


# ----------------------------------------------------------------------------------------- errors


def test_bad_inputs_raise_naming_the_argument():
    cals = side_rig(4)
    uv = np.zeros((4, 19, 2))
    with pytest.raises(ValueError, match=r"uv must have shape \(V, 19, 2\), got shape \(4, 12, 2\)"):
        skeleton_from_detections(np.zeros((4, 12, 2)), None, cals)
    with pytest.raises(ValueError, match=r"at least 2 views.*\(1, 19, 2\)"):
        skeleton_from_detections(uv[:1], None, cals[:1])
    with pytest.raises(ValueError, match=r"got 3 calibrations for uv of shape \(4, 19, 2\)"):
        skeleton_from_detections(uv, None, cals[:3])
    with pytest.raises(ValueError, match=r"confidence must have shape .*\(4, 19\).*\(4, 18\)"):
        skeleton_from_detections(uv, np.ones((4, 18)), cals)
    bad = uv.copy()
    bad[2, 7] = np.nan
    with pytest.raises(ValueError, match=r"uv has non-finite values at \(view, point\) \(2, 7\)"):
        skeleton_from_detections(bad, np.ones((4, 19)), cals)
    conf = np.ones((4, 19))
    conf[2, 7] = 0.0
    skeleton_from_detections(bad + 100.0, conf, cals)  # NaN with confidence 0: not used, no error
    with pytest.raises(ValueError, match="match_threshold_px"):
        skeleton_from_detections(uv, None, cals, match_threshold_px=0.0)
    with pytest.raises(ValueError, match=r"relabel: symmetry\[1\] = 4"):
        relabel(uv, conf, [0, 4, 0, 0])
