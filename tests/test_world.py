"""The bag mesh and the bag world: rest geometry, deterministic drops, health, cameras, jaw capture."""

import cv2
import numpy as np
import pytest

from iim_lerobot.sim.bag import build_bag_mesh
from iim_lerobot.sim.variants import VARIANTS

# ------------------------------------------------------------------------------------------- mesh


def test_keypoint_vertices_are_distinct():
    mesh = build_bag_mesh(VARIANTS["white"])
    kv = mesh.keypoint_vertex
    assert kv.shape == (19,)
    assert len(set(kv.tolist())) == 19
    assert kv.min() >= 0 and kv.max() < len(mesh.points)


def test_triangles_are_non_degenerate():
    mesh = build_bag_mesh(VARIANTS["white"])
    tri = mesh.triangles
    assert tri.ndim == 2 and tri.shape[1] == 3 and len(tri) > 0
    assert tri.min() >= 0 and tri.max() < len(mesh.points)
    distinct = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    assert distinct.all(), f"{int((~distinct).sum())} triangles repeat a vertex"


# ------------------------------------------------------------------------------------------- world


def test_drop_is_deterministic_per_seed(white_world):
    w = white_world
    w.reset(3)
    a = w.vertices
    w.reset(3)
    b = w.vertices
    assert np.all(np.isfinite(a))
    assert np.array_equal(a, b), f"max difference {np.abs(a - b).max():.3g} m for the same seed"
    w.reset(4)
    c = w.vertices
    assert not np.array_equal(a, c)
    assert np.abs(a - c).max() > 1e-3


def test_snapshot_restores_the_bag_across_filler_models(white_world):
    """restore puts the bag back even after a reset switched to the other filler's model, and the same
    pick-and-place from the restored state ends where it ended the first time."""
    from iim_lerobot.expert import expert_action
    from iim_lerobot.sim.state import world_state
    from iim_lerobot.task.state import encode_state

    w = white_world
    # reset draws the seed's filler first: one seed per filler model
    seed_of = {int(np.random.default_rng(s).integers(len(w.params.fillers))): s for s in range(20, -1, -1)}
    w.reset(seed_of[0])
    before = w.vertices
    snap = w.snapshot()
    a = expert_action(encode_state(world_state(w)))
    w.pick_and_place(a.grasps(), int(a.place))
    first = w.vertices
    assert np.abs(first - before).max() > 0.05  # the bag was moved
    w.reset(seed_of[1])
    assert w.filler_index != snap.filler_index
    w.restore(snap)
    np.testing.assert_array_equal(w.vertices, before)
    w.pick_and_place(a.grasps(), int(a.place))
    np.testing.assert_array_equal(w.vertices, first)


def test_drops_are_healthy(white_world):
    """A drop is a chaotic rollout, so its health is a rate: at least 2 of drops 0-2 (all 3 here) settle
    healthy, and every healthy one lies settled on the table with finite film."""
    w = white_world
    health = {}
    for seed in (0, 1, 2):
        w.reset(seed)
        h = w.health
        health[seed] = (h.ok, h.unstable, h.filler_out, h.off_table, list(h.notes))
        if not h.ok:
            continue
        v = w.vertices
        assert np.all(np.isfinite(v)), seed
        assert v[:, 2].min() > -0.01, f"seed {seed}: film below the table surface"
        assert v[:, 2].max() < 0.5, f"seed {seed}: film still in the air after the drop settled"
    assert sum(ok for ok, *_ in health.values()) >= 2, health


