"""The gymnasium envs: the expert solves a seed, random picks do not, the env checker, input errors."""

import gymnasium as gym
import numpy as np
import pytest

import iim_lerobot.envs  # noqa: F401  (registers the envs)
from iim_lerobot.envs.plastic_bag import PlasticBagEnv
from iim_lerobot.expert import expert_action_from_state
from iim_lerobot.sim.state import decode_world_state
from iim_lerobot.sim.variants import resolve_bag
from iim_lerobot.task import actions as A
from iim_lerobot.task.state import decode_state

SMALL = {"side_views": 3, "top_size": (48, 64), "side_size": (48, 64), "wrist_size": (48, 64)}

TINY = {"side_views": 1, "top_size": (24, 32), "side_size": (24, 32), "wrist_size": (24, 32)}


def _run_expert(env, seed: int, max_steps: int = 20):
    obs, info = env.reset(seed=seed)
    for _ in range(max_steps):
        obs, _, terminated, truncated, info = env.step(expert_action_from_state(obs["environment_state"]))
        if terminated or truncated:
            break
    return info


def _expert_successes(bag: str, seeds: tuple[int, ...], need: int) -> dict[int, dict]:
    """The expert's whole-task episodes on ``seeds`` in order, stopped once ``need`` have succeeded or
    ``need`` can no longer be reached: a rate over chaotic rollouts, at the fewest episodes."""
    env = gym.make("iim/PlasticBag-v0", bag=bag, **TINY)
    infos: dict[int, dict] = {}
    try:
        for seed in seeds:
            infos[seed] = _run_expert(env, seed)
            won = sum(i["is_success"] for i in infos.values())
            if won >= need or won + len(seeds) - len(infos) < need:
                break
    finally:
        env.close()
    return infos


def _summary(infos: dict[int, dict]) -> dict:
    keys = ("is_success", "stage", "grasps", "standing_reason", "unstable", "filler_out", "off_table")
    return {s: {k: i.get(k) for k in keys} | {"lift": i.get("insert_and_lift"), "knot": i.get("knot")}
            for s, i in infos.items()}  # fmt: skip


def test_expert_solves_the_full_task():
    """A rate over chaotic rollouts: the expert solves at least 1 of white drops 4, 0, 1 (the first here);
    the slow test below asks for more."""
    infos = _expert_successes("white", (4, 0, 1), need=1)
    assert sum(i["is_success"] for i in infos.values()) >= 1, _summary(infos)


@pytest.mark.slow
def test_expert_solves_most_full_tasks():
    """The expert solves at least 3 of white drops 4, 0, 1, 2 (4, 0 and 1 succeed here, where the
    episodes stop): a margin of one chaotic episode."""
    infos = _expert_successes("white", (4, 0, 1, 2), need=3)
    assert sum(i["is_success"] for i in infos.values()) >= 3, _summary(infos)


def test_the_stretched_black_bag_still_hangs_after_the_knot():
    """The adjusted black bag hangs lowest. At the paper's 0.5 m knot height its lowest film came within
    mm of the table after the knot (the held check failed) while a lifted loop stayed tied wherever the
    finger met it. Hanging on the fingers, it ties with its lowest film 15-24 cm up here. A rate over
    chaotic rollouts: at least 1 of black drops 2000-2002 ties (the first here), and every tied knot
    holds the film over 10 cm up."""
    infos = _expert_successes("black", (2000, 2001, 2002), need=1)
    assert sum(i["is_success"] for i in infos.values()) >= 1, _summary(infos)
    for seed, info in infos.items():
        if info["is_success"]:
            assert info["knot"]["bag_min_z"] > 0.10, (seed, info["knot"])


def assert_same_camera(a, b) -> None:
    np.testing.assert_allclose(a.K, b.K, atol=1e-9)
    np.testing.assert_allclose(a.R_world_camera, b.R_world_camera, atol=1e-4)  # the mocap turns to ~1e-5
    np.testing.assert_allclose(a.camera_center, b.camera_center, atol=1e-4)


