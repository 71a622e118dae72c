"""Kinematics of the dual Gen3 cell: the generated URDF against the public numbers (read back with pinocchio,
not with our own code), placo FK against pinocchio FK, IK round trips, refusals of unreachable targets and
the safety checks."""

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from iim_lerobot.kinematics import frames as F
from iim_lerobot.kinematics.ik import DualArmKinematics, IKSolverError, UnreachableError
from iim_lerobot.kinematics.safety import (
    DEFAULT_LIMITS,
    SafetyError,
    SafetyLimits,
    check_joint_targets,
    check_joint_trajectory,
    check_tcp_paths,
    check_tcp_targets,
)
from iim_lerobot.kinematics.urdf import URDF_PATH, generate_urdf

# Kinova Gen3 6-DoF joint origins of kortex_description (xyz m, rpy rad), written out here on purpose so the
# URDF is checked against the published numbers and not against frames.py.
PI, HALF = np.pi, np.pi / 2
KORTEX = {
    2: ((0, 0.005375, -0.12838), (HALF, 0, 0)),
    3: ((0, -0.41, 0), (PI, 0, 0)),
    4: ((0, 0.20843, -0.006375), (HALF, 0, 0)),
    5: ((0, -0.00017505, -0.10593), (-HALF, 0, 0)),
    6: ((0, 0.10593, -0.00017505), (HALF, 0, 0)),
}
J1_Z = 0.15643
FLANGE_Z = -0.061525
TCP = 0.15
LIMITS = {2: 2.24, 3: 2.57, 5: 2.09}
from iim_lerobot.task.primitives import ARMS  # noqa: E402


@pytest.fixture(scope="module")
def model():
    return pin.buildModelFromUrdf(str(URDF_PATH))


@pytest.fixture(scope="module")
def kin():
    return DualArmKinematics()


def _random_q(rng, n):
    lo = np.array([-np.pi, -2.24, -2.57, -np.pi, -2.09, -np.pi])
    return rng.uniform(lo, -lo, size=(n, 6))


def test_committed_urdf_is_the_generated_one():
    assert URDF_PATH.read_text() == generate_urdf(), "regenerate: python -m iim_lerobot.kinematics.urdf"


def test_urdf_joints_offsets_and_bases_read_with_pinocchio(model):
    revolute = [
        model.names[i] for i in range(1, model.njoints) if model.joints[i].shortname() == "JointModelRZ"
    ]
    assert len(revolute) == 12 and model.nq == 12
    # pinocchio orders the two arms' joint chains by link name, whatever the URDF's text order
    assert revolute == [f"{a}_joint_{i}" for a in sorted(ARMS) for i in range(1, 7)]
    for arm in ARMS:
        for i, (xyz, rpy) in KORTEX.items():
            M = model.jointPlacements[model.getJointId(f"{arm}_joint_{i}")]
            np.testing.assert_allclose(M.translation, xyz, atol=1e-9, err_msg=f"{arm} joint {i}")
            np.testing.assert_allclose(
                M.rotation, pin.rpy.rpyToMatrix(*rpy), atol=1e-8, err_msg=f"{arm} joint {i}"
            )
        for i, bound in LIMITS.items():
            jid = model.getJointId(f"{arm}_joint_{i}")
            q = model.idx_qs[jid]
            assert model.lowerPositionLimit[q] == pytest.approx(-bound)
            assert model.upperPositionLimit[q] == pytest.approx(bound)
        # flange and TCP relative to joint 6: 61.525 mm then 0.15 m along the (flipped) flange z
        tcp = model.frames[model.getFrameId(f"{arm}_tcp")]
        flange = model.frames[model.getFrameId(f"{arm}_end_effector_link")]
        assert tcp.parentJoint == flange.parentJoint == model.getJointId(f"{arm}_joint_6")
        np.testing.assert_allclose(flange.placement.translation, (0, 0, FLANGE_Z), atol=1e-9)
        np.testing.assert_allclose(flange.placement.rotation[:, 2], (0, 0, -1), atol=1e-8)
        np.testing.assert_allclose(tcp.placement.translation, (0, 0, FLANGE_Z - TCP), atol=1e-9)
    # joint 1 sits on the base, 0.15643 m up; the two bases are 0.512 m apart along x and face +y
    j1 = {a: model.jointPlacements[model.getJointId(f"{a}_joint_1")] for a in ARMS}
    bases = {a: model.frames[model.getFrameId(f"{a}_base_link")].placement for a in ARMS}
    np.testing.assert_allclose(
        bases["right"].translation - bases["left"].translation, (0.512, 0, 0), atol=1e-9
    )
    for a in ARMS:
        assert abs(bases[a].translation[0]) == pytest.approx(0.256)
        assert bases[a].translation[2] == pytest.approx(0.0)
        np.testing.assert_allclose(bases[a].rotation[:, 0], (0, 1, 0), atol=1e-9)  # base x along world +y
        np.testing.assert_allclose(bases[a].rotation[:, 2], (0, 0, 1), atol=1e-9)
        np.testing.assert_allclose(j1[a].translation, bases[a].translation + (0, 0, J1_Z), atol=1e-9)