def test_a_drop_that_spills_the_filler_is_drawn_again(white_world, monkeypatch):
    """reset draws the drop again from the same generator while the filler lies out of the bag, up to
    MAX_DROP_DRAWS; a set-down bag is never drawn again."""
    from iim_lerobot.sim.world import DROP_SPILL, MAX_DROP_DRAWS, BagWorld

    w = white_world
    for seed in (0, 1):  # the real check: a drop handed out has its filler in the bag (or ran out of draws)
        w.reset(seed)
        assert w.filler_outside() <= DROP_SPILL or w.drop_draws == MAX_DROP_DRAWS, seed
    monkeypatch.setattr(BagWorld, "drop_spilled", lambda self: False)
    w.reset(5)
    first = w.vertices
    assert w.drop_draws == 1
    spills = iter([True, False])
    monkeypatch.setattr(BagWorld, "drop_spilled", lambda self: next(spills))
    w.reset(5)
    assert w.drop_draws == 2
    assert np.abs(w.vertices - first).max() > 0.01  # the second draw is another drop
    monkeypatch.setattr(BagWorld, "drop_spilled", lambda self: True)
    w.reset(5)
    assert w.drop_draws == MAX_DROP_DRAWS
    w.reset(5, pose="upright")
    assert w.drop_draws == 1


@pytest.mark.parametrize("seed", [0, 2])
def test_visible_keypoints_land_on_the_bag_mask(white_world, seed):
    w = white_world
    w.reset(seed)
    kp = w.keypoints_2d("top")
    mask = w.bag_mask("top")
    h, wd = w.camera_size("top")
    assert kp.shape == (19, 3)
    assert mask.shape == (h, wd) and mask.dtype == bool
    assert mask.any(), "the bag is not in the top view"
    dil = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    vis = kp[:, 2] > 0.5
    assert vis.sum() >= 3, f"only {int(vis.sum())} keypoints visible from the top"
    u = kp[vis, 0].astype(int)
    v = kp[vis, 1].astype(int)
    hit = dil[v, u]
    assert hit.mean() >= 0.9, f"{int((~hit).sum())} of {len(hit)} visible keypoints fall off the bag mask"


def test_side_calibration_round_trip(white_world):
    w = white_world
    w.reset(0)
    cal = w.calibration("side_03")
    X = w.keypoints_3d()
    uv, depth = cal.project(X)
    assert np.all(depth > 0)
    np.testing.assert_allclose(cal.backproject(uv, depth), X, rtol=0, atol=1e-6)


def test_top_camera_field_of_view_at_table_height(white_world):
    cal = white_world.calibration("top")
    height = cal.camera_center[2]
    assert height > 0.3
    corners = np.array([[0.0, 0.0], [cal.width, 0.0], [0.0, cal.height], [cal.width, cal.height]])
    P = cal.backproject(corners, np.full(4, height))
    np.testing.assert_allclose(P[:, 2], 0.0, atol=1e-9)  # depth = camera height lands on the table
    np.testing.assert_allclose(np.abs(P[:, 0]), 0.55, atol=2e-3)  # 1.10 m x 0.825 m round the centre
    np.testing.assert_allclose(np.abs(P[:, 1]), 0.4125, atol=2e-3)


def test_grasp_candidates_are_the_pixels_over_the_workspace():
    """The view is wider than the arms' reach: the reach mask is the pixels whose centre lies over the
    paper's 75.4 x 56.6 cm workspace, by the pinhole's similar triangles alone (1.10 m over 160 pixels)."""
    from iim_lerobot.planning.grasp_selection import reach_mask
    from iim_lerobot.task.actions import WORKSPACE_HIGH, WORKSPACE_LOW
    from iim_lerobot.task.cameras import top_calibration

    reach = reach_mask(top_calibration((120, 160)))
    x = (np.arange(160) + 0.5 - 80) * 1.10 / 160
    y = (60 - np.arange(120) - 0.5) * 0.825 / 120  # image up = table +y
    expect = (np.abs(x)[None, :] <= 0.377) & (np.abs(y)[:, None] <= 0.283)
    np.testing.assert_array_equal(reach, expect)
    assert 0.4 < reach.mean() < 0.5  # (0.754 * 0.566) / (1.10 * 0.825) = 0.47
    np.testing.assert_allclose([WORKSPACE_LOW[:2], WORKSPACE_HIGH[:2]], [[-0.377, -0.283], [0.377, 0.283]])


