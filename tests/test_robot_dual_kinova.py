"""The ``dual_kinova`` robot plugin: registration, refusals before motion, sim execution, the Kortex
sequencing against a recording fake client, the missing-kortex_api message, and the ``iim_click`` event
handling."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import threading
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from dataclasses import dataclass

import draccus
import numpy as np
import pytest
from draccus.utils import DecodingError
from lerobot.cameras.realsense.configuration_realsense import RealSenseCameraConfig
from lerobot.robots.config import RobotConfig
from lerobot.robots.utils import make_robot_from_config
from lerobot.teleoperators.config import TeleoperatorConfig
from lerobot.teleoperators.utils import make_teleoperator_from_config
from lerobot_robot_dual_kinova import (
    DualKinova,
    DualKinovaConfig,
    IimClickTeleop,
    IimClickTeleopConfig,
    IimExpertTeleop,
    IimExpertTeleopConfig,
)
from lerobot_robot_dual_kinova.config_dual_kinova import (
    VIEW_POSITIONS,
    VIEW_TARGET,
    KortexBackendConfig,
    SimBackendConfig,
)
from lerobot_robot_dual_kinova.dual_kinova import STATE_NAMES
from lerobot_robot_dual_kinova.kortex_backend import (
    KORTEX_INSTALL,
    KortexBackend,
    base_pose_to_tcp,
    tcp_to_base_pose,
)
from lerobot_robot_dual_kinova.planner import PrimitivePlanner
from lerobot_robot_dual_kinova.plans import UnreachableWaypointError
from lerobot_robot_dual_kinova.reach_fallbacks import INSERT_CONE_DEG
from lerobot_robot_dual_kinova.teleop_iim_click import (
    ClickState,
    action_from_state,
    apply_event,
    pixel_to_table,
    run_events,
    window_backend,
)
from lerobot_robot_dual_kinova.teleop_iim_expert import expert_action_for, fallback_actions
from lerobot_robot_dual_kinova.view_search import view_joints

from iim_lerobot.kinematics.ik import DualArmKinematics, IKSolverError
from iim_lerobot.kinematics.safety import SafetyError
from iim_lerobot.task import actions as A
from iim_lerobot.task import cameras as rig

SERIALS = {"wrist_right": "111111111111", "wrist_left": "222222222222"}  # serials: no device lookup
SMALL = dict(
    side_views=3, top_height=48, top_width=64, side_height=48, side_width=64, wrist_height=48, wrist_width=64
)


def _realsense() -> dict[str, RealSenseCameraConfig]:
    """The two wrist D435i configs the kortex backend requires (by serial: no device lookup)."""
    return {k: RealSenseCameraConfig(s, fps=30, width=640, height=480) for k, s in SERIALS.items()}


def _action(kind: A.Primitive, **fields) -> np.ndarray:
    return A.encode(A.MacroAction(kind, **fields))


def _as_dict(vec: np.ndarray) -> dict[str, float]:
    return {k: float(vec[i]) for i, k in enumerate(A.ACTION_NAMES)}


@pytest.fixture(scope="module")
def sim_robot():
    robot = DualKinova(DualKinovaConfig(id="test_sim", backend=SimBackendConfig(seed=3), **SMALL))
    robot.connect()
    yield robot
    if robot.is_connected:
        robot.disconnect()


def _snapshot(robot: DualKinova) -> tuple:
    w = robot.backend.world
    return (
        w.vertices.copy(),
        float(w.data.time),
        robot.backend.env.stage,
        robot.backend.env.grasps,
        {a: q.copy() for a, q in robot.q.items()},
    )


def _assert_unchanged(before: tuple, robot: DualKinova) -> None:
    after = _snapshot(robot)
    assert np.array_equal(before[0], after[0]), "film vertices moved"
    assert before[1:4] == after[1:4], "simulation time / stage / grasps changed"
    assert all(np.array_equal(before[4][a], after[4][a]) for a in before[4]), "joint state changed"


# --------------------------------------------------------------------------------------------- registry
def test_configs_are_registered_and_devices_are_built_by_lerobot() -> None:
    assert RobotConfig.get_choice_class("dual_kinova") is DualKinovaConfig
    assert TeleoperatorConfig.get_choice_class("iim_expert") is IimExpertTeleopConfig
    assert TeleoperatorConfig.get_choice_class("iim_click") is IimClickTeleopConfig
    robot = make_robot_from_config(DualKinovaConfig(**SMALL))
    assert isinstance(robot, DualKinova)
    assert list(robot.observation_features)[:14] == list(STATE_NAMES)
    assert robot.observation_features["side_02"] == (48, 64, 3)
    assert list(robot.action_features) == list(A.ACTION_NAMES)
    assert isinstance(make_teleoperator_from_config(IimExpertTeleopConfig()), IimExpertTeleop)
    assert isinstance(make_teleoperator_from_config(IimClickTeleopConfig()), IimClickTeleop)


def test_stored_view_poses_are_reachable_and_six_are_the_rigs() -> None:
    kin = DualArmKinematics()
    qs = view_joints(kin, np.array(VIEW_POSITIONS), np.array(VIEW_TARGET))
    assert len(qs) == 15
    rig_pos = rig.side_view_positions(15)
    same = [i for i in range(15) if np.linalg.norm(rig_pos[i] - VIEW_POSITIONS[i]) < 1e-3]
    assert same == [0, 1, 11, 12, 13, 14]


# ------------------------------------------------------------------------------------- refusals (sim)
def test_unreachable_grasp_is_refused_before_any_motion(sim_robot: DualKinova) -> None:
    before = _snapshot(sim_robot)
    # the far-left corner at table height: the right arm would need a 35 deg tilt, the grasp limit is 25
    vec = _action(A.Primitive.P1, R=np.array([-0.377, 0.283, 0.02]), place=A.PlaceSide.STAY)
    with pytest.raises(UnreachableWaypointError, match="waypoint '(pre_grasp|grasp)/right' unreachable"):
        sim_robot.send_action(_as_dict(vec))
    _assert_unchanged(before, sim_robot)


def _jammed(robot: DualKinova, monkeypatch: pytest.MonkeyPatch) -> None:
    """placo's QP infeasible for every right-arm TCP solve of the robot's planner
    (``test_kinematics.jam_qp``), no plan cached; undone by ``monkeypatch``."""
    from test_kinematics import jam_qp

    assert robot.planner is not None
    jam_qp(robot.planner.kin, "right", monkeypatch)
    monkeypatch.setattr(robot, "_plan_cache", None)


def test_the_planner_refuses_an_infeasible_qp_naming_the_arm_the_waypoint_and_the_reason(
    sim_robot: DualKinova, monkeypatch: pytest.MonkeyPatch
) -> None:
    planner = sim_robot.planner
    assert planner is not None
    vec = _action(A.Primitive.P1, R=np.array([0.1, 0.0, 0.02]), place=A.PlaceSide.STAY)
    assert sim_robot.refusal(vec) is None  # reachable: what follows is the solver's failure alone
    _jammed(sim_robot, monkeypatch)
    with pytest.raises(UnreachableWaypointError) as e:
        planner.plan(vec, sim_robot.q, sim_robot.gripper)
    err = e.value
    assert err.waypoint == "pre_grasp/right" and err.arm == "right"
    assert "Infeasible QP" in err.reason and isinstance(err.cause, IKSolverError)
    assert err.tried == "tilt 0..25 deg"
    assert "waypoint 'pre_grasp/right' unreachable" in str(err) and "Infeasible QP" in str(err)
    # what the expert teleop asks before choosing: a refusal in words, not placo's RuntimeError
    why = sim_robot.refusal(vec)
    assert why is not None and why.startswith("UnreachableWaypointError: waypoint 'pre_grasp/right'")
    assert "right arm" in why and "Infeasible QP" in why


@pytest.mark.parametrize("mode", ["raise", "skip", "end_episode"])
def test_an_infeasible_qp_is_a_refusal_for_every_on_refusal_and_moves_nothing(
    sim_robot: DualKinova, monkeypatch: pytest.MonkeyPatch, mode: str
) -> None:
    vec = _action(A.Primitive.P1, R=np.array([0.1, 0.0, 0.02]), place=A.PlaceSide.STAY)
    monkeypatch.setattr(sim_robot.config, "on_refusal", mode)
    monkeypatch.setattr(sim_robot.backend, "done", False)  # end_episode ends the module's shared episode
    monkeypatch.setattr(sim_robot.backend, "last_info", dict(sim_robot.backend.last_info))
    _jammed(sim_robot, monkeypatch)
    before, gripper, last_plan = _snapshot(sim_robot), dict(sim_robot.gripper), sim_robot.last_plan
    if mode == "raise":
        with pytest.raises(UnreachableWaypointError, match=r"waypoint 'pre_grasp/right'.*Infeasible QP") as e:
            sim_robot.send_action(_as_dict(vec))
        assert e.value.arm == "right" and "Infeasible QP" in e.value.reason
    else:
        out = sim_robot.send_action(_as_dict(vec))
        assert out["refused"].startswith("UnreachableWaypointError: waypoint 'pre_grasp/right' unreachable")
        assert "Infeasible QP" in out["refused"] and "plan" not in out
        assert [out[k] for k in A.ACTION_NAMES] == pytest.approx(vec.tolist())
        assert sim_robot.episode_over is (mode == "end_episode")
        if mode == "end_episode":
            info = sim_robot.backend.last_info
            assert info["is_success"] is False and info["refused"] == out["refused"]
    _assert_unchanged(before, sim_robot)
    assert sim_robot.last_plan is last_plan and sim_robot.gripper == gripper


def test_unsafe_targets_are_refused_naming_the_limit(sim_robot: DualKinova) -> None:
    before = _snapshot(sim_robot)
    close = _action(
        A.Primitive.P2, R=np.array([0.03, 0.0, 0.02]), L=np.array([-0.03, 0.0, 0.02]), place=A.PlaceSide.STAY
    )
    with pytest.raises(SafetyError, match="minimum TCP distance"):
        sim_robot.send_action(_as_dict(close))
    floor = _action(A.Primitive.P1, R=np.array([0.1, 0.0, 0.001]), place=A.PlaceSide.STAY)
    with pytest.raises(SafetyError, match=r"workspace box: right TCP z=0\.0010.*(waypoint 'grasp')"):
        sim_robot.send_action(_as_dict(floor))
    _assert_unchanged(before, sim_robot)


def test_a_level_insertion_low_over_the_table_is_refused_for_the_gripper_body(sim_robot: DualKinova) -> None:
    """Rings 2 cm up entered level (the paper's end step on a loop lying on the table): every roll of the
    approach puts the 6.5 cm gripper body below the table top, so nothing moves (the simulator's
    insert-and-lift refuses the same path for the same reason)."""
    before = _snapshot(sim_robot)
    low = A.MacroAction(A.Primitive.END, R=np.array([0.1, 0.05, 0.02]), L=np.array([-0.1, 0.05, 0.02]),
                        n_R=np.array([-1.0, 0.0, 0.0]), n_L=np.array([1.0, 0.0, 0.0]))  # fmt: skip
    with pytest.raises(
        SafetyError, match=r"gripper body above the table: right .*(waypoint 'insert_approach')"
    ):
        sim_robot.send_action(_as_dict(A.encode(low)))
    _assert_unchanged(before, sim_robot)


def test_the_knot_and_the_way_home_from_it_use_the_knot_gripper_distance() -> None:
    planner = PrimitivePlanner()
    k = planner.kin
    # the grippers 5 cm apart, as the knot leaves them: inside the usual 8 cm, outside the knot's 3 cm
    q = {
        "right": k.solve("right", k.top_down(0.025, 0.0, 0.30, 0.0), q_init=planner.ready_q["right"]),
        "left": k.solve("left", k.top_down(-0.025, 0.0, 0.30, np.pi), q_init=planner.ready_q["left"]),
    }
    home = planner.plan_home(q)
    assert planner.limits_for(home).min_tcp_distance == pytest.approx(0.03)
    planner.check(home)  # refused with the usual limit at its first sample; allowed leaving the knot
    part = home.moves[0]
    assert part.label == "part" and [m.label for m in home.moves[1:]] == ["ready", "ready"]  # one at a time
    ends = {arm: planner.fk(arm, part.trajectories[arm][-1])[:3, 3] for arm in ("right", "left")}
    assert np.linalg.norm(ends["right"] - ends["left"]) == pytest.approx(0.05 + 2 * 0.05, abs=2e-3)
    with pytest.raises(SafetyError, match=r"minimum TCP distance: .* below the minimum 0\.0800 m"):
        for m in home.moves:
            planner.check_move(m, q, planner.limits)
    p1 = planner.plan(_action(A.Primitive.P1, R=np.array([0.1, 0.0, 0.02])), planner.ready_q)
    assert planner.limits_for(p1) is planner.limits  # every other primitive keeps the usual limit


def test_a_refused_way_home_in_sim_puts_the_arms_at_ready(monkeypatch: pytest.MonkeyPatch) -> None:
    robot = DualKinova(DualKinovaConfig(id="test_home", backend=SimBackendConfig(seed=5), **SMALL))
    robot.connect()
    try:
        bent = {arm: q + 0.2 for arm, q in robot.q.items()}
        robot.q = {arm: q.copy() for arm, q in bent.items()}

        def refuse(*args, **kwargs):
            raise SafetyError("workspace box", "left", 0.96, 0.95, "TCP z above the box (test)")

        monkeypatch.setattr(robot.planner, "check", refuse)
        robot.reset_episode(6)  # logged; the kinematic sim arms go to ready, a new bag is dropped
        for arm in ("right", "left"):
            assert np.allclose(robot.q[arm], robot.planner.ready_q[arm])
        sim = robot.config.backend
        # a real arm raises instead: a person jogs it
        robot.config.backend = KortexBackendConfig(cameras=_realsense())
        robot.q = bent
        with pytest.raises(SafetyError, match="workspace box"):
            robot.reset_episode(7)
        robot.config.backend = sim
    finally:
        robot.disconnect()


def test_planned_speed_above_the_cap_is_refused() -> None:
    cfg = DualKinovaConfig(joint_speed=0.8)
    planner = PrimitivePlanner(limits=cfg.safety_limits(), joint_speed=cfg.joint_speed)
    plan = planner.plan(_action(A.Primitive.P1, R=np.array([0.1, 0.0, 0.02])), planner.ready_q)
    with pytest.raises(SafetyError, match="joint speed limit"):
        planner.check(plan)


# ----------------------------------------------------------------------------------------- sim motion
def test_side_cameras_sit_at_the_fk_pose_of_the_left_wrist(sim_robot: DualKinova) -> None:
    w = sim_robot.backend.world
    for name, q in zip(sim_robot.side_cameras, sim_robot.view_q, strict=True):
        T = sim_robot.planner.fk("left", q, frame="flange")
        cal = w.calibration(name)
        assert np.allclose(cal.camera_center, T[:3, 3], atol=1e-6)
        assert np.allclose(cal.R_world_camera, T[:3, :3], atol=1e-6)  # OpenCV camera frame = flange frame


def test_the_exported_side_calibrations_are_what_the_sim_cameras_see(sim_robot: DualKinova, tmp_path) -> None:
    from lerobot_robot_dual_kinova.side_cameras import main, robot_side_calibrations

    from iim_lerobot.geometry.camera import load_calibrations

    w = sim_robot.backend.world
    cams = sim_robot.side_calibrations()
    assert list(cams) == sim_robot.side_cameras
    for name, cal in cams.items():
        # the world projects its true keypoints through MuJoCo's posed camera; the export must agree
        truth = w.calibration(name)
        np.testing.assert_allclose(cal.K, truth.K, atol=1e-6)
        np.testing.assert_allclose(cal.T_world_camera, truth.T_world_camera, atol=1e-6)
        uv, _ = cal.project(w.keypoints_3d())
        np.testing.assert_allclose(uv, truth.project(w.keypoints_3d())[0], atol=1e-3)
    rig_side = rig.side_calibrations((48, 64), 3)
    moved = [np.linalg.norm(cams[n].camera_center - rig_side[n].camera_center) for n in cams]
    assert max(moved) > 0.05, moved  # why the rig's calibrations are wrong on the robot
    # written without connecting a robot, for --policy.calibration_file
    out = tmp_path / "side_cameras.json"
    argv = ["--out", str(out), "--side-views", "3", "--side-height", "48", "--side-width", "64"]
    assert main([*argv, "--top-height", "48", "--top-width", "64"]) == 0
    loaded = load_calibrations(out, required=[*cams, "top"])
    assert all(loaded[n] == cams[n] for n in cams)
    assert all(robot_side_calibrations(sim_robot.config)[n] == cams[n] for n in cams)
    # the top camera φ and RP map pixels through: the scene's fixed C_right in the sim
    top = sim_robot.top_view()[1]
    np.testing.assert_allclose(loaded["top"].K, top.K, atol=1e-6)
    np.testing.assert_allclose(loaded["top"].T_world_camera, top.T_world_camera, atol=1e-6)


def test_the_real_top_camera_looks_straight_down_from_the_top_view_height() -> None:
    """The kortex top camera: the right wrist camera at the top-view pose, 0.60 m over the table centre,
    looking straight down with a D435i's 42° vertical field: 2 * 0.60 * tan(21°) = 0.46 m of table over the
    image's height, all of it inside the arms' workspace."""
    from lerobot_robot_dual_kinova.side_cameras import robot_top_calibration

    from iim_lerobot.planning.grasp_selection import reach_mask

    cam = robot_top_calibration(DualKinovaConfig(**SMALL), "kortex")
    np.testing.assert_allclose(cam.camera_center, [0.0, 0.0, 0.60], atol=2e-3)
    np.testing.assert_allclose(cam.project(np.zeros((1, 3)))[0][0], [32.0, 24.0], atol=0.3)
    edge = cam.ray_plane_points(np.array([[32.0, 0.0], [32.0, 48.0]]), 0.0)
    np.testing.assert_allclose(np.abs(edge[:, 1]), 0.60 * np.tan(np.radians(21.0)), atol=3e-3)
    assert (cam.height, cam.width) == (48, 64) and reach_mask(cam).all()


def test_expert_p1_in_sim_moves_the_bag_and_returns_the_plan(sim_robot: DualKinova) -> None:
    obs = sim_robot.get_observation()
    assert obs["top"].shape == (48, 64, 3) and obs["side_00"].shape == (48, 64, 3)
    vec, _ = expert_action_for(sim_robot)
    if int(round(vec[A.KIND])) != A.Primitive.P1:  # make it a p1 the arms can execute
        vec = next(v for _, v in [("expert", vec), *fallback_actions(vec)]
                   if int(round(v[A.KIND])) == A.Primitive.P1 and sim_robot.refusal(v) is None)  # fmt: skip
    v0 = sim_robot.backend.world.vertices.copy()
    out = sim_robot.send_action(_as_dict(vec))
    moved = np.linalg.norm(sim_robot.backend.world.vertices - v0, axis=1).max()
    assert moved > 0.02, f"the bag barely moved ({moved:.4f} m)"
    assert out["result"]["primitive"] == "P1"
    labels = [c["label"] for c in out["plan"]]
    expect = ["open", "pre_grasp", "grasp", "close", "lift", "lower", "release", "retreat", "ready"]
    assert [x for x in labels if x != "place"] == expect
    assert all(c["arms"] == ["right"] for c in out["plan"] if c["type"] == "move")
    assert 0.0 <= out["max_tilt_deg"] <= 60.0
    lift = next(c for c in out["plan"] if c["label"] == "lift")
    assert lift["tcp_target"]["right"][2] == pytest.approx(0.55, abs=1e-6)
    assert np.allclose([sim_robot.q["right"]], [sim_robot.planner.ready_q["right"]])


def test_end_fallbacks_search_a_cone_around_the_insertion_before_the_other_side() -> None:
    a = A.MacroAction(A.Primitive.END, R=np.array([0.1, 0.05, 0.12]), L=np.array([-0.1, 0.05, 0.12]),
                      n_R=np.array([-1.0, 0.0, 0.0]), n_L=np.array([0.6, 0.8, 0.0]))  # fmt: skip
    vec = A.encode(a)
    alts = fallback_actions(vec)
    labels = [label for label, _ in alts]
    cone = [(label, w) for label, w in alts if "turned" in label]
    assert len(cone) == 2 * len(INSERT_CONE_DEG)
    other_side = labels.index("insert the right gripper from the other side")
    assert max(labels.index(c) for c, _ in cone) < other_side
    for (label, w), (yaw, tilt) in zip(cone, [o for o in INSERT_CONE_DEG for _ in (0, 1)], strict=True):
        key, other = (A.N_R, A.N_L) if "right" in label else (A.N_L, A.N_R)
        assert np.allclose(w[A.R], vec[A.R]) and np.allclose(w[A.L], vec[A.L])  # same aim points
        assert np.allclose(w[other], vec[other])  # one arm at a time
        n0, n1 = vec[key].astype(float), w[key].astype(float)
        assert np.linalg.norm(n1) == pytest.approx(1.0, abs=1e-5)
        # both originals are level, so the turn is exactly the cone offset: yaw about z, pitch down from level
        assert np.degrees(np.arcsin(-n1[2])) == pytest.approx(tilt, abs=1e-3)
        turn = np.degrees(np.arctan2(n0[0] * n1[1] - n0[1] * n1[0], n0[:2] @ n1[:2]))
        assert turn == pytest.approx(yaw, abs=1e-3)


def test_reach_fallbacks_execute_the_first_accepted_alternative_of_a_refused_insert_and_lift() -> None:
    from lerobot_robot_dual_kinova.reach_fallbacks import reach_alternatives

    from iim_lerobot.expert import end_action
    from iim_lerobot.kinematics.ik import UnreachableError
    from iim_lerobot.kinematics.robot_state import agent_pos_from_robot_state
    from iim_lerobot.sim.state import decode_world_state
    from iim_lerobot.task.state import STAGE_ADJUST, STAGE_KNOT1

    robot = DualKinova(DualKinovaConfig(id="test_reach", **SMALL))
    robot.connect()
    try:
        # A freshly dropped bag whose insert-and-lift, planned by the expert without its standing condition
        # (the DI benchmark's), the robot refuses while a turned alternative passes: the first such drop.
        tried = {}
        for seed in range(16):
            robot.reset_episode(seed=seed, pose="drop")
            act, _ = end_action(
                decode_world_state(robot.environment_state()).vertices, require_standing=False
            )
            if act is None:
                tried[seed] = "no plan"
                continue
            vec = A.encode(act)
            why = robot.refusal(vec)
            tried[seed] = why
            if why and any(robot.refusal(a) is None for _, a in reach_alternatives(vec)):
                break
        else:
            pytest.fail(f"no drop gives a refused end step with an accepted alternative: {tried}")
        snap = robot.backend.world.snapshot()
        before = _snapshot(robot)
        with pytest.raises((SafetyError, UnreachableError)) as refused:  # a limit, or a pose IK cannot reach
            robot.send_action(_as_dict(vec))  # reach_fallbacks is off by default
        assert str(refused.value)[:60] in why  # the error the robot raises is the refusal it reports
        _assert_unchanged(before, robot)
        robot.config.on_refusal = "skip"  # the refusal is returned and the episode goes on, unchanged
        skipped = robot.send_action(_as_dict(vec))
        assert skipped["refused"] == why and "result" not in skipped
        _assert_unchanged(before, robot)
        assert not robot.backend.done and robot.backend.env.stage == STAGE_ADJUST
        robot.config.on_refusal = "raise"

        alts = reach_alternatives(vec)
        accepted = [label for label, alt in alts if robot.refusal(alt) is None]
        assert accepted, "no alternative is accepted: the test state no longer exercises the fallback"
        first = next(i for i, (label, _) in enumerate(alts) if label == accepted[0])
        robot.config.reach_fallbacks = True
        out = robot.send_action(_as_dict(vec))
        assert out["fallback"] == accepted[0] and out["refused_as_sent"] == why
        executed = np.array([out[k] for k in A.ACTION_NAMES])
        assert np.allclose(executed, alts[first][1], atol=1e-6)
        assert np.allclose(executed[A.R], vec[A.R]) and np.allclose(executed[A.L], vec[A.L])  # same aims
        assert not np.allclose(executed, vec, atol=1e-4)
        # the world executed the alternative (whether a dropped bag then hangs is the world's business)
        lifted = bool(out["result"]["insert_and_lift"]["success"])
        if lifted:  # the knot stage is next, and the joint state says where the grippers hold the handles
            assert robot.backend.env.stage == STAGE_KNOT1
            obs = robot.get_observation()
            pos = agent_pos_from_robot_state(np.array([obs[k] for k in STATE_NAMES]))
            for k, arm in enumerate(("right", "left")):
                held_at = robot.backend.world.gripper_pos(arm)
                np.testing.assert_allclose(pos[3 * k : 3 * k + 3], held_at, atol=2e-3)
            assert pos[6:].tolist() == [1.0, 1.0]
        # iim-benchmark end-step --robot replays a stored state: the arms back at ready, the bag back down,
        # the env adjusting again (a knot-stage env would refuse the end step), the same outcome twice
        from iim_experiments.end_step import robot_end_step

        for _ in range(2):
            assert robot_end_step(robot, snap, vec) == (accepted[0], lifted)
        robot.config.on_refusal = "end_episode"  # as iim-benchmark's robot has it
        same = vec.copy()
        same[A.L] = same[A.R]  # both fingers into one point: every alternative keeps the aims
        how, lifted = robot_end_step(robot, snap, same)
        assert how.startswith("refused: ") and not lifted
    finally:
        robot.disconnect()


# ------------------------------------------------------------------------------------------- kortex
class FakeArm:
    """Records every command; reaches joint targets exactly and Cartesian targets through our IK."""

    def __init__(self, arm: str, log: list, kin: DualArmKinematics, q0: np.ndarray):
        self.arm, self.log, self.kin, self.q, self.g = arm, log, kin, np.array(q0, float), 0.0

    def connect(self) -> None:
        self.log.append((self.arm, "connect"))

    def disconnect(self) -> None:
        self.log.append((self.arm, "disconnect"))

    def joint_angles(self) -> np.ndarray:
        return self.q.copy()

    def gripper_position(self) -> float:
        return self.g

    def tool_pose(self) -> np.ndarray:
        return tcp_to_base_pose(self.arm, self.kin.fk(self.arm, self.q))

    def start_joint_move(self, q: np.ndarray, speed: float) -> None:
        self.log.append((self.arm, "joints", np.array(q)))
        self.q = np.array(q, float)

    def start_cartesian_move(self, pose: np.ndarray, speed: float) -> None:
        self.log.append((self.arm, "pose", np.array(pose)))
        self.q = self.kin.solve(self.arm, base_pose_to_tcp(self.arm, pose), q_init=self.q)

    def wait_action(self, timeout: float) -> None:
        self.log.append((self.arm, "wait"))

    def set_gripper(self, position: float, timeout: float) -> None:
        self.log.append((self.arm, "gripper", float(position)))
        self.g = float(position)

    def stop(self) -> None:
        self.log.append((self.arm, "stop"))


class FakeCamera:
    def __init__(self) -> None:
        self.is_connected = False

    def connect(self) -> None:
        self.is_connected = True

    def disconnect(self) -> None:
        self.is_connected = False

    def read(self) -> np.ndarray:
        return np.full((480, 640, 3), 128, np.uint8)


def test_kortex_sequencing_against_a_recording_fake_client() -> None:
    cfg = DualKinovaConfig(id="test_kortex", backend=KortexBackendConfig(cameras=_realsense()), **SMALL)
    robot = DualKinova(cfg)
    kin, log = DualArmKinematics(), []
    start = {
        "right": np.array([0.9, -0.2, -1.7, 0.0, -1.6, -0.6]),
        "left": np.array([-0.9, -0.2, -1.7, 0.0, -1.6, 0.6]),
    }
    robot.backend = KortexBackend(
        cfg,
        client_factory=lambda arm, ip: FakeArm(arm, log, kin, start[arm]),
        camera_factory=lambda configs: {k: FakeCamera() for k in configs},
    )
    robot.cameras = robot.backend.cameras
    robot.connect()  # moves both arms home (open, ready), checked like any plan
    assert all(np.allclose(robot.q[a], robot.planner.ready_q[a]) for a in ("right", "left"))

    del log[:]
    obs = robot.get_observation()  # right arm: top view and back; left arm: the 3 views and back
    assert obs["top"].shape == (48, 64, 3) and obs["side_01"].shape == (48, 64, 3)
    right = [e[1] for e in log if e[0] == "right"]
    left = [e[1] for e in log if e[0] == "left"]
    assert right == ["joints", "wait", "joints", "wait"]
    # a transit is joint-space unless that arc leaves the box; then it is a straight TCP line ("pose")
    assert [x in ("joints", "pose") for x in left[::2]] == [True] * 4 and left[1::2] == ["wait"] * 4
    moves = [e for e in log if e[0] == "left" and e[1] != "wait"]
    for k in range(3):
        if moves[k][1] == "joints":
            d = (moves[k][2] - robot.view_q[k] + np.pi) % (2 * np.pi) - np.pi  # continuous joints: mod 2 pi
            assert np.allclose(d, 0.0, atol=1e-9)
        else:
            tcp = robot.planner.fk("left", robot.view_q[k])[:3, 3]
            assert np.allclose(base_pose_to_tcp("left", moves[k][2])[:3, 3], tcp, atol=1e-6)

    del log[:]
    grasp = np.array([0.1, 0.0, 0.02])
    robot.send_action(_as_dict(_action(A.Primitive.P1, R=grasp, theta_R=0.3, place=A.PlaceSide.RIGHT)))
    assert all(e[0] == "right" for e in log), "p1 must not move the left arm"
    seq = [e[1] if e[1] != "gripper" else f"gripper {e[2]:g}" for e in log if e[1] != "wait"]
    assert seq == [
        "gripper 0",  # open
        "joints",  # pre-grasp
        "pose",  # descend to the grasp
        "gripper 1",  # close
        "pose",  # lift
        "joints",  # to the place point
        "pose",  # lower
        "gripper 0",  # release
        "pose",  # retreat
        "joints",  # ready
    ]
    assert sum(e[1] == "wait" for e in log) == 7  # every arm move waits for its action notification
    poses = [e[2] for e in log if e[1] == "pose"]
    assert np.allclose(base_pose_to_tcp("right", poses[0])[:3, 3], grasp, atol=1e-6)
    assert base_pose_to_tcp("right", poses[1])[2, 3] == pytest.approx(0.55)
    assert np.allclose(base_pose_to_tcp("right", poses[2])[:2, 3], [0.15, 0.0], atol=1e-6)

    del log[:]
    with pytest.raises(UnreachableWaypointError):
        robot.send_action(_as_dict(_action(A.Primitive.P1, R=np.array([-0.377, 0.283, 0.02]))))
    assert log == [], "a refused action sent commands"

    robot.disconnect()
    assert ("right", "stop") in log and ("left", "stop") in log
    assert log.index(("right", "stop")) < log.index(("right", "disconnect"))


def test_on_refusal_choices_per_backend() -> None:
    kortex = KortexBackendConfig(cameras=_realsense())
    assert DualKinovaConfig(backend=kortex, on_refusal="skip").on_refusal == "skip"
    with pytest.raises(ValueError, match="on_refusal=end_episode is for the sim backend"):
        DualKinovaConfig(backend=kortex, on_refusal="end_episode")
    with pytest.raises(ValueError, match=r"robot.on_refusal='ignore' must be one of \('raise', 'skip'"):
        DualKinovaConfig(on_refusal="ignore")


def test_the_backend_is_a_draccus_choice_with_its_own_fields_and_sim_by_default() -> None:
    @dataclass
    class Cli:
        robot: RobotConfig

    def parse(*args: str) -> DualKinovaConfig:
        return draccus.parse(Cli, args=["--robot.type=dual_kinova", *args]).robot

    assert isinstance(parse().backend, SimBackendConfig) and parse().backend.type == "sim"
    sim = parse("--robot.backend.type=sim", "--robot.backend.bag=red", "--robot.backend.seed=4")
    assert (sim.backend.bag, sim.backend.seed, sim.backend.auto_reset, sim.is_sim) == ("red", 4, True, True)
    cam = "type: intelrealsense, width: 640, height: 480, fps: 30, serial_number_or_name"
    cams = "--robot.backend.cameras={" + ", ".join(f"{k}: {{{cam}: '{s}'}}" for k, s in SERIALS.items()) + "}"
    real = parse("--robot.backend.type=kortex", cams, "--robot.backend.left_ip=10.0.0.2")
    assert real.backend.type == "kortex" and not real.is_sim
    assert (real.kortex.left_ip, real.kortex.right_ip) == ("10.0.0.2", "192.168.1.10")
    assert sorted(real.kortex.cameras) == ["wrist_left", "wrist_right"]
    with pytest.raises(ValueError, match="has no sim settings"):
        assert real.sim
    with pytest.raises(DecodingError, match="bag"):  # a sim field is no kortex field
        parse("--robot.backend.type=kortex", cams, "--robot.backend.bag=red")
    with pytest.raises(ValueError, match=r"robot.backend.bag='blue' must be one of"):
        SimBackendConfig(bag="blue")
    with pytest.raises(ValueError, match=r"robot.backend.cameras needs \['wrist_left'\]"):
        KortexBackendConfig(cameras={"wrist_right": _realsense()["wrist_right"]})
    with pytest.raises(TypeError, match="must be a backend config"):
        DualKinovaConfig(backend="sim")


@pytest.mark.skipif(importlib.util.find_spec("kortex_api") is not None, reason="kortex_api is installed")
def test_missing_kortex_api_says_how_to_install() -> None:
    cfg = DualKinovaConfig(backend=KortexBackendConfig(cameras=_realsense()))
    backend = KortexBackend(cfg, camera_factory=lambda c: {})
    with pytest.raises(ImportError) as err:
        backend.connect()
    msg = str(err.value)
    assert "not on PyPI" in msg and "pip install" in msg and "github.com/Kinovarobotics/kortex" in msg
    assert KORTEX_INSTALL in msg


# -------------------------------------------------------------------------------------------- iim_click
def test_click_events_are_a_pure_function() -> None:
    pts = {(10.0, 20.0): np.array([0.2, 0.1, 0.05]), (40.0, 20.0): np.array([-0.1, 0.0, 0.03])}
    s = ClickState()
    for ev in [("click", 10, 20), ("key", "1"), ("key", "x"), ("key", "d")]:
        s = apply_event(s, ev)
    assert s.complete and s.kind is A.Primitive.P1 and s.place is A.PlaceSide.RIGHT
    v = action_from_state(s, lambda uv: pts[uv])
    assert v[A.KIND] == 0 and np.allclose(v[A.R], [0.2, 0.1, 0.05]) and v[A.PLACE] == 1
    assert v[A.THETA_R] == pytest.approx(np.radians(22.5))
    v2, s2 = run_events(
        [("click", 40, 20), ("click", 10, 20), ("key", "2"), ("key", "a")], lambda uv: pts[uv]
    )
    assert (
        v2[A.KIND] == 1
        and np.allclose(v2[A.R], pts[(10.0, 20.0)])
        and np.allclose(v2[A.L], pts[(40.0, 20.0)])
    )
    assert v2[A.PLACE] == -1
    v3, _ = run_events([("click", 40, 20), ("click", 10, 20), ("key", "e")], lambda uv: pts[uv])
    assert (
        v3[A.KIND] == 2 and np.dot(v3[A.N_R][:2], (v3[A.L] - v3[A.R])[:2]) > 0
    )  # the right finger points in
    assert np.allclose(v3[A.N_L], -v3[A.N_R])
    incomplete, s4 = run_events([("click", 1, 1), ("key", "2"), ("key", "s")], lambda uv: np.zeros(3))
    assert incomplete is None and not s4.complete  # p2 needs two clicks
    with pytest.raises(KeyboardInterrupt):
        run_events([("key", "q")], lambda uv: np.zeros(3))


def test_click_without_depth_meets_the_fallback_plane() -> None:
    cal = rig.top_calibration((120, 160))
    p = pixel_to_table((80.0, 60.0), cal, lambda uv: None, fallback_grasp_z=0.02)
    assert np.allclose(p, [0.0, 0.0, 0.02], atol=1e-9)


def test_click_teleop_on_the_sim_robot_centre_pixel_is_the_table_centre(sim_robot: DualKinova) -> None:
    teleop = IimClickTeleop(IimClickTeleopConfig(robot_id="test_sim"))
    teleop.connect()
    h, w = 48, 64
    teleop.queue_events([("click", w / 2, h / 2), ("key", "1"), ("key", "s")])
    act = teleop.get_action()
    teleop.disconnect()
    assert act["kind"] == 0 and act["place"] == 0
    assert abs(act["R_x"]) < 0.01 and abs(act["R_y"]) < 0.01
    surface = sim_robot.surface_point((w / 2, h / 2))
    assert act["R_z"] == pytest.approx(max(surface[2] - 0.01, 0.004), abs=1e-6)


@pytest.fixture()
def virtual_display(monkeypatch: pytest.MonkeyPatch):
    """An Xvfb screen of its own (``.ci/run`` installs xvfb and xdotool)."""
    if shutil.which("Xvfb") is None or shutil.which("xdotool") is None:
        pytest.skip("Xvfb and xdotool are not installed (apt-get install xvfb xdotool; .ci/run does)")
    display = f":{90 + os.getpid() % 100}"
    server = subprocess.Popen(["Xvfb", display, "-screen", "0", "800x600x24", "-nolisten", "tcp"])
    try:
        for _ in range(100):
            if subprocess.run(["xdotool", "getmouselocation"], env={**os.environ, "DISPLAY": display},
                              capture_output=True).returncode == 0:  # fmt: skip
                break
            time.sleep(0.05)
        monkeypatch.setenv("DISPLAY", display)
        yield display
    finally:
        server.terminate()
        server.wait(timeout=10)


def _xdotool_script(display: str, steps: list[list[str]]) -> threading.Thread:
    """Waits for the click window, then runs the xdotool commands in order (a person's clicks and keys)."""

    def run() -> None:
        env = {**os.environ, "DISPLAY": display}
        search = ["xdotool", "search", "--sync", "--onlyvisible", "--name", "iim_click"]
        wid = subprocess.run(search, env=env, capture_output=True, text=True, timeout=60).stdout.split()[0]
        time.sleep(0.3)  # the first frame is drawn
        for step in steps:
            cmd = [a.replace("WID", wid) for a in step]
            subprocess.run(["xdotool", *cmd], env=env, check=True, timeout=20)
            time.sleep(0.15)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_click_window_under_a_virtual_display_turns_clicks_into_the_action(
    sim_robot: DualKinova, virtual_display: str
) -> None:
    assert window_backend() in ("opencv", "tk")
    teleop = IimClickTeleop(IimClickTeleopConfig(robot_id="test_sim", window_scale=4))
    teleop.connect()
    image, cal = sim_robot.top_view()
    h, w = image.shape[:2]

    def expected(x: int, y: int) -> np.ndarray:  # window pixel -> table point, computed here independently
        uv = ((x + 0.5) / 4, (y + 0.5) / 4)
        return pixel_to_table(uv, cal, sim_robot.surface_point, 0.01, 0.02)

    # p1 at the window centre, yaw +22.5 deg, placed right
    cx, cy = 2 * w, 2 * h
    t = _xdotool_script(virtual_display, [
        ["mousemove", "--window", "WID", str(cx), str(cy)], ["click", "1"],
        ["key", "x"], ["key", "1"], ["key", "d"],
    ])  # fmt: skip
    act = teleop.get_action()
    t.join(timeout=30)
    assert act["kind"] == 0 and act["place"] == 1
    assert act["theta_R"] == pytest.approx(np.radians(22.5))
    assert np.allclose([act["R_x"], act["R_y"], act["R_z"]], expected(cx, cy), atol=1e-9)
    assert abs(act["R_x"]) < 0.01 and abs(act["R_y"]) < 0.01  # the top camera looks at the table centre

    # p2: two clicks; the one further right in table x goes to the right arm; placed left
    (x1, y1), (x2, y2) = (w, 2 * h), (3 * w, 2 * h)
    t = _xdotool_script(virtual_display, [
        ["mousemove", "--window", "WID", str(x1), str(y1)], ["click", "1"],
        ["mousemove", "--window", "WID", str(x2), str(y2)], ["click", "1"],
        ["key", "2"], ["key", "a"],
    ])  # fmt: skip
    act = teleop.get_action()
    t.join(timeout=30)
    teleop.disconnect()
    right, left = sorted([expected(x1, y1), expected(x2, y2)], key=lambda p: -p[0])
    assert act["kind"] == 1 and act["place"] == -1
    assert np.allclose([act["R_x"], act["R_y"], act["R_z"]], right, atol=1e-9)
    assert np.allclose([act["L_x"], act["L_y"], act["L_z"]], left, atol=1e-9)
    assert right[0] - left[0] > 0.15  # half the image width apart on a 75 cm wide view
