"""``iim-benchmark grasps``'s pieces: what a grasp holds on a known state, the exact-surface depth and the
judge."""

import numpy as np
import pytest
from iim_experiments.grasps import (
    GRASP_CLASSES,
    exact_depth,
    grasp_class,
    grasps_of,
    handles_in_view,
    judge,
)

from iim_lerobot.sim.bag import build_bag_mesh
from iim_lerobot.sim.variants import resolve_bag
from iim_lerobot.task import actions as A
from iim_lerobot.task.state import EnvState, encode_state


@pytest.fixture(scope="module")
def standing():
    """The white bag's mesh in its rest shape: standing on the table (bottom seal at z = 0), handles up."""
    mesh = build_bag_mesh(resolve_bag("white"))
    return mesh, mesh.points.copy()


def test_a_grasp_is_classed_by_the_film_it_holds(standing):
    mesh, v = standing
    apex = v[mesh.apex["left"]].mean(axis=0)
    assert grasp_class(mesh, v, apex, 0.0) == "handle"
    bottom = v[mesh.bottom[len(mesh.bottom) // 2]]
    assert grasp_class(mesh, v, bottom, 0.0) == "bottom"
    # 5 cm beyond the bag's widest point on the table: no film in the jaws
    far = np.array([v[:, 0].max() + 0.05, 0.0, 0.01])
    assert grasp_class(mesh, v, far, 0.0) == "nothing"
    # the mouth's rim between the handles, halfway across: body film, no handle and no bottom seal
    handles = np.concatenate([mesh.handle_vertices["left"], mesh.handle_vertices["right"]])
    body = np.setdiff1d(np.arange(len(v)), np.concatenate([handles, mesh.bottom]))
    rim = body[np.argmax(v[body, 2] - 10 * np.abs(v[body, 0]))]
    assert grasp_class(mesh, v, v[rim], np.pi / 2) == "body"


def test_exact_depth_reads_the_top_of_the_film(standing):
    mesh, v = standing
    depth = exact_depth(mesh, v)
    apex = v[mesh.apex["right"]].mean(axis=0)
    # the cylinder rule averages the 10 highest surface points within 1 cm: at the sealed top, within a few mm
    assert abs(depth(apex[:2]) - apex[2]) < 0.01
    assert np.isnan(depth(np.array([v[:, 0].max() + 0.2, 0.0])))


def test_the_judge_counts_each_arms_grasp_and_the_distance_from_the_expert(standing):
    mesh, v = standing
    state = EnvState(0, 0, np.zeros(3), np.zeros(3), np.zeros(7), np.zeros((19, 3)), v, {})
    env = np.stack([encode_state(state)] * 2)
    apex_l, apex_r = v[mesh.apex["left"]].mean(axis=0), v[mesh.apex["right"]].mean(axis=0)
    bottom = v[mesh.bottom[len(mesh.bottom) // 2]]
    expert = np.zeros((2, A.ACTION_DIM))
    expert[0, A.KIND], expert[0, A.R] = int(A.Primitive.P1), apex_r
    expert[1, A.KIND], expert[1, A.R], expert[1, A.L] = int(A.Primitive.P2), apex_r, apex_l
    frames = {"action": expert, "observation.environment_state": env, "bag": np.array(["white", "white"])}
    assert len(grasps_of(expert[0])) == 1 and len(grasps_of(expert[1])) == 2

    r = judge(expert, frames)
    assert r["grasps"] == 3 and r["classes"]["handle"]["k"] == 3 and r["median_mm_from_expert"] == 0.0
    assert (r["p2_made"], r["p2_asked"]) == (1, 1)
    single = expert.copy()
    single[1, A.KIND] = int(A.Primitive.P1)  # asked for p2, made p1: its L is not a grasp
    r1 = judge(single, frames)
    assert (r1["p2_made"], r1["p2_asked"], r1["grasps"]) == (0, 1, 2)
    assert set(r["classes"]) == set(GRASP_CLASSES)

    other = expert.copy()
    other[:, A.R] = bottom  # both right-arm grasps on the bottom seal
    r = judge(other, frames)
    assert r["classes"]["bottom"]["k"] == 2 and r["classes"]["handle"]["k"] == 1
    # the standing bag at the table's centre lies wholly in C_right's view: every grasp counts as in view
    assert r["frames_handles_in_view"] == 2 and r["by_view"]["out of view"] == dict.fromkeys(GRASP_CLASSES, 0)
    assert r["by_view"]["in view"]["bottom"] == 2 and r["points_in_view"] == 3

    want = np.linalg.norm(bottom[:2] - apex_r[:2]) * 1000
    assert r["median_mm_from_expert"] == pytest.approx(want, abs=0.1)
    lo, hi = r["classes"]["bottom"]["interval"]
    assert lo < 2 / 3 < hi


def test_a_frame_whose_handle_lies_beyond_the_top_views_edge_counts_out_of_view(standing):
    from iim_lerobot.task.cameras import TOP_FIELD, TOP_HEIGHT

    mesh, v = standing

    def state(verts: np.ndarray) -> np.ndarray:
        zeros = np.zeros(3)
        return encode_state(EnvState(0, 0, zeros, zeros, np.zeros(7), np.zeros((19, 3)), verts, {}))

    # shifted along +x until the right handle's farthest point sits on the view's edge, by the pinhole's
    # geometry alone: a point at height z over table x projects to x * H / (H - z) on the table plane,
    # which the view shows up to half its field; then 2 cm further (out) or 2 cm back (inside)
    right = v[mesh.handle_vertices["right"]]
    lo, hi = -1.0, 1.0
    for _ in range(60):
        d = (lo + hi) / 2
        reach = np.max((right[:, 0] + d) * TOP_HEIGHT / (TOP_HEIGHT - right[:, 2]))
        lo, hi = (d, hi) if reach < TOP_FIELD[0] / 2 else (lo, d)
    out = v + np.array([d + 0.02, 0.0, 0.0])
    inside = v + np.array([d - 0.02, 0.0, 0.0])
    frames = {"action": np.zeros((3, A.ACTION_DIM)), "bag": np.array(["white"] * 3),
              "observation.environment_state": np.stack([state(v), state(out), state(inside)])}  # fmt: skip
    assert handles_in_view(frames).tolist() == [True, False, True]
    # the expert's grasp at the shifted right handle's farthest point: outside the image, not a φ choice
    far = right[np.argmax((right[:, 0] + d) / (TOP_HEIGHT - right[:, 2]))] + np.array([d + 0.02, 0.0, 0.0])
    frames["action"][:, A.KIND], frames["action"][:, A.R] = int(A.Primitive.P1), far
    assert judge(frames["action"], frames)["points_in_view"] == 0
    frames["action"][:, A.R] = far - np.array([0.04, 0.0, 0.0])
    assert judge(frames["action"], frames)["points_in_view"] == 3