def test_world_free_top_calibration_matches_the_scene_camera(white_world):
    from iim_lerobot.task.cameras import top_calibration

    scene = white_world.calibration("top")
    free = top_calibration((scene.height, scene.width))
    np.testing.assert_allclose(free.K, scene.K, atol=1e-9)
    np.testing.assert_allclose(free.T_world_camera, scene.T_world_camera, atol=1e-9)


def test_expert_top_mask_matches_the_rendered_mask(white_world):
    """The expert's rasterised silhouette (placement rule input) against MuJoCo's segmentation render."""
    from iim_lerobot.expert import top_mask

    white_world.reset(0, pose="drop")
    rendered = white_world.bag_mask("top")
    raster = top_mask(white_world.vertices, rendered.shape)
    iou = (rendered & raster).sum() / (rendered | raster).sum()
    assert iou > 0.9, f"IoU {iou:.3f}"


# ------------------------------------------------------------------------------------------- capture


def test_jaw_capture_misses_above_film_and_catches_below_a_vertex(white_world):
    w = white_world
    w.reset(1)
    v = w.vertices
    top = int(np.argmax(v[:, 2]))
    above = v[top] + np.array([0.0, 0.0, 0.05])
    for yaw in (0.0, 0.7, np.pi / 2):
        assert len(w.jaw_capture(above, yaw)) == 0, f"closing 5 cm above the film captured film (yaw {yaw})"
    for k in (top, int(np.argmin(v[:, 2])), int(w.mesh.keypoint_vertex[12])):
        got = w.jaw_capture(v[k] - np.array([0.0, 0.0, 0.01]), 0.3)
        assert k in set(got.tolist()), f"closing 1 cm below vertex {k} did not capture it"
        # everything captured lies near the jaw box, not across the bag
        assert np.linalg.norm(v[got, :2] - v[k, :2], axis=1).max() < 0.15


def test_a_pick_says_whether_its_jaws_held_the_bottom_seal(white_world):
    """``held``: a pick on the bottom seal lifts the bag upside down (the filler falls out of the
    mouth); one on a handle's sealed top does not hold the seal."""
    w = white_world
    for where, bottom in (("apex", False), ("bottom", True)):
        w.reset(0, pose="upright")
        v = w.vertices
        verts = w.mesh.apex["right"] if where == "apex" else w.mesh.bottom
        k = verts[np.argmin(np.abs(v[verts, 0] - v[verts, 0].mean()))]  # the middle of the seal
        point = v[k] - np.array([0.0, 0.0, 0.01 if where == "apex" else 0.0])  # as jaw_capture expects
        res = w.pick_and_place({"right": (point, np.pi / 2)}, 0)
        assert not res["missed"]["right"], f"the {where} pick held nothing"
        assert res["held"]["right"] == ("bottom" if bottom else "handle"), where
        assert res["held_handle"]["right"] is (where == "apex")