def test_the_knot_task_starts_where_the_whole_task_knots():
    """The knot task's in-air stage is the whole task's: the same drop, adjusted by the expert and lifted by
    its insertion (not a bag set upright by hand, whose loops flop outwards and hang otherwise). And each
    loop hangs on its finger: the sealed top rests on the upper side of the level, outward-pointing finger
    where the path crossed the ring (INSERT_DEPTH back from the tip), not where the finger met the loop.
    The right wrist camera sees knot action 1's goal."""
    from iim_lerobot.expert.expert import KNOT_GOAL_CLEARANCE, knot1_clearance, knot2_clearance
    from iim_lerobot.geometry.rotations import quat_matrix as _quat_matrix
    from iim_lerobot.kinematics.frames import KNOT_MIN_TCP_DISTANCE
    from iim_lerobot.kinematics.gripper import FINGER_RADIUS
    from iim_lerobot.sim.bag import layer_triangles
    from iim_lerobot.sim.primitives import KNOT_TOLERANCE, knot_goal_check
    from iim_lerobot.sim.scene import FILM_RADIUS
    from iim_lerobot.task.cameras import knot_wrist_calibrations
    from iim_lerobot.task.primitives import INSERT_DEPTH, KNOT_GRASP_OFFSETS
    from iim_lerobot.task.state import STAGE_KNOT1, STAGE_KNOT2

    tiny = {"side_views": 1, "top_size": (24, 32), "side_size": (24, 32), "wrist_size": (24, 32)}
    knot = PlasticBagEnv(task="knot", bag="white", **tiny)
    full = PlasticBagEnv(task="full", bag="white", **tiny)
    try:
        obs, _ = knot.reset(seed=0)  # knot seed 0 tries drops 0, 1, ... until the expert lifts one
        # the whole task on the same drops: the first that reaches the knot stage is the knot task's start
        failed = {}
        for drop in range(20):
            full_obs, _ = full.reset(seed=drop)
            terminated = False
            while full.stage != STAGE_KNOT1 and not terminated:
                full_obs, _, terminated, _, info = full.step(
                    expert_action_from_state(full_obs["environment_state"])
                )
            if not terminated:
                break
            failed[drop] = info.get("insert_and_lift") or info["stage"]
        else:
            pytest.fail(f"the expert reached the knot stage on none of drops 0-19: {failed}")
        np.testing.assert_allclose(knot.world.vertices, full.world.vertices, atol=1e-9)
        w = knot.world
        for arm, handle in w.hooked.items():
            axis = -_quat_matrix(w.data.mocap_quat[w.mocap[arm]])[:, 2]  # where the finger tip points
            outwards = np.array([1.0 if arm == "right" else -1.0, 0.0, 0.0])  # the knot pose
            assert np.linalg.norm(axis - outwards) < 1e-3, f"{arm} finger points {axis}, not {outwards}"
            rest = w.gripper_pos(arm) - INSERT_DEPTH * axis + [0.0, 0.0, FINGER_RADIUS + FILM_RADIUS]
            top = w.vertices[w.mesh.apex[handle]].mean(axis=0)
            assert np.linalg.norm(top - rest) < 0.01, (arm, top - rest)
        # The right wrist camera, fixed in its gripper's frame, sees knot action 1's goal (the left loop's
        # rear layer) well inside its view, where the primitive must find it; and it is where the
        # world-free knot-stage calibration says (the primitive back-projects through that one).
        goal = expert_action_from_state(obs["environment_state"])[A.GOAL]
        uv, depth = w.calibration("wrist_right").project(goal[None])
        h, wd = w.camera_size("wrist_right")
        assert depth[0] > 0.1 and 0.2 < uv[0, 0] / wd < 0.8 and 0.2 < uv[0, 1] / h < 0.8, (uv, depth)
        rig = knot_wrist_calibrations((h, wd))
        assert_same_camera(w.calibration("wrist_right"), rig["wrist_right"])
        # The expert grasps the rear layer's film, at its point nearest the standard grasp point.
        left = w.hooked["left"]
        rear = w.knot_layer_surface(left, "back")
        assert np.linalg.norm(rear - goal, axis=1).min() < 1e-6  # the action vector is float32
        standard = w.gripper_pos("left") + np.asarray(KNOT_GRASP_OFFSETS[:3])
        allowed = knot1_clearance(rear, w.gripper_pos("left")) >= KNOT_GOAL_CLEARANCE
        nearest_allowed = np.linalg.norm(rear[allowed] - standard, axis=1).min()
        assert np.linalg.norm(goal - standard) <= nearest_allowed + 1e-6
        # The knot's check measures to the layer's film, not to its vertices: the point of the rear layer
        # farthest from its vertices (a cell's diagonal midpoint, about 2 cm from each) is a hit, 4 cm off
        # the film along a triangle's normal is a miss.
        snap = w.snapshot()
        v = w.vertices
        layer = w.knot_layers(left, "back")
        tri = layer_triangles(w.mesh, layer)
        edge_mids = np.concatenate([(v[tri[:, i]] + v[tri[:, (i + 1) % 3]]) / 2 for i in range(3)])
        gap = np.array([np.linalg.norm(v[layer] - m, axis=1).min() for m in edge_mids])
        mid = edge_mids[np.argmax(gap)]
        assert gap.max() > 0.6 * KNOT_TOLERANCE, (
            f"no point of the layer is 15 mm from its vertices: {gap.max()}"
        )
        assert w.knot_action(1, mid)["success"], "a point on the rear layer's film must be a hit"
        w.restore(snap)
        a, b, c = (v[tri[:, i]] for i in range(3))
        normal = np.cross(b - a, c - a)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        offs = np.concatenate([(a + b + c) / 3 + 0.04 * normal, (a + b + c) / 3 - 0.04 * normal])
        clear = np.array([np.linalg.norm(rear - p, axis=1).min() for p in offs])
        off_film = offs[np.argmax(clear)]  # the layer folds: not every side of every triangle is free
        assert clear.max() > KNOT_TOLERANCE, f"no point 4 cm off the layer lies {KNOT_TOLERANCE} m from it"
        assert not w.knot_action(1, off_film)["success"], "a point 4 cm off the rear layer must be a miss"
        w.restore(snap)
        # The same verdicts from the recorded state alone (what iim-benchmark knot-view judges offline):
        # the vertices and ring codes of environment_state, the bag's mesh, no world.
        rec = decode_state(obs["environment_state"])
        for point, hit in ((goal, True), (mid, True), (off_film, False)):
            ok, d_want, d_other = knot_goal_check(w.mesh, rec.vertices, rec.hooked, 1, point)
            assert ok is hit, (point, d_want, d_other)
        ok, d_want, d_other = knot_goal_check(w.mesh, rec.vertices, rec.hooked, 1, off_film)
        assert abs(d_want - clear.max()) < 1e-4  # float32 vertices in the recorded state
        # the front layer of the same handle is not what action 1 wants, however near
        front_left = w.knot_layer_surface(left, "front")
        assert not knot_goal_check(w.mesh, rec.vertices, rec.hooked, 1, front_left[len(front_left) // 2])[0]
        # After the expert's knot action 1 the left gripper has backed off; its wrist camera is where the
        # world-free calibration for knot action 2 says.
        obs, _, terminated, _, info = knot.step(expert_action_from_state(obs["environment_state"]))
        assert not terminated and knot.stage == STAGE_KNOT2, info
        assert_same_camera(w.calibration("wrist_left"), rig["wrist_left"])
        # The state says which ring each finger is in, and the expert's action-2 goal follows it, not the
        # sealed tops' distances (which misread 2 of 366 action-2 states): swapping the two codes moves the
        # goal onto the other handle's front layer.
        state = decode_state(obs["environment_state"])
        assert state.hooked == w.hooked and set(state.hooked.values()) == {"left", "right"}
        for swap in (False, True):
            vec = np.array(obs["environment_state"], copy=True)
            if swap:
                vec[15:17] = vec[15:17][::-1]
            right_ring = w.hooked["left"] if swap else w.hooked["right"]
            goal2 = expert_action_from_state(vec)[A.GOAL]
            front = w.knot_layer_surface(right_ring, "front")
            assert np.linalg.norm(front - goal2, axis=1).min() < 1e-6, (swap, right_ring)
        # Action 2's goal keeps the robot's knot limit from the waiting right gripper (dual_kinova refuses
        # a left approach within 3 cm of it; the film nearest the standard point was often that close), and
        # is the nearest such point of the layer to the standard point.
        right_tcp = w.gripper_pos("right")
        front = w.knot_layer_surface(w.hooked["right"], "front")
        allowed = knot2_clearance(front, right_tcp) >= KNOT_GOAL_CLEARANCE
        assert allowed.any()
        goal2 = expert_action_from_state(obs["environment_state"])[A.GOAL].astype(float)
        assert knot2_clearance(goal2[None], right_tcp)[0] >= KNOT_GOAL_CLEARANCE - 1e-6  # float32 action
        approach_start = goal2 - [0.0, 0.06, 0.0]  # KNOT_APPROACH along +y, computed here independently
        seg = np.linspace(approach_start, goal2, 201)
        assert np.linalg.norm(seg - right_tcp, axis=1).min() >= KNOT_MIN_TCP_DISTANCE
        standard2 = right_tcp + np.asarray(KNOT_GRASP_OFFSETS[3:])
        nearest2 = np.linalg.norm(front[allowed] - standard2, axis=1).min()
        assert np.linalg.norm(goal2 - standard2) <= nearest2 + 1e-6
    finally:
        knot.close()
        full.close()


def test_expert_actions_are_accepted_by_the_env():
    """Every action the expert emits fits the env's stage (the env reports a refusal as
    ``info["invalid_action"]``), and its episodes progress: each grasp is counted, the stage never goes
    back, every episode ends within the step limit, and the knot stages are reached and their actions
    accepted too. Seed 2 takes several grasps, a p2 after p1s among them: the p2 the grasp-separation rule
    can refuse."""
    from iim_lerobot.envs.plastic_bag import MAX_STEPS
    from iim_lerobot.task.state import STAGE_ADJUST, STAGE_KNOT1

    max_steps = MAX_STEPS["full"]
    env = gym.make("iim/PlasticBag-v0", bag="white", **SMALL)
    reached_knot = {}
    try:
        for seed in (0, 2):
            obs, info = env.reset(seed=seed)
            assert info["stage"] == STAGE_ADJUST and info["grasps"] == 0
            stages, terminated, kinds = [STAGE_ADJUST], False, []
            for step in range(max_steps):
                action = expert_action_from_state(obs["environment_state"])
                kind = A.decode(action).kind
                kinds.append(kind.name)
                grasps = info["grasps"]
                film = decode_world_state(obs["environment_state"]).vertices
                obs, _, terminated, truncated, info = env.step(action)
                refusal = info.get("invalid_action")
                assert refusal is None, f"seed {seed} step {step}: the env refused {kind.name}: {refusal}"
                if kind in (A.Primitive.P1, A.Primitive.P2):
                    # what the view showed, against the scene's own top camera on the state the pick saw
                    cal = env.unwrapped.world.calibration("top")
                    uv, _ = cal.project(film)
                    u, v = uv[:, 0], uv[:, 1]
                    seen = (u >= 0) & (u < cal.width) & (v >= 0) & (v < cal.height)
                    assert info["top_view"]["film"] == pytest.approx(seen.mean(), abs=2e-3)
                    mesh = env.unwrapped.world.mesh
                    assert info["top_view"]["handles"] == {side: bool(seen[i].all()) for side, i in
                                                           mesh.handle_vertices.items()}  # fmt: skip
                    assert "bottom" not in info["held"].values(), "the expert closed on the bottom seal"
                assert info["primitive"] == kind.name
                assert info["grasps"] == grasps + (kind in (A.Primitive.P1, A.Primitive.P2)), kinds
                if terminated or truncated:
                    break
                assert info["stage"] >= stages[-1], f"seed {seed}: stage went back after {kinds}"
                stages.append(info["stage"])
            assert terminated, f"seed {seed}: not ended after {max_steps} steps ({kinds})"
            reached_knot[seed] = max(stages) >= STAGE_KNOT1 or info["is_success"]
    finally:
        env.close()
    # the expert leaves the adjusting stage on most drops: neither of two doing so points at a broken expert
    assert any(reached_knot.values()), f"no episode reached the knot stages: {reached_knot}"


def test_random_picks_do_not_reach_standing():
    """Three random picks from a drop rarely leave the bag standing: a rate over chaotic rollouts, at
    least 1 of the episodes on drops 4, 0, 1 never stands (the first here), stopped once one has not."""
    env = gym.make("iim/PlasticBag-v0", bag="white", **SMALL)
    rng = np.random.default_rng(0)
    seeds, need, calm, reached = (4, 0, 1), 1, 0, {}
    try:
        for seed in seeds:
            obs, info = env.reset(seed=seed)
            stood = [info["standing_reason"]] if info["standing"] else []
            for _ in range(3):
                v = decode_state(obs["environment_state"]).vertices
                p = np.clip(v[rng.integers(len(v))], A.WORKSPACE_LOW, A.WORKSPACE_HIGH)
                a = A.encode(
                    A.MacroAction(
                        A.Primitive.P1,
                        R=p,
                        theta_R=float(rng.uniform(-np.pi / 2, np.pi / 2)),
                        place=A.PlaceSide(int(rng.integers(-1, 2))),
                    )
                )
                obs, _, terminated, truncated, info = env.step(a)
                if info["standing"]:
                    stood.append(info["standing_reason"])
                if terminated or truncated:
                    break
            reached[seed] = stood
            calm += not stood
            if calm >= need:
                break
    finally:
        env.close()
    assert calm >= need, f"random picks reached the standing pose: {reached}"


def test_adjust_env_passes_the_gymnasium_checker():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("iim/PlasticBagAdjust-v0", bag="white", **SMALL)
    try:
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()


def test_every_vector_in_the_action_box_decodes():
    """The space is built from the per-field bounds, so a sampled vector is always well formed."""
    space = gym.spaces.Box(A.ACTION_LOW, A.ACTION_HIGH, dtype=np.float32)
    space.seed(0)
    kinds = set()
    for _ in range(2000):
        a = A.decode(space.sample())
        kinds.add(a.kind)
        if a.kind is A.Primitive.END:
            assert abs(np.linalg.norm(a.n_R) - 1) < 1e-9
    assert kinds == set(A.Primitive)
    # the extreme corners round to valid values too
    A.decode(A.ACTION_LOW)
    A.decode(A.ACTION_HIGH)


def test_stage_invalid_primitive_fails_the_episode_and_moves_nothing():
    env = PlasticBagEnv(task="adjust", bag="white", **SMALL)
    try:
        env.reset(seed=1)
        before = env.world.vertices.copy()
        a = A.encode(A.MacroAction(A.Primitive.KNOT1, R=np.zeros(3), goal=np.array([0.0, 0.0, 0.3])))
        _, reward, terminated, _, info = env.step(a)
        assert terminated and reward == 0.0 and not info["is_success"]
        assert "KNOT1" in info["invalid_action"] and "adjusting" in info["invalid_action"]
        np.testing.assert_array_equal(env.world.vertices, before)
    finally:
        env.close()


# ------------------------------------------------------------------------------------------- errors


@pytest.fixture(scope="module")
def small_env():
    env = PlasticBagEnv(task="adjust", bag="white", **SMALL)
    env.reset(seed=0)
    yield env
    env.close()


def test_unknown_variant_is_named():
    with pytest.raises(ValueError, match="purple"):
        resolve_bag("purple")


def test_out_of_range_parameter_is_named():
    with pytest.raises(ValueError, match="width"):
        resolve_bag({"width": 2.0})


def test_unknown_task_is_named():
    with pytest.raises(ValueError, match="dance"):
        PlasticBagEnv(task="dance")


def test_reset_pose_option_sets_the_bag_down_standing_and_names_bad_options(small_env):
    """Bad options are named. Set down, not dropped: an upright reset stands with its handles over 0.2 m
    up, where a drop leaves them below 0.15 m and lying. Both are rates over chaotic rollouts: at least 2
    of upright resets 4, 0, 1 stand and at least 1 of drops 0, 1, 2 lies (the first here),
    each stopped once met."""
    with pytest.raises(ValueError, match="'colour'"):
        small_env.reset(seed=4, options={"colour": "red"})
    with pytest.raises(ValueError, match="'sideways'"):
        small_env.reset(seed=4, options={"pose": "sideways"})

    def rate(pose: str, seeds: tuple[int, ...], need: int, ok) -> None:
        seen = {}
        for seed in seeds:
            small_env.reset(seed=seed, options={"pose": pose})
            w = small_env.world
            seen[seed] = (w.standing_pose(), float(w.keypoints_3d()[:, 2].max()))
            if sum(ok(*o) for o in seen.values()) >= need:
                return
        raise AssertionError(f"{pose}: fewer than {need} of {seeds}: {seen}")

    rate("upright", (4, 0, 1), 2, lambda standing, top: standing[0] and top > 0.2)
    rate("drop", (0, 1, 2), 1, lambda standing, top: not standing[0] and top < 0.15)


def test_wrong_action_length_names_the_length(small_env):
    with pytest.raises(ValueError, match="19"):
        small_env.step(np.zeros(5, dtype=np.float32))


def test_action_point_off_the_table_names_the_field(small_env):
    a = A.encode(A.MacroAction(A.Primitive.P1, R=np.array([2.0, 0.0, 0.05])))
    with pytest.raises(ValueError, match=r"\bR\b"):
        small_env.step(a)


def test_a_bad_ring_code_in_the_state_is_named():
    from iim_lerobot.sim.state import STATE_DIM

    vec = np.zeros(STATE_DIM, np.float32)
    vec[15:17] = (1, 5)
    with pytest.raises(ValueError, match=r"environment_state\[15:17\]: the left finger's ring code 5"):
        decode_state(vec)
