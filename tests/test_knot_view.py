"""``iim-benchmark knot-view``'s pieces: the episode split and the offline judge of knot goals."""

import numpy as np
import pytest
from iim_experiments.knot_view import blind_goals, first_episodes, judge, split_episodes

from iim_lerobot.sim.bag import build_bag_mesh, layer_surface, layer_triangles
from iim_lerobot.sim.primitives import KNOT_TOLERANCE
from iim_lerobot.sim.variants import resolve_bag
from iim_lerobot.task import actions as A
from iim_lerobot.task.state import EnvState, encode_state


def test_split_holds_out_the_last_episodes_of_a_dataset():
    ep = np.repeat(np.arange(10), 2)  # two knot frames per episode
    test = split_episodes(ep, 0.2)
    assert set(ep[test]) == {8, 9} and set(ep[~test]) == set(range(8))
    with pytest.raises(ValueError, match="test-frac"):
        split_episodes(ep, 1.0)
    with pytest.raises(ValueError, match="none to train"):
        split_episodes(np.zeros(3, dtype=int), 0.9)


def test_fewer_training_episodes_keep_the_first_ones_and_the_held_out_set():
    ep = np.repeat(np.arange(10), 2)
    train = ~split_episodes(ep, 0.2)
    few = first_episodes(ep, train, 3)
    assert set(ep[few]) == {0, 1, 2} and few.sum() == 6
    assert not (few & ~train).any()  # no held-out frame is trained on
    assert first_episodes(ep, train, 8).sum() == train.sum()
    with pytest.raises(ValueError, match="train-episodes 9"):
        first_episodes(ep, train, 9)


@pytest.fixture(scope="module")
def knot_frames():
    """Two knot frames of the white bag's mesh in its rest shape: knot action 1 with the left finger in the
    mesh's right ring (so "the left handle" is the mesh's right one), and knot action 2."""
    mesh = build_bag_mesh(resolve_bag("white"))
    hooked = {"right": "left", "left": "right"}
    right, left = np.array([0.2, 0.0, 0.5]), np.array([-0.2, 0.0, 0.5])
    state = EnvState(0, 0, right, left, np.zeros(7), np.zeros((19, 3)), mesh.points.copy(), hooked)
    env = np.stack([encode_state(state)] * 2)
    back = layer_surface(mesh.points, layer_triangles(mesh, mesh.handle_back["right"]))
    front = layer_surface(mesh.points, layer_triangles(mesh, mesh.handle_front["left"]))
    action = np.zeros((2, A.ACTION_DIM), dtype=np.float32)
    action[:, A.KIND] = [int(A.Primitive.KNOT1), int(A.Primitive.KNOT2)]
    action[0, A.GOAL] = back[len(back) // 2]
    action[1, A.GOAL] = front[len(front) // 2]
    frames = {
        "action": action,
        "observation.environment_state": env,
        "observation.state": np.concatenate([right, left, [0.0, 0.0]])[None].repeat(2, 0),
        "bag": np.array(["white", "white"]),
    }
    return frames, {"white": mesh}, mesh


def test_judge_counts_goals_on_the_wanted_layer(knot_frames):
    frames, meshes, mesh = knot_frames
    demo = frames["action"][:, A.GOAL].astype(float)
    r = judge(demo, frames, meshes)
    assert (r["action_1"]["ok"], r["action_1"]["n"], r["action_2"]["ok"]) == (1, 1, 1)
    assert r["action_1"]["median_film_mm"] < 1e-3 and r["action_2"]["median_demo_mm"] == 0.0
    # 10 cm straight up from a point of the layer is past the tolerance whatever the layer's shape nearby
    up = demo + [0.0, 0.0, 0.10]
    r = judge(up, frames, meshes)
    assert r["action_1"]["ok"] == 0 and r["action_2"]["ok"] == 0
    assert r["action_1"]["median_demo_mm"] == pytest.approx(100.0, abs=0.1)
    assert r["action_1"]["median_film_mm"] > KNOT_TOLERANCE * 1000
    # action 1 wants the back layer of the handle the *left* finger holds: the same point judged as the
    # front layer's action (the swapped codes) is the other layer and fails
    swapped = {**frames, "action": frames["action"][::-1].copy()}
    swapped["action"][:, A.GOAL] = frames["action"][:, A.GOAL]
    r = judge(demo, swapped, meshes)
    assert r["action_1"]["ok"] == 0 and r["action_2"]["ok"] == 0


def test_blind_goals_are_the_training_mean_and_hkt_offsets(knot_frames):
    frames, _, _ = knot_frames
    from lerobot_policy_iim.iim.configuration_iim import IIMConfig

    g = blind_goals(frames, np.array([True, True]))
    np.testing.assert_allclose(g["mean goal"], frames["action"][:, A.GOAL], atol=1e-6)  # one frame per action
    off = np.asarray(IIMConfig().hkt_goal_offsets)
    np.testing.assert_allclose(g["HKT"][0], [-0.2, 0.0, 0.5] + off[:3])  # action 1: by the left gripper
    np.testing.assert_allclose(g["HKT"][1], [0.2, 0.0, 0.5] + off[3:])