def test_insert_and_lift_needs_an_opening_that_admits_the_finger(white_world):
    """A standing loop is entered at its deepest point and refused at a crossing 6 mm inside its rim,
    which the closed finger (radius 8 mm) cannot pass without pushing the loop aside. The refusal holds on
    every standing bag tried; the lift at the deepest point is a rate over chaotic rollouts: upright seeds
    0, 1, 2 in order, stopped once 2 have stood and lifted, so one may fail."""
    from iim_lerobot.expert import end_action
    from iim_lerobot.geometry.planes import fit_ring_plane, point_in_polygon
    from iim_lerobot.kinematics.gripper import FINGER_RADIUS
    from iim_lerobot.sim.rings import INSERT_MIN_CLEARANCE, aimed_ring
    from iim_lerobot.task.skeleton import RINGS

    assert INSERT_MIN_CLEARANCE >= FINGER_RADIUS
    w = white_world
    seeds, need, outcomes = (0, 1, 2), 2, {}
    for seed in seeds:
        w.reset(seed, pose="upright")
        a, stands = end_action(w.vertices)
        if not (stands and a is not None):
            outcomes[seed] = "did not stand with both loops open"
        else:
            kp = w.keypoints_3d()
            ring = kp[list(RINGS[aimed_ring(kp, a.R)])]
            plane = fit_ring_plane(ring)
            assert point_in_polygon(a.R, ring, plane) > INSERT_MIN_CLEARANCE, seed
            # bisect along the plane from the aim towards a rim point for a crossing 6 mm inside the rim
            rim = ring[0] - np.dot(ring[0] - plane["centre"], plane["normal"]) * plane["normal"]
            lo, hi = 0.0, 1.0
            for _ in range(40):
                mid = (lo + hi) / 2
                if point_in_polygon(a.R + mid * (rim - a.R), ring, plane) > 0.006:
                    lo = mid
                else:
                    hi = mid
            narrow = a.R + lo * (rim - a.R)
            assert abs(point_in_polygon(narrow, ring, plane) - 0.006) < 5e-4, seed
            before = w.vertices
            refused = w.insert_and_lift({"right": (narrow, a.n_R), "left": (a.L, a.n_L)})
            assert not refused["success"] and "misses the ring opening" in refused["reason"], (seed, refused)
            np.testing.assert_array_equal(w.vertices, before)  # refused before anything moved
            assert w.hooked == {}
            outcomes[seed] = w.insert_and_lift(a.rings())
        won = sum(isinstance(o, dict) and o["success"] for o in outcomes.values())
        if won >= need or won + len(seeds) - len(outcomes) < need:
            break
    assert won >= need, outcomes


def test_an_insertion_whose_gripper_body_meets_the_table_is_refused(white_world):
    """A loop propped open 1-3 cm above the table, entered level as the paper's end step enters such a
    loop: the gripper body behind the finger would go through the table, and insert_and_lift refuses
    before moving anything. The refusal reads the insertion alone, whatever state the bag is in; the same
    level insertion 15 cm up is not refused for the table."""
    from iim_lerobot.kinematics.gripper import TABLE_CLEARANCE, gripper_lowest_z
    from iim_lerobot.task.primitives import INSERT_APPROACH

    w = white_world
    w.reset(0, pose="upright")
    before = w.vertices
    for z in (0.01, 0.02, 0.03):
        c, n = np.array([0.1, 0.0, z]), np.array([1.0, 0.0, 0.0])
        # the body's lowest point at the insertion start, from the gripper model alone
        assert gripper_lowest_z(c - INSERT_APPROACH * n, n) < TABLE_CLEARANCE, z
        out = w.insert_and_lift({"right": (c, n), "left": (c * [-1, 1, 1], -n)})
        assert not out["success"] and "right gripper body meets the table" in out["reason"], (z, out)
        np.testing.assert_array_equal(w.vertices, before)  # refused before anything moved
        assert w.hooked == {}
    high = np.array([0.1, 0.0, 0.15])
    assert gripper_lowest_z(high - INSERT_APPROACH * np.array([1.0, 0.0, 0.0]), [1.0, 0.0, 0.0]) > 0.05
    out = w.insert_and_lift({"right": (high, [1.0, 0.0, 0.0]), "left": (high * [-1, 1, 1], [-1.0, 0.0, 0.0])})
    assert "meets the table" not in out["reason"], out


def _cube(side: float) -> tuple[np.ndarray, np.ndarray]:
    """A closed cube surface, side ``side`` centred on the origin, its 12 triangles facing outwards."""
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * side / 2
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tri = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return v, tri