def test_placo_fk_matches_pinocchio(model, kin):
    data = model.createData()
    rng = np.random.default_rng(1)
    for q_left, q_right in zip(_random_q(rng, 20), _random_q(rng, 20), strict=True):
        pin.framesForwardKinematics(model, data, np.concatenate([q_left, q_right]))
        for arm, q in (("left", q_left), ("right", q_right)):
            ref = data.oMf[model.getFrameId(f"{arm}_tcp")].homogeneous
            np.testing.assert_allclose(kin.fk(arm, q), ref, atol=1e-6)


def test_fk_ik_fk_round_trip(kin):
    rng = np.random.default_rng(2)
    checked = 0
    for arm in ARMS:
        for q in _random_q(rng, 8):
            T = kin.fk(arm, q)
            q_sol = kin.solve(arm, T)  # from the home start, not from q
            assert np.all(q_sol >= F.JOINT_LOWER - 1e-9) and np.all(q_sol <= F.JOINT_UPPER + 1e-9)
            T_sol = kin.fk(arm, q_sol)
            assert np.linalg.norm(T_sol[:3, 3] - T[:3, 3]) < 1e-3
            cos = (np.trace(T[:3, :3].T @ T_sol[:3, :3]) - 1) / 2
            assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 1.0
            checked += 1
    assert checked == 16


def test_top_down_and_horizontal_poses(kin):
    q = kin.solve_top_down("right", (0.1, 0.05, 0.02), yaw=0.3)
    T = kin.fk("right", q)
    np.testing.assert_allclose(T[:3, 3], (0.1, 0.05, 0.02), atol=1e-3)
    np.testing.assert_allclose(T[:3, 2], (0, 0, -1), atol=0.02)  # tool straight down
    np.testing.assert_allclose(T[:3, 0], (np.cos(0.3), np.sin(0.3), 0), atol=0.02)  # jaws close along yaw
    H = kin.horizontal((0.125, 0.0, 0.5), (-1.0, 0.0, 0.3))
    np.testing.assert_allclose(H[:3, 2], (-1, 0, 0), atol=1e-12)
    np.testing.assert_allclose(H[:3, :3] @ H[:3, :3].T, np.eye(3), atol=1e-12)
    q = kin.solve("right", H)
    np.testing.assert_allclose(kin.fk("right", q)[:3, 3], (0.125, 0.0, 0.5), atol=1e-3)


def test_solve_both_arms(kin):
    targets = {"left": kin.top_down(-0.1, 0.0, 0.05, 0.0), "right": kin.top_down(0.1, 0.0, 0.05, 0.0)}
    q = kin.solve_both(targets)
    for arm in ARMS:
        np.testing.assert_allclose(kin.fk(arm, q[arm])[:3, 3], targets[arm][:3, 3], atol=1e-3)


def test_unreachable_target_is_refused_with_the_arm_and_the_residual(kin):
    with pytest.raises(
        UnreachableError, match=r"right arm cannot reach target position \[2\.0, 0\.0, 0\.3\]"
    ) as e:
        kin.solve("right", kin.top_down(2.0, 0.0, 0.3, 0.0))
    assert isinstance(e.value, ValueError)
    assert e.value.arm == "right" and e.value.pos_err > 0.9
    assert " m and " in str(e.value) and " deg off" in str(e.value)
    with pytest.raises(UnreachableError, match="left arm"):
        kin.solve("left", kin.top_down(-2.0, 0.0, 0.3, 0.0), position_only=True)
    with pytest.raises(UnreachableError, match="left arm"):
        kin.solve_both({"left": kin.top_down(-2.0, 0, 0.3, 0), "right": kin.top_down(0.1, 0, 0.05, 0)})


