"""The T-shirt bag: its mesh's topology (gussets folded in along their crease, seals through every layer, each
handle a loop of film round a hole), its laid-flat size, the validation of its parameters, and the loop and
footprint read-outs on hand-made geometry of known size."""

from collections import defaultdict
from dataclasses import replace

import numpy as np
import pytest

from iim_lerobot.kinematics.gripper import FINGER_RADIUS
from iim_lerobot.sim.bag import build_bag_mesh
from iim_lerobot.sim.rings import footprint_area, loop_opening, loop_openings, segment_film_hit
from iim_lerobot.sim.variants import VARIANTS, BagParams, resolve_bag
from iim_lerobot.task.skeleton import RINGS


def _edges(mesh) -> dict[frozenset, int]:
    count: dict[frozenset, int] = defaultdict(int)
    for a, b, c in mesh.triangles:
        for e in ((a, b), (b, c), (c, a)):
            count[frozenset(e)] += 1
    return count


def _connected(mesh, start: int, goal: int, allowed: set[int]) -> bool:
    """Whether a path of mesh edges joins ``start`` to ``goal`` through ``allowed`` vertices only."""
    nbr = defaultdict(set)
    for e in _edges(mesh):
        a, b = tuple(e)
        nbr[a].add(b)
        nbr[b].add(a)
    seen, todo = {start}, [start]
    while todo:
        v = todo.pop()
        for u in nbr[v] & allowed - seen:
            seen.add(u)
            todo.append(u)
    return goal in seen


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_every_variant_is_a_gusseted_bag_inside_the_papers_sizes(name):
    p = VARIANTS[name]
    assert 0.337 <= p.width <= 0.425 and 0.402 <= p.length <= 0.423
    assert p.gusset_depth >= 0.04
    mesh = build_bag_mesh(p)
    x = mesh.points[:, 0]
    assert abs((x.max() - x.min()) - p.width) < 1e-9
    # laid flat, the film from the bottom seal up the side fold to the handle's sealed top is the bag's length
    side = mesh.points[np.isclose(x, x.min())]
    fold = np.array(
        [side[side[:, 2] == z][np.argmax(side[side[:, 2] == z][:, 1])] for z in np.unique(side[:, 2])]
    )
    length = float(np.sum(np.linalg.norm(np.diff(fold, axis=0), axis=1)))
    assert abs(length - p.length) < 0.03 * p.length, (length, p.length)


def test_each_side_gusset_folds_in_along_its_crease():
    p = VARIANTS["white"]
    mesh = build_bag_mesh(p)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        crease = mesh.points[mesh.gusset_crease[side]]
        edge = -sign * p.width / 2
        depth = sign * (crease[:, 0] - edge)  # how far inside the side fold the crease lies
        assert np.all(crease[:, 1] == 0.0)  # midway between the front and back panels
        assert depth[0] == pytest.approx(p.gusset_depth / 2)  # folded flat in the bottom seal
        assert depth.max() == pytest.approx(p.gusset_depth / 2) and depth.min() >= -1e-9
        assert depth[-1] < 0.1 * p.gusset_depth  # unfolded in the opened body
    # the flat bag has no gusset
    assert all(len(c) == 0 for c in build_bag_mesh(replace(p, gusset_depth=0.0)).gusset_crease.values())


def test_the_seals_join_every_layer_and_the_film_elsewhere_is_one_sheet():
    p = VARIANTS["white"]
    mesh = build_bag_mesh(p)
    pts = mesh.points
    # bottom seal: one vertex per column, all in the seal line; four layers meet at its gusset part
    assert np.allclose(pts[mesh.bottom][:, 1:], 0.0)
    assert len(np.unique(pts[mesh.bottom][:, 0].round(9))) == len(mesh.bottom)
    # every bottom vertex carries film on the front (y > 0 neighbours) and on the back (y < 0)
    for v in mesh.bottom:
        tri = mesh.triangles[(mesh.triangles == v).any(axis=1)]
        ys = pts[tri.ravel(), 1]
        assert ys.max() > 0.01 and ys.min() < -0.01, v
    count = _edges(mesh)
    assert max(count.values()) <= 4  # at most four layers meet at a seal edge
    assert sum(n == 4 for n in count.values()) > 0  # ...and they do: the gusset's part of the seals
    # no two vertices coincide except through the merging of the seals
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(len(pts))
    assert d.min() > 0.005
    for h in ("left", "right"):
        top = pts[mesh.apex[h]]
        assert np.allclose(top[:, 1], 0.0) and np.ptp(top[:, 2]) < 1e-9  # the sealed top: one line