def test_winding_number_and_outside_depth_on_a_closed_cube():
    from iim_lerobot.geometry.enclosure import outside_depth, winding_number
    from iim_lerobot.sim.bag import layer_surface

    v, tri = _cube(0.2)
    w = winding_number(np.array([[0, 0, 0], [0.09, -0.05, 0.02], [0.2, 0, 0], [0, 0, -0.5]]), v, tri)
    np.testing.assert_allclose(w, [1, 1, 0, 0], atol=1e-9)
    surface = layer_surface(v, tri)  # 2.5 cm apart on the cube's 20 cm edges
    g = np.linspace(-0.05, 0.05, 5)
    body = np.array([[x, y, z] for x in (-0.05, 0.05) for y in g for z in g])  # a 10 cm box in the middle
    assert outside_depth(body, v, tri, surface) == 0.0
    # shifted so that its +x face lies 3 cm beyond the cube's: that face is 3 cm from the film
    depth = outside_depth(body + [0.08, 0, 0], v, tri, surface)
    assert 0.03 - 1e-9 <= depth <= np.hypot(0.03, 0.0125 * np.sqrt(2)), depth


def test_filler_outside_reads_a_filler_taken_out_of_the_bag(white_world):
    w = white_world
    w.reset(1)
    v = w.vertices
    # the filler 20 cm beyond the film on +x: every point of it lies outside and 20 cm or more from the film
    shift = v[:, 0].max() + 0.2 - w.filler_surface_points()[:, 0].min()
    w.data.qpos[w.filler_qadr] += shift
    try:
        assert w.filler_outside() >= 0.2
    finally:
        w.data.qpos[w.filler_qadr] -= shift


def test_a_filler_out_of_the_bag_is_named_where_it_is_and_not_counted_as_poking_through(white_world):
    """A filler 30 cm beside the bag on the table is out; one that rolled off the table's edge and fell is
    out and said to have fallen (the table has no floor: its metres are a fall, not a blow-up). Neither
    counts in ``filler_outside``, the depth a filler pokes through the film."""
    from iim_lerobot.sim.scene import TABLE_HALF
    from iim_lerobot.sim.world import Health

    w = white_world
    w.reset(1)
    centroid = w.vertices.mean(axis=0)
    before = w.data.qpos[w.filler_qadr : w.filler_qadr + 3].copy()
    try:
        for place, fallen in ((centroid + [0.0, 0.8 * w.params.length + 0.05, 0.0], False),
                              (np.array([TABLE_HALF[0] + 0.3, 0.0, -2.0]), True)):  # fmt: skip
            w.health = Health()
            w.data.qpos[w.filler_qadr : w.filler_qadr + 2] = place[:2]
            w.data.qpos[w.filler_qadr + 2] = place[2] if fallen else before[2]
            h = w.check_health()
            assert h.filler_out and not h.ok
            outs = [n for n in h.notes if n.startswith("filler out")]
            assert len(outs) == 1 and ("fell off the table" in outs[0]) == fallen, h.notes
            assert h.filler_outside == 0.0 and not any("pokes" in n for n in h.notes), h.notes
    finally:
        w.data.qpos[w.filler_qadr : w.filler_qadr + 3] = before
        w.health = Health()


def test_rounded_box_filler_geometry():
    """The box filler is the box shrunk by ``edge_radius`` and swept by a sphere of it: its hull points reach
    the half sizes along the axes, lie ``edge_radius`` from the shrunk box, and its lowest point (what
    ``filler_bottom_z`` computes in closed form) matches theirs in any pose."""
    from scipy.spatial.transform import Rotation

    from iim_lerobot.sim.scene import rounded_box_points
    from iim_lerobot.sim.variants import Filler

    f = Filler("box", (0.07, 0.025, 0.06), 0.3, edge_radius=0.015)
    pts = rounded_box_points(f)
    np.testing.assert_allclose(np.abs(pts).max(axis=0), f.size, atol=1e-12)
    inset = np.asarray(f.size) - f.edge_radius
    gap = np.linalg.norm(pts - np.clip(pts, -inset, inset), axis=1)
    np.testing.assert_allclose(gap, f.edge_radius, atol=1e-12)
    for q in Rotation.random(5, random_state=0).as_matrix():
        closed_form = np.abs(q[2]) @ inset + f.edge_radius
        # the hull's points sample each corner's sphere octant 30 degrees apart: the hull lies at most
        # r (1 - cos 21 deg) = 1 mm inside it
        sampled = -(pts @ q.T)[:, 2].min()
        assert 0.0 <= closed_form - sampled < 0.0011, (closed_form, sampled)


