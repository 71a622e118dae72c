"""``iim``: the whole loop from observations (stage logic, the baselines as strategies, bundle save / load,
feature errors) with small untrained parts; the trained loop runs in ``test_table1.py``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot_policy_iim.gcn.configuration_iim_gcn import IIMGcnConfig
from lerobot_policy_iim.iim.configuration_iim import IIMConfig
from lerobot_policy_iim.iim.modeling_iim import IIMPolicy, encode_part_config, plan_end_step, save_bundle
from lerobot_policy_iim.keypoint.configuration_iim_keypoint import IIMKeypointConfig
from lerobot_policy_iim.primitive.configuration_iim_primitive import IIMPrimitiveConfig
from lerobot_policy_iim.sam.configuration_iim_sam import IIMSamConfig
from lerobot_policy_iim.vbe.configuration_iim_vbe import IIMVbeConfig

from iim_lerobot.perception.segmentation import segment_bag
from iim_lerobot.planning import grasp_selection as gs
from iim_lerobot.planning.grasp_selection import table_point_to_pixel
from iim_lerobot.task.actions import (
    GOAL,
    KIND,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
    L,
    MacroAction,
    Primitive,
    R,
    encode,
)
from iim_lerobot.task.cameras import SIDE_SIZE, TOP_SIZE, WRIST_SIZE, side_calibrations, top_calibration

torch.set_num_threads(1)


def tiny_parts(with_vbe: str | None = None) -> dict:
    parts = {
        "keypoint": IIMKeypointConfig(input_size=(48, 64), head_channels=16, flow_layers=2, flow_hidden=16),
        "gcn": IIMGcnConfig(hidden_dim=8, num_layers=1),
        "sam": IIMSamConfig(channels=4, num_blocks=1),
        "primitive": IIMPrimitiveConfig(channels=(4, 4, 4, 4), hidden_dim=8),
    }
    if with_vbe:
        parts["vbe"] = IIMVbeConfig(view=with_vbe, channels=(4, 4))
    return {k: encode_part_config(v) for k, v in parts.items()}


def make_policy(baseline: str = "iim", **kw) -> IIMPolicy:
    torch.manual_seed(0)
    vbe = {"vbe_s": "side", "vbe_t": "top"}.get(baseline)
    return IIMPolicy(IIMConfig(baseline=baseline, parts=tiny_parts(vbe), depth_source="fixed", **kw))


def observation(held: bool, seed: int = 0, top: np.ndarray | None = None) -> dict[str, torch.Tensor]:
    """A batch of one with random side / wrist images, a top view and the agent state."""
    g = torch.Generator().manual_seed(seed)
    batch = {f"observation.images.side_{i:02d}": torch.rand(1, 3, *SIDE_SIZE, generator=g) for i in range(15)}
    for w in ("wrist_right", "wrist_left"):
        batch[f"observation.images.{w}"] = torch.rand(1, 3, *WRIST_SIZE, generator=g)
    if top is None:
        top = np.full((*TOP_SIZE, 3), 90, np.uint8)
        top[40:80, 50:110] = (230, 60, 60)  # a red bag on a grey table
    batch["observation.images.top"] = torch.from_numpy(top).permute(2, 0, 1)[None].float() / 255
    state = np.array([0.13, 0.02, 0.45, -0.12, 0.01, 0.44, float(held), float(held)], np.float32)
    batch["observation.state"] = torch.from_numpy(state)[None]
    return batch


def test_side_calibrations_match_the_scene(white_world) -> None:
    cams = side_calibrations()
    for name in ("side_00", "side_07", "side_14"):
        ours, scene = cams[name], white_world.calibration(name)
        np.testing.assert_allclose(ours.K, scene.K, atol=1e-6)
        np.testing.assert_allclose(ours.camera_center, scene.camera_center, atol=1e-6)  # XML precision
        p = np.array([[0.05, -0.03, 0.12]])
        np.testing.assert_allclose(ours.project(p)[0], scene.project(p)[0], atol=1e-3)


def test_hkt_knot_goals_are_the_fixed_offsets_from_the_grippers() -> None:
    pol = make_policy("hkt", hkt_goal_offsets=(0.01, 0.02, -0.1, -0.03, 0.0, -0.08))
    obs = observation(held=True)
    a1 = pol.select_action(obs)[0].numpy()
    a2 = pol.select_action(obs)[0].numpy()
    assert int(a1[KIND]) == Primitive.KNOT1 and int(a2[KIND]) == Primitive.KNOT2
    np.testing.assert_allclose(a1[GOAL], [-0.12 + 0.01, 0.01 + 0.02, 0.44 - 0.1], atol=1e-6)  # left + off
    np.testing.assert_allclose(a2[GOAL], [0.13 - 0.03, 0.02, 0.45 - 0.08], atol=1e-6)  # right + off
    pol.reset()
    assert int(pol.select_action(obs)[0, KIND]) == Primitive.KNOT1  # a new episode starts the knot again


def test_learned_knot_goals_come_from_the_wrist_images() -> None:
    pol = make_policy("iim")
    obs = observation(held=True)
    a1 = pol.select_action(obs)[0].numpy()
    prim = pol.parts["primitive"]
    want = prim.predict_goal(obs["observation.images.wrist_right"], Primitive.KNOT1)[0].numpy()
    np.testing.assert_allclose(a1[GOAL], np.clip(want, WORKSPACE_LOW, WORKSPACE_HIGH), atol=1e-6)
    assert pol.last_decisions[0]["goal_source"] == "iim_primitive"


def test_rp_picks_random_pixels_of_the_bag_mask_in_reach() -> None:
    pol = make_policy("rp")
    calls = iter([0, 1] * 4)  # G says p1, p2, p1, ...: RP replaces φ only

    def progress(keypoints: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.one_hot(torch.tensor([next(calls)]), 3).float()

    pol.parts["gcn"].predict_proba = progress
    top = np.full((*TOP_SIZE, 3), 90, np.uint8)
    top[40:80, 105:155] = (230, 60, 60)  # a red bag across the workspace's right edge (column 135)
    obs = observation(held=False, top=top)
    mask = segment_bag(obs["observation.images.top"][0].numpy())
    reach = gs.reach_mask(top_calibration(TOP_SIZE))
    assert mask[:, 136:].any() and (mask & reach).any()  # the bag reaches past the arms' reach
    calib = top_calibration(TOP_SIZE)
    for _ in range(8):
        a = pol.select_action(obs)[0].numpy()
        assert pol.last_decisions[0]["category"] in ("P1", "P2")
        assert int(a[KIND]) == (Primitive.P2 if pol.last_decisions[0]["category"] == "P2" else Primitive.P1)
        pts = [a[R]] + ([a[L]] if int(a[KIND]) == Primitive.P2 else [])
        for p in pts:
            u, v = table_point_to_pixel(p[None], calib)[0]
            assert mask[int(v), int(u)] and reach[int(v), int(u)], (u, v)
        assert pol.last_decisions[0]["grasps_before"] == pol._memory[0].grasps - 1


@pytest.mark.parametrize("baseline", ["iim", "rp"])
def test_the_loop_picks_through_the_robots_top_camera(tmp_path, baseline: str) -> None:
    """With ``calibration_file`` (a robot's cameras), φ and RP put every grasp on the viewing ray of a bag
    pixel of the file's top camera (here a wrist camera at 0.60 m, whose pixels are 1.8 times smaller on
    the table than C_right's); a file without a top camera is an error naming it."""
    from test_iim_sam import wrist_top_camera

    from iim_lerobot.geometry.camera import save_calibrations

    cam = wrist_top_camera()
    path = tmp_path / "robot_cameras.json"
    save_calibrations(path, {**side_calibrations(), "top": cam})
    pol = make_policy(baseline, calibration_file=str(path))
    pol.parts["gcn"].predict_proba = lambda keypoints: torch.tensor([[1.0, 0.0, 0.0]])  # p1
    obs = observation(held=False)
    mask = segment_bag(obs["observation.images.top"][0].numpy())
    for _ in range(6):
        a = pol.select_action(obs)[0].numpy()
        assert int(a[KIND]) == Primitive.P1
        u, v = cam.project(a[R][None])[0][0]
        assert mask[int(v), int(u)], (u, v)
    save_calibrations(path, side_calibrations())
    pol = make_policy(baseline, calibration_file=str(path))
    pol.parts["gcn"].predict_proba = lambda keypoints: torch.tensor([[1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match=r"robot_cameras.json: no 'top' camera"):
        pol.select_action(obs)


def test_di_ends_at_once_and_the_grasp_budget_forces_the_end() -> None:
    di = make_policy("di")
    di.select_action(observation(held=False))
    assert di.last_decisions[0]["category"] == "END" and di.last_decisions[0]["kind"] == "END"
    pol = make_policy("iim", max_grasps=2)
    kinds = []
    for _ in range(3):
        pol.select_action(observation(held=False))
        kinds.append(pol.last_decisions[0]["kind"])
    assert kinds[2] == "END" and all(k in ("P1", "P2", "END") for k in kinds)
    assert pol.last_decisions[0]["category"] == "END"


def test_an_end_step_that_lifted_nothing_is_followed_by_an_adjusting_pick() -> None:
    from lerobot_policy_iim.iim.modeling_iim import EpisodeMemory

    end = encode(MacroAction(Primitive.END, R=np.array([0.1, 0.0, 0.1]), L=np.array([-0.1, 0.0, 0.1]),
                             n_R=np.array([0.0, 1.0, 0.0]), n_L=np.array([0.0, 1.0, 0.0])))  # fmt: skip
    kinds = {}
    for baseline in ("iim", "di"):
        pol = make_policy(baseline)
        pol._end = lambda views, keypoints, ms: (end.copy(), {"end_reason": "ok", "points": None})
        mem, lying, hanging = EpisodeMemory(), observation(held=False), observation(held=True)
        rows = {k: {n: v[0] for n, v in obs.items()} for k, obs in (("lying", lying), ("hanging", hanging))}
        seq = []
        for obs in ("lying", "lying", "lying", "hanging"):  # the robot skipped the first end step
            vec, info = pol.decide(rows[obs], mem, category=2)  # G says end every time
            seq.append((Primitive(int(round(vec[0]))).name, info.get("note", "")))
        kinds[baseline] = seq
    (k0, _), (k1, why), (k2, _), (k3, _) = kinds["iim"]
    assert (k0, k1, k2, k3) == ("END", "P1", "END", "KNOT1")  # adjusts once, then tries the end again
    assert "lifted nothing" in why
    assert [k for k, _ in kinds["di"]] == ["END", "END", "END", "KNOT1"]  # DI never adjusts


def test_a_pick_the_robot_refused_is_not_chosen_again_from_the_same_view() -> None:
    from lerobot_policy_iim.iim.modeling_iim import EpisodeMemory

    pol, mem = make_policy("iim"), EpisodeMemory()
    top = np.full((*TOP_SIZE, 3), 90, np.uint8)
    top[30:70, 70:130] = (230, 60, 60)  # the bag moved
    lying = {k: v[0] for k, v in observation(held=False).items()}
    moved = {k: v[0] for k, v in observation(held=False, top=top).items()}
    picks = []
    for row in (lying, lying, moved, lying):  # the robot refused the first pick, then ran the second
        _, info = pol.decide(row, mem, category=0)
        r = info["plan"]["choice"].R
        picks.append(((r.row, r.col), info["depth_notes"]))
    (p0, n0), (p1, n1), _, (p3, n3) = picks
    assert np.hypot(p1[0] - p0[0], p1[1] - p0[1]) > gs.BLANK_RADIUS_PX  # away from the refused grasp
    assert any("left out" in n for n in n1) and not any("left out" in n for n in n0 + n3)
    assert p3 == p0  # the world changed in between: nothing is left out any more


def test_bundle_round_trip_reproduces_the_decisions(tmp_path) -> None:
    pol = make_policy("vbe_s")
    path = save_bundle(pol, tmp_path / "bundle")
    assert (path / "policy_preprocessor.json").exists()
    back = IIMPolicy.from_pretrained(path)
    assert set(back.parts) == {"keypoint", "vbe", "sam", "primitive"}
    sd, sd2 = pol.state_dict(), back.state_dict()
    assert sd.keys() == sd2.keys() and all(torch.equal(sd[k], sd2[k]) for k in sd)
    obs = observation(held=False, seed=3)
    np.testing.assert_array_equal(pol.select_action(obs).numpy(), back.select_action(obs).numpy())


def test_each_row_of_table_1_is_its_strategies_and_their_parts() -> None:
    from lerobot_policy_iim.iim import strategies as st
    from lerobot_policy_iim.iim.configuration_iim import BASELINE_PARTS, ROWS, Row
    from lerobot_policy_iim.iim.modeling_iim import EpisodeMemory

    want = {  # (progress, pick, knot goal) of each row of the paper's Table 1
        "iim": (st.GcnProgress, st.SamPick, st.LearnedKnotGoal),
        "di": (st.NoProgress, st.NoPick, st.LearnedKnotGoal),
        "rp": (st.GcnProgress, st.RandomPick, st.LearnedKnotGoal),
        "vbe_s": (st.SideVbeProgress, st.SamPick, st.LearnedKnotGoal),
        "vbe_t": (st.TopVbeProgress, st.SamPick, st.LearnedKnotGoal),
        "hkt": (st.GcnProgress, st.SamPick, st.FixedKnotGoal),
    }
    assert {name: row.strategies for name, row in ROWS.items()} == want
    assert BASELINE_PARTS == {
        "iim": ("keypoint", "gcn", "sam", "primitive"),
        "di": ("keypoint", "primitive"),
        "rp": ("keypoint", "gcn", "primitive"),
        "vbe_s": ("keypoint", "vbe", "sam", "primitive"),
        "vbe_t": ("keypoint", "vbe", "sam", "primitive"),
        "hkt": ("keypoint", "gcn", "sam"),
    }
    assert (st.SideVbeProgress.view, st.TopVbeProgress.view) == ("side", "top")
    for name in ROWS:
        pol = make_policy(name)
        assert tuple(pol.parts) == BASELINE_PARTS[name] == pol.config.needed_parts
        got = (pol.progress_strategy, pol.pick_strategy, pol.knot_strategy)
        assert tuple(type(s) for s in got) == want[name]
    # DI alone never adjusts: no pick after an end step that lifted nothing, no top view read
    assert [name for name, row in ROWS.items() if not row.strategies[0].adjusts] == ["di"]
    assert [name for name, row in ROWS.items() if not row.strategies[1].reads_top_view] == ["di"]
    obs = {k: v[0] for k, v in observation(held=False).items() if k != "observation.images.top"}
    _, info = make_policy("di").decide(obs, EpisodeMemory())
    assert info["kind"] == "END"
    with pytest.raises(KeyError, match="observation.images.top"):
        make_policy("iim").decide(obs, EpisodeMemory())
    with pytest.raises(ValueError, match="never picks"):
        make_policy("di").decide({k: v[0] for k, v in observation(held=False).items()}, EpisodeMemory(), 0)
    with pytest.raises(ValueError, match="never asks for picks"):
        Row(progress="none", pick="sam", knot="learned")
    with pytest.raises(ValueError, match="pick='phi'"):
        Row(progress="gcn", pick="phi", knot="learned")


def test_errors_name_what_is_wrong(monkeypatch) -> None:
    import lerobot_policy_iim.iim.modeling_iim as modeling_iim

    with monkeypatch.context() as m:  # a checkout without releases: a part with no path is an error
        m.setattr(modeling_iim, "shipped_part", lambda part: None)
        with pytest.raises(ValueError, match="--policy.gcn_path"):
            IIMPolicy(IIMConfig(baseline="iim", parts={k: v for k, v in tiny_parts().items() if k != "gcn"}))
    with pytest.raises(ValueError, match="baseline"):
        IIMConfig(baseline="vbe")
    with pytest.raises(ValueError, match="insert_normal='pca'"):
        IIMConfig(insert_normal="pca")
    with pytest.raises(ValueError, match="'sightline' needs the 15 side views"):
        plan_end_step(np.zeros((15, 19, 3)), list(side_calibrations().values()), "sightline")
    with pytest.raises(ValueError, match="view='top'"):
        IIMPolicy(IIMConfig(baseline="vbe_t", parts=tiny_parts("side"), depth_source="fixed"))
    pol = make_policy("iim")
    obs = observation(held=False)
    del obs["observation.images.side_07"]
    with pytest.raises(KeyError, match="observation.images.side_07"):
        pol.select_action(obs)
    obs = observation(held=False)
    obs["observation.images.top"][0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="observation.images.top"):
        pol.select_action(obs)
    with pytest.raises(KeyError, match="observation.state"):
        pol.select_action({k: v for k, v in observation(held=False).items() if k != "observation.state"})
    # the robot's joint state (14) reaching the loop unconverted (a bundle without the step) is not read as
    # agent_pos; the step itself refuses any other width
    obs = observation(held=False)
    obs["observation.state"] = torch.zeros(1, 14)
    with pytest.raises(ValueError, match="iim_robot_state_to_agent_pos"):
        pol.select_action(obs)
    from lerobot_policy_iim.processor_robot_state import RobotStateToAgentPosStep

    with pytest.raises(ValueError, match="has 5 values"):
        RobotStateToAgentPosStep().observation({"observation.state": torch.zeros(1, 5)})


def test_end_step_from_exact_detections_is_the_experts_insertion(white_world) -> None:
    """Ground-truth view-canonical keypoints (as PBPose labels them) in place of f: the loop's end step
    (cross-view relabelling, triangulation with the world-free rig, ring planes, aim points) must aim where
    the expert aims and enter as the paper's end step from the exact keypoints does, and that insert-and-lift
    must hang the bag in the world. The end step is
    checked on every standing bag tried; the lifts are a rate over chaotic rollouts: upright seeds 1, 2, 0
    in order, stopped once one bag has stood and been lifted by the paper's insertion."""
    from iim_lerobot.expert import expert_action
    from iim_lerobot.perception.pbpose import (
        canonical_keypoint_vertices,
        mirror_permutations,
        project_keypoints,
    )
    from iim_lerobot.planning.insertion import end_action_from_skeleton
    from iim_lerobot.task.state import EnvState, encode_state

    w = white_world
    seeds, need, won, outcomes = (1, 2, 0), 1, 0, {}
    pol = make_policy("di")
    for seed in seeds:
        w.reset(seed, pose="upright")
        if not w.standing_pose()[0]:
            outcomes[seed] = "did not stand"
            continue
        pol.config.insert_normal = "tls"
        perms, verts = mirror_permutations(w.mesh.points), w.vertices
        names = [f"side_{i:02d}" for i in range(15)]
        uv, conf, obs = [], [], observation(held=False)
        for n in names:
            cal = w.calibration(n)
            kv, _ = canonical_keypoint_vertices(verts, w.mesh.keypoint_vertex, perms, cal)
            kp = project_keypoints(verts[kv], cal, w.render(n, "depth"))
            uv.append(kp[:, :2])
            conf.append((kp[:, 2] > 1).astype(np.float32))  # the visible ones, as a detector is sure of
            image = torch.from_numpy(w.render(n)).permute(2, 0, 1)[None].float() / 255
            obs[f"observation.images.{n}"] = image
        exact = (torch.from_numpy(np.stack(uv)).float(), torch.from_numpy(np.stack(conf)))
        pol.parts["keypoint"].predict_keypoints = lambda images, exact=exact: exact
        pol.reset()
        a = pol.select_action(obs)[0].numpy()
        # the expert aims at the same deepest points; its insertion direction follows its own path search
        # (it levels a loop up to 66 degrees off, the paper's rule up to 45), so the directions are compared
        # with the paper's end step planned from the exact 3-D keypoints
        state = EnvState(
            0, 0, w.gripper_pos("right"), w.gripper_pos("left"), w.filler_pose(), w.keypoints_3d(), verts
        )
        want = expert_action(encode_state(state))
        plan, _ = end_action_from_skeleton(w.keypoints_3d())
        assert want.kind is Primitive.END and int(a[KIND]) == Primitive.END and plan is not None
        np.testing.assert_allclose(a[R], want.R, atol=5e-3)
        np.testing.assert_allclose(a[L], want.L, atol=5e-3)
        for got, ref in ((a[13:16], plan.n_R), (a[16:19], plan.n_L)):
            assert np.degrees(np.arccos(np.clip(np.dot(got / np.linalg.norm(got), ref), -1, 1))) < 2.0
        res = w.insert_and_lift({"right": (a[R], a[13:16]), "left": (a[L], a[16:19])})
        # --policy.insert_normal=ring_axis: the same aims, each arm entering along the line to the other ring
        pol.config.insert_normal = "ring_axis"
        pol.reset()
        b = pol.select_action(obs)[0].numpy()
        np.testing.assert_allclose(b[R], a[R], atol=1e-9)
        np.testing.assert_allclose(b[16:19], -b[13:16], atol=1e-6)
        assert b[15] == 0.0
        # along the ring centres' line, which runs within a few degrees of the line between the aims
        across = np.array([*(b[L] - b[R])[:2], 0.0])
        assert np.degrees(np.arccos(np.dot(b[13:16], across) / np.linalg.norm(across))) < 3.0
        # --policy.insert_normal=sightline: a T-shirt bag's gusset closes each loop's far side, so no side
        # view sees the table through a ring; the plan says so and falls back to the TLS plan (the sight
        # lines themselves are tested on the flat bag, tests/test_sightline.py)
        pol.config.insert_normal = "sightline"
        pol.reset()
        c = pol.select_action(obs)[0].numpy()
        reason = pol.last_decisions[0]["end_reason"]
        assert int(c[KIND]) == Primitive.END and "TLS plan instead" in reason, reason
        np.testing.assert_allclose(c, a, atol=1e-9)
        outcomes[seed] = {"tls": res}
        won += res["success"]
        if won >= need:
            break
    assert won >= need, outcomes


@pytest.mark.parametrize(("gap_px", "kind"), [(6, Primitive.P1), (20, Primitive.P2)])
def test_p2_grasps_closer_than_two_jaws_fall_back_to_p1(gap_px: int, kind: Primitive) -> None:
    """Two peaks beyond the rule's 5 px blanking but 6 px apart on the handle tops of a standing bag (0.35 m
    up, where a pixel spans 6.875 mm x 0.45 / 0.8: 2.3 cm apart) cannot both be grasped (the env refuses
    p2 points under 3 cm): the rule's p1 fallback on the best one; 20 px (7.7 cm) is p2."""
    sam = make_policy("iim").parts["sam"]
    values = np.zeros((16, *TOP_SIZE))
    values[0, 60, 80], values[3, 60, 80 + gap_px] = 1.0, 0.95
    vec, info = sam.plan_from_values(values, np.ones(TOP_SIZE, bool), True, lambda xy: 0.35)
    assert int(vec[KIND]) == kind
    u, v = table_point_to_pixel(vec[R][None], top_calibration(TOP_SIZE))[0]
    if kind is Primitive.P1:
        assert (int(u), int(v)) == (80, 60) and info["choice"].p2_refused
    else:
        assert np.linalg.norm(vec[L][:2] - vec[R][:2]) > 0.03 and vec[R][0] > vec[L][0]  # right arm right


def test_end_step_skeleton_error_ignores_mirror_labellings() -> None:
    from iim_experiments.end_step import skeleton_error_mm

    from iim_lerobot.task.skeleton import SYMMETRY_PERMUTATIONS

    truth = np.random.default_rng(0).normal(0.0, 0.1, (19, 3))
    swapped = truth[list(SYMMETRY_PERMUTATIONS["both"])]
    assert skeleton_error_mm(swapped, truth) == pytest.approx(0.0, abs=1e-9)
    shifted = swapped + [0.003, 0.004, 0.0]  # 5 mm off, labelled as the other side and layer
    assert skeleton_error_mm(shifted, truth) == pytest.approx(5.0)
    shifted[:10] = np.nan  # an untriangulated keypoint is left out, not counted as 0 or inf
    assert skeleton_error_mm(shifted, truth) == pytest.approx(5.0)
    assert skeleton_error_mm(np.full((19, 3), np.nan), truth) == np.inf


def test_end_step_ring_errors_are_distances_and_angles_under_the_best_pairing() -> None:
    from iim_experiments.end_step import ring_errors, ring_point_error_mm

    from iim_lerobot.task.skeleton import LEFT_RING, RIGHT_RING, SYMMETRY_PERMUTATIONS

    truth = np.random.default_rng(1).normal(0.0, 0.1, (19, 3))
    points = truth[list(SYMMETRY_PERMUTATIONS["both"])].copy()
    points[list(LEFT_RING)] += [0.0, 0.0, 0.012]  # labelled as the mirror, left ring points 12 mm high
    points[list(RIGHT_RING[:3])] += [0.0, 0.02, 0.0]  # and three right ring points 20 mm off
    assert ring_point_error_mm(points, truth) == pytest.approx(12.0)  # median of 6 x 12, 3 x 20, 3 x 0
    points[list(RIGHT_RING)] = (
        np.nan
    )  # a lost ring counts as far, not as absent: the median is then 12 or worse
    assert ring_point_error_mm(points, truth) >= 12.0

    tilt = np.radians(20.0)
    exact = {"left": (np.array([0.0, 0.1, 0.3]), np.array([1.0, 0.0, 0.0])),
             "right": (np.array([0.0, -0.1, 0.3]), np.array([-1.0, 0.0, 0.0]))}  # fmt: skip
    plan = {"left": (exact["right"][0] + [0.0, 0.0, 0.008], 2.0 * exact["right"][1]),  # arms swapped
            "right": (exact["left"][0] + [0.003, 0.004, 0.0], [np.cos(tilt), np.sin(tilt), 0.0])}  # fmt: skip
    mm, deg = ring_errors(plan, exact)
    assert mm == pytest.approx(8.0) and deg == pytest.approx(20.0)


def test_view_errors_are_pixel_distances_under_each_views_best_mirror_labelling() -> None:
    from iim_experiments.end_step import view_errors_px

    from iim_lerobot.task.skeleton import SYMMETRY_PERMUTATIONS

    rng = np.random.default_rng(2)
    exact = np.zeros((2, 19, 3))
    exact[..., :2] = rng.uniform([20, 20], [300, 220], (2, 19, 2))
    xy = exact[:, list(SYMMETRY_PERMUTATIONS["left_right"]), :2] + [3.0, 4.0]  # view-canonical, 5 px off
    exact[1, 0, :2] = [-40.0, 100.0]  # outside the 240x320 image: not counted, whatever f says of it
    xy[1, 6] = [500.0, 500.0]  # the right ring's first slot: keypoint 0 under the left-right mirror
    assert view_errors_px(xy, exact, (240, 320)) == pytest.approx([5.0, 5.0])