@pytest.mark.parametrize("handle", ["left", "right"])
def test_each_handle_is_a_loop_of_film_round_a_hole(handle):
    p = VARIANTS["white"]
    mesh = build_bag_mesh(p)
    pts = mesh.points
    ring = pts[mesh.keypoint_vertex[list(RINGS[handle])]]
    loop = loop_opening(ring)
    # the loop is a ring of film: its front foot joins its back foot through the handle's film over the seal
    front_foot, back_foot = mesh.keypoint_vertex[list(RINGS[handle])][[0, 5]]
    handle_film = set(mesh.handle_vertices[handle].tolist()) | {int(front_foot), int(back_foot)}
    assert _connected(mesh, int(front_foot), int(back_foot), handle_film)
    # ...round a hole: a finger along the loop's normal through its aim point meets no film of the loop
    n = loop["normal"]
    layers = np.concatenate([mesh.handle_front[handle], mesh.handle_back[handle], mesh.apex[handle]])
    own = mesh.triangles[np.isin(mesh.triangles, layers).all(axis=1)]
    assert segment_film_hit(pts, own, loop["aim"] - 0.02 * n, loop["aim"] + 0.02 * n) is None
    # ...and the film closes round it: from the aim point, in the loop's plane, towards the front layer, the
    # sealed top and the back layer, a line meets the loop's film within 10 cm
    for k in (1, 2, 4):  # front_mid, front_top, back_mid
        d = ring[k] - loop["aim"]
        d = d - (d @ n) * n
        assert (
            segment_film_hit(pts, own, loop["aim"], loop["aim"] + 0.1 * d / np.linalg.norm(d)) is not None
        ), k
    # the rest loop is about as wide as the gusset is deep: a finger fits with room to spare
    width = float(np.linalg.norm(ring[0] - ring[5]))
    assert p.gusset_depth <= width <= p.gusset_depth + 0.06
    assert loop["finger_room"] > 0.02


def test_the_flat_bag_handles_open_only_as_slits():
    """The reference the T-shirt bag is measured against: without gussets a handle's front and back layers
    meet at the side fold, so its rest loop is far narrower than the gusseted one's."""
    p = VARIANTS["white"]
    gusset = loop_openings(build_bag_mesh(p).points, build_bag_mesh(p))
    flat_mesh = build_bag_mesh(replace(p, gusset_depth=0.0))
    flat = loop_openings(flat_mesh.points, flat_mesh)
    for h in ("left", "right"):
        assert flat[h]["clearance"] < 0.5 * gusset[h]["clearance"]


@pytest.mark.parametrize(
    ("over", "named"),
    [
        ({"gusset_depth": 0.02}, "gusset_depth=0.02"),
        ({"gusset_depth": 0.3}, "gusset_depth=0.3"),
        ({"gusset_depth": 0.16, "handle_width": 0.08}, "handle_width=0.08"),
        ({"gusset_depth": "deep"}, "gusset_depth='deep'"),
        ({"gusset_depth": None}, "gusset_depth has no value"),
    ],
)
def test_bad_gusset_parameters_are_refused_by_name(over, named):
    with pytest.raises(ValueError, match=named.replace("(", r"\(")):
        resolve_bag({"variant": "white", **over})


def test_a_gusset_depth_given_as_text_is_read_as_a_number():
    assert resolve_bag({"variant": "red", "gusset_depth": "0.1"}).gusset_depth == 0.1
    assert BagParams(gusset_depth=0.0).validate().gusset_depth == 0.0  # the flat bag


def _ring(points_2d: np.ndarray) -> np.ndarray:
    """Ring points on the plane x = 0.3 (a loop seen along x, as a handle's is), (y, z) from ``points_2d``."""
    return np.column_stack([np.full(len(points_2d), 0.3), points_2d])


def test_loop_opening_of_a_hand_made_hexagon():
    R = 0.05
    ang = np.radians(np.arange(6) * 60.0)
    lo = loop_opening(_ring(np.column_stack([R * np.cos(ang), 0.2 + R * np.sin(ang)])), away_from=np.zeros(3))
    assert lo["area"] == pytest.approx(1.5 * np.sqrt(3) * R * R, rel=1e-6)
    assert lo["clearance"] == pytest.approx(R * np.sqrt(3) / 2, rel=0.02)  # the inscribed circle's radius
    assert lo["finger_room"] == pytest.approx(lo["clearance"] - FINGER_RADIUS)
    assert np.allclose(lo["aim"], [0.3, 0.0, 0.2], atol=2e-3)
    assert np.allclose(lo["normal"], [1.0, 0.0, 0.0])  # away from the body, here at the origin