def test_a_box_filler_stays_inside_the_film_through_a_pick_and_place():
    """Red's box filler, its edges rounded, stays within the film's collision radius plus a little through
    the expert's first pick-and-place (sharp, it poked 24 mm out through the bottom seam). Each drop is a
    chaotic rollout, so this is a rate: at least 2 of drops 2000-2002 (all 3 here) stay healthy with the
    filler in; the drops run until 2 have passed or 2 can no longer pass."""
    from iim_lerobot import expert as E
    from iim_lerobot.sim.scene import FILM_RADIUS
    from iim_lerobot.sim.world import BagWorld

    w = BagWorld(VARIANTS["red"], side_views=1, top_size=(24, 32), side_size=(24, 32), wrist_size=(24, 32))
    seeds, need = (2000, 2001, 2002), 2
    results = {}
    try:
        for seed in seeds:
            w.reset(seed)
            assert w.params.fillers[w.filler_index].kind == "box"  # red's fillers are all boxes
            grasps, _ = E.expert_adjust(w, 1)
            if grasps == 0:  # the expert ended on the drop: no pick-and-place to judge
                results[seed] = None
                continue
            out = w.health.filler_outside
            results[seed] = (w.health.ok and out < 2 * FILM_RADIUS, out)
            passed = sum(bool(r and r[0]) for r in results.values())
            if passed >= need or passed + len(seeds) - len(results) < need:
                break
    finally:
        w.close()
    assert sum(bool(r and r[0]) for r in results.values()) >= need, results


def test_an_edge_radius_beyond_the_box_is_named():
    from iim_lerobot.sim.variants import resolve_bag

    box = {"kind": "box", "size": [0.07, 0.025, 0.06], "mass": 0.3, "edge_radius": 0.03}
    with pytest.raises(ValueError, match=r"filler edge_radius=0.03 must lie in \[0, 0.025\)"):
        resolve_bag({"variant": "white", "fillers": [box]})


def _slide_bag(w, dx: float) -> None:
    """Slide the bag, film and filler, ``dx`` along x and let it come to rest there."""
    import mujoco

    v = w.vertices + np.array([dx, 0.0, 0.0])
    w._set_vertices(v)
    w.data.qpos[w.filler_qadr] += dx
    w.data.qvel[:] = 0.0
    mujoco.mj_forward(w.model, w.data)
    w.settle(max_time=1.0)


def test_the_expert_takes_a_bag_beyond_its_reach_back_by_the_part_in_reach(white_world):
    """A bag lying mostly beyond the arms' workspace is taken by film in reach (a grasp the capture rule
    fills) and carried back, not by a point clipped to the workspace edge above empty table."""
    from iim_lerobot.expert.expert import captures, expert_action_from_state
    from iim_lerobot.sim.state import world_state
    from iim_lerobot.task.actions import WORKSPACE_HIGH, decode
    from iim_lerobot.task.state import encode_state

    w = white_world
    back, seeds = 0, range(3)
    for seed in seeds:
        w.reset(seed, pose="drop")
        _slide_bag(w, WORKSPACE_HIGH[0] - 0.06 - w.vertices[:, 0].min())  # 6 cm of the bag in reach
        v = w.vertices
        assert np.mean(v[:, 0] > WORKSPACE_HIGH[0]) > 0.5
        a = decode(expert_action_from_state(encode_state(world_state(w))))
        assert a.R[0] <= WORKSPACE_HIGH[0] - 0.01
        assert captures(v, a.R, a.theta_R), f"seed {seed}: the expert's grasp at {a.R} closes on no film"
        before = float(np.median(v[:, 0]))
        w.pick_and_place(a.grasps(), int(a.place))
        back += float(np.median(w.vertices[:, 0])) < before - 0.05
    assert back >= len(seeds) - 1, f"the bag came back into reach in {back} of {len(seeds)} tries"