def jam_qp(kin: DualArmKinematics, arm: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Make placo's QP infeasible for every full-pose TCP solve of ``arm``: its solver gets a hard joint task
    that holds joint 2 half a radian beyond its upper limit, against the hard joint-limit constraint. The
    solver is swapped in ``kin``'s cache through ``monkeypatch``, so the model is whole again afterwards."""
    key = ((arm,), False, "tcp")
    old = kin._solvers.pop(key, None)
    solver, tasks = kin._solver((arm,), False, "tcp")  # a fresh solver, built as the IK builds it
    if old is not None:
        kin._solvers[key] = old
    task = solver.add_joints_task()
    task.set_joints({f"{arm}_joint_2": float(F.JOINT_UPPER[1]) + 0.5})
    task.configure(f"{arm}_jam", "hard", 1.0)
    monkeypatch.setitem(kin._solvers, key, (solver, tasks))


def test_a_masked_arm_outside_its_limits_leaves_the_qp_feasible(kin):
    """placo holds a masked arm's joints inside the hard joint limits too: an arm left 1e-6 rad outside them
    made every QP of the other arm infeasible. The IK clips the masked arm first."""
    T = kin.fk("right", F.HOME_Q)
    q = F.HOME_Q.copy()
    q[1] = F.JOINT_UPPER[1] + 1e-6
    kin.fk("left", q)
    np.testing.assert_allclose(kin.fk("right", kin.solve("right", T))[:3, 3], T[:3, 3], atol=1e-3)


def test_an_infeasible_qp_is_refused_naming_the_arm_and_placos_reason(kin, monkeypatch):
    T = kin.top_down(0.1, 0.0, 0.05, 0.0)
    jam_qp(kin, "right", monkeypatch)
    with pytest.raises(
        IKSolverError, match=r"right arm cannot reach target position \[0\.1, 0\.0, 0\.05\]"
    ) as e:
        kin.solve("right", T)
    assert isinstance(e.value, UnreachableError) and isinstance(e.value, ValueError)
    assert e.value.arm == "right" and "Infeasible QP" in e.value.reason
    assert "IK solver failed from all 8 starts" in str(e.value) and "Infeasible QP" in str(e.value)
    np.testing.assert_array_equal(e.value.target, T)
    assert np.all(np.isfinite(e.value.q_best)) and np.all(np.isfinite(kin.robot.state.q))
    assert kin.reachable("right", T) is None
    # the other arm, and the same arm after the jam, still solve
    assert kin.reachable("left", kin.top_down(-0.1, 0.0, 0.05, 0.0)) is not None
    monkeypatch.undo()
    assert kin.reachable("right", T) is not None


def test_programming_errors_in_the_ik_are_not_refusals(kin, monkeypatch):
    T = kin.top_down(0.1, 0.0, 0.05, 0.0)

    def broken(*args, **kwargs):
        raise TypeError("a bug, not an unreachable pose")

    monkeypatch.setattr(kin, "_set_targets", broken)
    with pytest.raises(TypeError, match="a bug"):
        kin.solve("right", T)
    monkeypatch.undo()
    with pytest.raises(ValueError, match=r"right q_init must be 6 finite joint angles, got \[nan"):
        kin.solve("right", T, q_init=np.full(6, np.nan))


def test_trajectory_respects_the_speed_bound():
    from iim_lerobot.kinematics.ik import joint_trajectory

    q0, q1 = F.HOME_Q, F.HOME_Q + np.array([0.5, -0.3, 0.2, 1.0, 0.1, -2.0])
    dt = 0.02
    w = joint_trajectory("left", q0, q1, max_joint_speed=0.4, dt=dt)
    np.testing.assert_allclose(w[0], q0)
    np.testing.assert_allclose(w[-1], q1)
    assert np.max(np.abs(np.diff(w, axis=0))) / dt <= 0.4 + 1e-9
    assert (len(w) - 1) * dt == pytest.approx(2.0 / 0.4, abs=dt)  # joint 6 (2 rad) sets the duration
    check_joint_trajectory("left", w, dt)
    with pytest.raises(SafetyError, match="joint speed limit"):
        check_joint_trajectory("left", w[::10], dt)
    with pytest.raises(SafetyError, match="joint position limit: left joint_2"):
        joint_trajectory("left", q0, np.array([0, 2.5, 0, 0, 0, 0]))


def test_safety_refuses_joint_beyond_limit():
    with pytest.raises(SafetyError) as e:
        check_joint_targets({"right": [0.0, 2.3, 0.0, 0.0, 0.0, 0.0]})
    msg = str(e.value)
    assert msg.startswith("joint position limit: right joint_2")
    assert "2.3000 rad" in msg and "upper bound 2.2400 rad" in msg
    assert (e.value.limit, e.value.arm, e.value.value, e.value.bound) == (
        "joint position limit",
        "right",
        2.3,
        2.24,
    )
    check_joint_targets({"left": F.HOME_Q, "right": F.HOME_Q})  # in limits: no error
    with pytest.raises(SafetyError, match="joint speed limit: left joint_1 move needs 1.000 rad/s"):
        check_joint_targets(
            {"left": F.HOME_Q + [1.0, 0, 0, 0, 0, 0]}, current={"left": F.HOME_Q}, duration=1.0
        )
    with pytest.raises(ValueError, match="unknown arm"):
        check_joint_targets({"middle": F.HOME_Q})


def test_safety_refuses_tcp_outside_the_box_and_too_close():
    with pytest.raises(
        SafetyError, match=r"workspace box: left TCP z=-0\.0500 m .* below the box bound 0\.0100"
    ):
        check_tcp_targets({"left": (0.0, 0.0, -0.05)})
    limits = SafetyLimits(workspace_high=np.array([0.3, 0.75, 0.95]))
    with pytest.raises(
        SafetyError, match=r"workspace box: right TCP x=0\.4000 m .* above the box bound 0\.3000"
    ):
        check_tcp_targets({"right": np.array([0.4, 0.0, 0.2])}, limits)
    T = DualArmKinematics.top_down(0.03, 0.0, 0.2, 0.0)
    with pytest.raises(
        SafetyError, match=r"minimum TCP distance: .* 0\.0600 m apart, below the minimum 0\.0800 m"
    ):
        check_tcp_targets({"left": (-0.03, 0.0, 0.2), "right": T})
    check_tcp_targets({"left": (-0.1, 0.0, 0.2), "right": (0.1, 0.0, 0.2)})  # 0.2 m apart: fine
    # the knot's own inter-gripper limit: one gripper closes on the handle the other holds
    knot = DEFAULT_LIMITS.for_knot()
    assert knot.min_tcp_distance == pytest.approx(0.03) and DEFAULT_LIMITS.min_tcp_distance == 0.08
    check_tcp_targets({"left": (-0.03, 0.0, 0.2), "right": T}, knot)  # 6 cm: fine in the knot
    with pytest.raises(SafetyError, match=r"0\.0200 m apart, below the minimum 0\.0300 m"):
        check_tcp_targets({"left": (0.01, 0.0, 0.2), "right": T}, knot)
    paths = {
        "left": np.linspace((-0.3, 0, 0.2), (-0.01, 0, 0.2), 5),
        "right": np.linspace((0.3, 0, 0.2), (0.3, 0, 0.2), 5),
    }
    check_tcp_paths(paths)
    paths["right"] = np.linspace((0.3, 0, 0.2), (0.05, 0, 0.2), 5)
    with pytest.raises(SafetyError, match=r"minimum TCP distance: .*\(path sample 4\)"):
        check_tcp_paths(paths)


def test_reachability_map_and_png(tmp_path: Path, capsys):
    from iim_experiments import reachability

    assert reachability.main(["--out", str(tmp_path / "r.png"), "--step", "0.25"]) == 0
    out = capsys.readouterr().out
    assert "every yaw" in out and "side views" in out
    png = tmp_path / "r.png"
    assert png.exists() and 0 < png.stat().st_size < 150_000


# ------------------------------------------------------------------------------- the gripper and the table
def test_gripper_lowest_z_against_its_closed_form():
    """The finger tip, the finger and the gripper body behind it, at a TCP 5 cm above the table."""
    from iim_lerobot.kinematics.gripper import FINGER_LENGTH, FINGER_RADIUS, gripper_lowest_z
    from iim_lerobot.kinematics.urdf import GRIPPER_BOX_SIZE

    tcp = np.array([0.0, 0.0, 0.05])
    half_thin = min(GRIPPER_BOX_SIZE[:2]) / 2
    assert np.isclose(gripper_lowest_z(tcp, [1.0, 0.0, 0.0]), 0.05 - half_thin)  # level: the body's side
    assert np.isclose(gripper_lowest_z(tcp, [0.0, 0.0, -1.0]), 0.05 - FINGER_RADIUS)  # straight down: the tip
    a = np.radians(30.0)  # 30 degrees down: the body starts FINGER_LENGTH behind the tip, raised by sin(a)
    body = 0.05 + FINGER_LENGTH * np.sin(a) - half_thin * np.cos(a)
    assert np.isclose(gripper_lowest_z(tcp, [np.cos(a), 0.0, -np.sin(a)]), min(body, 0.05 - FINGER_RADIUS))
    assert np.isclose(gripper_lowest_z(tcp, [0.0, 2.0, 0.0]), 0.05 - half_thin)  # any length of direction


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_body_lowest_z_is_the_lowest_corner_of_the_urdf_box_behind_the_finger():
    """Against the corners of the URDF's gripper box cut to the body's span, for random poses; and the
    best roll of ``body_lowest_z`` is the body term of the simulator's ``gripper_lowest_z``."""
    from iim_lerobot.kinematics.gripper import GRIPPER_BODY_SPAN, body_lowest_z, gripper_lowest_z
    from iim_lerobot.kinematics.urdf import GRIPPER_BOX_SIZE

    hx, hy = GRIPPER_BOX_SIZE[0] / 2, GRIPPER_BOX_SIZE[1] / 2
    corners = np.array(
        [(sx * hx, sy * hy, -s) for sx in (-1, 1) for sy in (-1, 1) for s in GRIPPER_BODY_SPAN]
    )
    rng = np.random.default_rng(0)
    for _ in range(50):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = _random_rotation(rng), rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.3])
        assert body_lowest_z(T) == pytest.approx(float((corners @ T[:3, :3].T + T[:3, 3])[:, 2].min()))
    # level, 6 cm up: thin side down 3.25 cm under the TCP, turned 90 degrees the wide side 4.75 cm
    level = np.eye(4)
    level[:3, :3] = np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # tool z along +x
    level[2, 3] = 0.06
    assert body_lowest_z(level) == pytest.approx(0.06 - hy)
    level[:3, :3] = np.column_stack([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
    assert body_lowest_z(level) == pytest.approx(0.06 - hx)
    # 20 degrees down, every roll: the best roll (the body highest) is the simulator's body term
    from iim_lerobot.kinematics.gripper import FINGER_LENGTH, FINGER_RADIUS

    a = np.radians(20.0)
    d = np.array([np.cos(a), 0.0, -np.sin(a)])
    x0 = np.cross([0.0, 0.0, 1.0], d)
    x0 /= np.linalg.norm(x0)
    rolls = []
    for roll in np.radians(np.arange(0.0, 360.0, 5.0)):
        x = np.cos(roll) * x0 + np.sin(roll) * np.cross(d, x0)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = np.column_stack([x, np.cross(d, x), d]), (0.0, 0.0, 0.06)
        rolls.append(body_lowest_z(T))
    best = max(rolls)
    assert best == pytest.approx(0.06 + FINGER_LENGTH * np.sin(a) - hy * np.cos(a))
    # the worst roll turns a corner down: the box's diagonal half-width
    assert min(rolls) == pytest.approx(
        0.06 + FINGER_LENGTH * np.sin(a) - np.hypot(hx, hy) * np.cos(a), abs=2e-4
    )
    assert gripper_lowest_z(np.array([0.0, 0.0, 0.06]), d) == pytest.approx(min(best, 0.06 - FINGER_RADIUS))


def test_safety_refuses_a_gripper_body_in_the_table():
    """A level finger 3 cm up puts the body 2.5 mm under the table top; 4 cm up it clears it. A top-down
    grasp at the workspace floor keeps the body 9 cm up (only the finger reaches down)."""
    level = np.eye(4)
    level[:3, :3] = np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    level[:3, 3] = (0.1, 0.0, 0.03)
    with pytest.raises(
        SafetyError, match=r"gripper body above the table: right gripper body reaches z=-0\.0025"
    ):
        check_tcp_targets({"right": level})
    check_tcp_targets({"right": (0.1, 0.0, 0.03)})  # a bare position has no orientation to check
    level[2, 3] = 0.04
    check_tcp_targets({"right": level})
    check_tcp_targets({"right": DualArmKinematics.top_down(0.1, 0.0, 0.01, 0.0)})
    descent = np.repeat(level[None], 5, axis=0)
    descent[:, 2, 3] = np.linspace(0.10, 0.02, 5)  # 10, 8, 6, 4, 2 cm
    with pytest.raises(SafetyError, match=r"gripper body above the table: .* \(path sample 4\)"):
        check_tcp_paths({"right": descent})
    check_tcp_paths({"right": descent[:4]})
    level[0, 0] = np.nan  # a broken rotation is refused, not passed by a NaN comparison
    with pytest.raises(SafetyError, match="finite TCP targets: right TCP pose"):
        check_tcp_targets({"right": level})