def test_loop_opening_of_a_hand_made_slit():
    # a 10 cm tall loop whose layers are 12 mm apart: a 16 mm finger does not fit
    ys = np.array([0.006, 0.006, 0.006, -0.006, -0.006, -0.006])
    zs = np.array([0.0, 0.05, 0.1, 0.1, 0.05, 0.0])
    lo = loop_opening(_ring(np.column_stack([ys, zs])))
    assert lo["clearance"] == pytest.approx(0.006, rel=0.05)
    assert lo["finger_room"] < 0
    assert lo["area"] == pytest.approx(0.012 * 0.1, rel=1e-6)


def test_footprint_of_a_hand_made_sheet_flat_and_folded():
    sq = np.array([[0, 0, 0], [0.3, 0, 0], [0.3, 0.2, 0], [0, 0.2, 0]], float)
    tri = np.array([[0, 1, 2], [0, 2, 3]])
    assert footprint_area(sq, tri) == pytest.approx(0.06, rel=0.03)
    # the same sheet folded in half over x = 0.15: its far half lies on top of the near one
    mid = np.array([[0.15, 0, 0], [0.15, 0.2, 0]], float)
    folded = np.array([sq[0], mid[0], [0, 0, 0.01], [0, 0.2, 0.01], mid[1], sq[3]])
    tri2 = np.array([[0, 1, 4], [0, 4, 5], [1, 2, 3], [1, 3, 4]])
    assert footprint_area(folded, tri2) == pytest.approx(0.03, rel=0.05)


def test_the_env_refuses_the_flat_bag_by_name():
    from iim_lerobot.envs.plastic_bag import PlasticBagEnv

    with pytest.raises(ValueError, match="gusset_depth=0"):
        PlasticBagEnv(task="adjust", bag={"variant": "white", "gusset_depth": 0.0})


def test_layers_tilt_of_hand_made_loops_side_by_side_and_stacked():
    from iim_lerobot.sim.rings import layers_tilt

    zs = np.array([0.0, 0.05, 0.1, 0.1, 0.05, 0.0])
    side_by_side = np.column_stack([np.zeros(6), [0.05, 0.05, 0.05, -0.05, -0.05, -0.05], zs])
    assert layers_tilt(side_by_side) == pytest.approx(0.0, abs=1e-9)
    # the same loop laid on its back: the front layer 10 cm above the back one
    stacked = side_by_side[:, [0, 2, 1]] * [1, 1, -1] + [0, 0, 0.05]
    assert layers_tilt(stacked) == pytest.approx(90.0, abs=1e-6)
    # tipped half way: 45 degrees
    c = np.cos(np.pi / 4)
    half = np.column_stack([side_by_side[:, 0], side_by_side[:, 1] * c, side_by_side[:, 1] * c + zs])
    assert layers_tilt(half) == pytest.approx(45.0, abs=1e-6)


@pytest.mark.parametrize("bag", ["white", "grey"])
def test_the_loops_of_the_bags_the_expert_stands_are_open(bag):
    """Where the expert declares the end (the bag standing, before insert-and-lift), a finger enters every
    loop by the expert's own condition; the T-shirt bag's loops are open far wider than that: at least 30 mm
    round the aim point in most of them (the median measured by ``iim-benchmark loops``: 43-49 mm), and they
    stand side by side rather than one above the other. Rates over the states of seeds 0-3: a rollout is
    chaotic, so no one seed's state is asserted."""
    from iim_experiments.world_figures import expert_end_states

    tiny = (24, 32)
    clearance, tilt = [], []
    for _, env, _ in expert_end_states(
        bag, range(4), side_views=1, top_size=tiny, side_size=tiny, wrist_size=tiny
    ):
        for lo in loop_openings(env.world.vertices, env.world.mesh).values():
            clearance.append(lo["clearance"])
            tilt.append(lo["tilt_deg"])
    assert len(clearance) >= 4, f"the expert stood {len(clearance) // 2} of 4 {bag} bags"
    clearance = np.array(clearance)
    assert np.mean(clearance >= 0.030) >= 0.6 and np.median(clearance) >= 0.030, np.round(clearance, 3)
    assert np.median(tilt) < 60.0, tilt
