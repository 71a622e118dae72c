"""``iim_sam``: spatial action maps φ (targets, loss, a brief training, planning, save / load, lerobot-train,
feature errors)."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION
from lerobot_policy_iim.sam.configuration_iim_sam import TOP_IMAGE_KEY, IIMSamConfig
from lerobot_policy_iim.sam.modeling_iim_sam import IIMSamPolicy, grasp_targets

from iim_lerobot.planning import grasp_selection as gs
from iim_lerobot.task.actions import ACTION_DIM, ACTION_NAMES, PlaceSide, Primitive, decode
from iim_lerobot.task.cameras import TOP_SIZE, top_calibration

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]
SMALL = (48, 64)
TABLE = np.array([0.62, 0.55, 0.46])
HANDLE = (0.2, 0.3, 0.8)


def sam_config(size=SMALL, **kw) -> IIMSamConfig:
    return IIMSamConfig(
        input_features={TOP_IMAGE_KEY: PolicyFeature(type=FeatureType.VISUAL, shape=(3, *size))},
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        image_size=size,
        device="cpu",
        **kw,
    )


# --------------------------------------------------------------------------------- synthetic demos
def synthetic_frame(rng: np.random.Generator, size=SMALL, handles: int = 1):
    """A top view: table, a whitish elliptic bag, and ``handles`` short blue strips on it. The expert
    grasps a strip's centre with the jaws closing across it; the yaw bin is random (0..7)."""
    h, w = size
    img = np.clip(TABLE + rng.normal(0, 0.01, (h, w, 3)), 0, 1).astype(np.float32)
    bag = np.zeros((h, w), np.uint8)
    centre = (int(w / 2 + rng.uniform(-3, 3)), int(h / 2 + rng.uniform(-3, 3)))
    axes = (int(rng.uniform(0.28, 0.36) * w), int(rng.uniform(0.3, 0.4) * h))
    cv2.ellipse(bag, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    img[bag > 0] = np.clip((0.92, 0.92, 0.94) + rng.normal(0, 0.02, (int(bag.sum()), 3)), 0, 1)
    ys, xs = np.nonzero(cv2.erode(bag, np.ones((9, 9), np.uint8)))
    grasps: list[tuple[np.ndarray, float]] = []
    while len(grasps) < handles:
        i = rng.integers(len(xs))
        c = np.array([xs[i] + 0.5, ys[i] + 0.5])
        if any(np.hypot(*(c - g[0])) < 14 for g in grasps):
            continue
        k = int(rng.integers(8))
        a = gs.rotation_angles()[k]
        across = np.array([math.sin(a), math.cos(a)])  # image direction perpendicular to yaw a
        p0, p1 = np.round(c - 5 * across - 0.5).astype(int), np.round(c + 5 * across - 0.5).astype(int)
        cv2.line(img, (int(p0[0]), int(p0[1])), (int(p1[0]), int(p1[1])), HANDLE, 2)
        grasps.append((c, gs.bin_to_theta(k)))
    return img, grasps


def demo_action(grasps, size=SMALL, height: float = 0.05) -> np.ndarray:
    """The shared action vector of a demonstration: pixels -> 3-D points at ``height`` on their rays."""
    cal = top_calibration(size)
    a = np.zeros(ACTION_DIM, np.float32)
    a[0] = Primitive.P1 if len(grasps) == 1 else Primitive.P2
    a[1:4], a[4] = gs.pixel_to_table_point(grasps[0][0], height, cal), grasps[0][1]
    if len(grasps) > 1:
        a[5:8], a[8] = gs.pixel_to_table_point(grasps[1][0], height, cal), grasps[1][1]
    return a


def synthetic_demos(n: int, seed: int, size=SMALL):
    rng = np.random.default_rng(seed)
    imgs, acts, grasps = [], [], []
    for _ in range(n):
        img, g = synthetic_frame(rng, size)
        imgs.append(img.transpose(2, 0, 1))
        acts.append(demo_action(g, size))
        grasps.append(g)
    return torch.from_numpy(np.stack(imgs)), torch.from_numpy(np.stack(acts)), grasps


# --------------------------------------------------------------------------------------- targets
def test_grasp_targets_project_the_demonstrated_points() -> None:
    cal = top_calibration(TOP_SIZE)
    h, w = TOP_SIZE
    act = np.zeros((3, ACTION_DIM), np.float32)
    act[0, 0], act[0, 1:4], act[0, 4] = Primitive.P1, gs.pixel_to_table_point((30.5, 20.5), 0.1, cal), 0.4
    act[1, 0] = Primitive.P2
    act[1, 1:4], act[1, 4] = gs.pixel_to_table_point((100.5, 60.5), 0.02, cal), -math.pi / 2
    act[1, 5:8], act[1, 8] = gs.pixel_to_table_point((10.5, 110.5), 0.0, cal), 0.0
    act[2, 0] = Primitive.KNOT1
    idx, valid = grasp_targets(torch.from_numpy(act), cal, 16)
    assert valid.tolist() == [[True, False], [True, True], [False, False]]
    k = gs.theta_to_bins(0.4)[0]  # 0.4 rad -> bin 1 (22.5°) and its twin 9
    assert idx[0, 0].tolist() == [(k * h + 20) * w + 30, ((k + 8) * h + 20) * w + 30]
    assert idx[1, 0].tolist() == [(4 * h + 60) * w + 100, (12 * h + 60) * w + 100]
    assert idx[1, 1].tolist() == [(0 * h + 110) * w + 10, (8 * h + 110) * w + 10]


def test_initial_loss_is_uniform_over_all_maps_and_pixels() -> None:
    # the head starts at zero: P = 1 / (16 H W), and the two equivalent maps give log 2 back
    policy = IIMSamPolicy(sam_config())
    x, a, _ = synthetic_demos(3, 0)
    loss, info = policy.forward({TOP_IMAGE_KEY: x, ACTION: a})
    assert loss.item() == pytest.approx(math.log(16 * SMALL[0] * SMALL[1]) - math.log(2), rel=1e-5)
    assert info["grasp_frames"] == 3
    a_knot = a.clone()
    a_knot[:, 0] = float(Primitive.KNOT2)
    loss, info = policy.forward({TOP_IMAGE_KEY: x, ACTION: a_knot})
    loss.backward()  # no grasp frame: zero loss that still back-propagates
    assert loss.item() == 0.0 and info["grasp_frames"] == 0


# ------------------------------------------------------------------------------------ brief training
def test_brief_training_picks_near_the_demonstrated_pixel() -> None:
    torch.manual_seed(0)
    x, a, _ = synthetic_demos(48, 0)
    xt, _, gt = synthetic_demos(30, 1)
    policy = IIMSamPolicy(sam_config(channels=8, num_blocks=2))
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    for _ in range(40):
        i = torch.from_numpy(rng.choice(len(x), 8, replace=False))
        loss, _ = policy.forward({TOP_IMAGE_KEY: x[i], ACTION: a[i]})
        opt.zero_grad()
        loss.backward()
        opt.step()
    values, masks = policy.predict_heatmaps(xt)
    hits, random_hits, angle_ok = [], [], []
    for v, m, g in zip(values.numpy(), masks.numpy(), gt, strict=True):
        choice = gs.select_grasps(v, want_p2=False)
        (u, vv), theta = g[0]
        hits.append(math.hypot(choice.R.uv[0] - u, choice.R.uv[1] - vv) <= 3.0)
        angle_ok.append(abs((choice.R.theta - theta + math.pi / 2) % math.pi - math.pi / 2) < 0.2)
        rows, cols = np.nonzero(m)  # RP baseline: a uniformly random pixel of the bag mask
        random_hits.append(np.mean(np.hypot(cols + 0.5 - u, rows + 0.5 - vv) <= 3.0))
    hit, rand = float(np.mean(hits)), float(np.mean(random_hits))
    assert hit >= 0.8 and hit >= 5 * rand, (hit, rand)
    assert np.mean(angle_ok) >= 0.5, np.mean(angle_ok)


# ---------------------------------------------------------------------------------------- planning
def test_plan_turns_the_rule_into_the_shared_action_vector() -> None:
    policy = IIMSamPolicy(sam_config(size=TOP_SIZE))
    cal = top_calibration(TOP_SIZE)
    h, w = TOP_SIZE
    mask = np.zeros((h, w), bool)
    mask[20:100, 90:150] = True  # the bag lies right of the centre column: place it on the left point
    values = np.full((16, h, w), 0.01)
    values[5, 50, 100] = 1.0  # R by value ...
    values[2, 70, 130] = 0.9  # ... and L, further right: the right arm takes it
    calls = []

    def depth(xy: np.ndarray) -> float:
        calls.append(xy)
        return 0.07

    vec, info = policy.plan_from_values(values, mask, want_p2=True, depth_fn=depth)
    act = decode(vec)
    assert act.kind is Primitive.P2 and act.place is PlaceSide.LEFT and info["depth_ok"]
    np.testing.assert_allclose(gs.table_point_to_pixel(act.R[None], cal)[0], [130.5, 70.5], atol=1e-6)
    np.testing.assert_allclose(gs.table_point_to_pixel(act.L[None], cal)[0], [100.5, 50.5], atol=1e-6)
    assert act.R[2] == pytest.approx(0.07) and act.L[2] == pytest.approx(0.07) and len(calls) == 4
    assert act.theta_R == pytest.approx(gs.bin_to_theta(2)) and act.theta_L == pytest.approx(
        gs.bin_to_theta(5)
    )
    values[2, 70, 130] = 0.5  # below the threshold: p1 at R
    act = decode(policy.plan_from_values(values, mask, want_p2=True, depth_fn=depth)[0])
    assert act.kind is Primitive.P1
    np.testing.assert_allclose(gs.table_point_to_pixel(act.R[None], cal)[0], [100.5, 50.5], atol=1e-6)
    # the caller's threshold (IIMConfig.p2_min_value) instead of the config's 0.8: the same L passes
    act = decode(policy.plan_from_values(values, mask, want_p2=True, depth_fn=depth, p2_min_value=0.4)[0])
    assert act.kind is Primitive.P2
    np.testing.assert_allclose(gs.table_point_to_pixel(act.R[None], cal)[0], [130.5, 70.5], atol=1e-6)
    assert policy.config.p2_min_value == 0.8  # the part's own threshold is left as it was


def test_heatmaps_offer_only_the_bag_in_the_arms_reach() -> None:
    """C_right sees past the workspace: φ's most likely pixel beyond it gets value 0, and the best pixel of
    the bag in reach gets 1 (``grasp_selection.reach_mask``: columns 25-134 of 160 at 1.10 m over 0.754 m)."""
    policy = IIMSamPolicy(sam_config(size=TOP_SIZE))
    h, w = TOP_SIZE
    cols = np.flatnonzero(policy.reach.any(axis=0))
    assert (cols.min(), cols.max(), policy.reach[60, 25:135].all()) == (25, 134, True)
    logits = torch.zeros(1, 16, h, w)
    logits[0, 3, 60, 150] = 8.0  # a handle beyond the right edge of the workspace
    logits[0, 7, 60, 120] = 4.0
    masks = torch.zeros(1, h, w, dtype=torch.bool)
    masks[0, 40:80, 100:160] = True
    policy.logits_and_masks = lambda images: (logits, masks)
    values, _ = policy.predict_heatmaps(torch.zeros(1, 3, h, w))
    assert float(values[0, :, :, 135:].max()) == 0.0 and float(values[0, :, :, :100].max()) == 0.0
    assert float(values[0, 7, 60, 120]) == pytest.approx(1.0)
    choice = gs.select_grasps(values[0].numpy(), False)
    assert (choice.R.row, choice.R.col) == (60, 120) and choice.R.k in (7, 15)


def wrist_top_camera(size=TOP_SIZE, height: float = 0.60, vfov_deg: float = 42.0):
    """A top camera like the real robot's: a wrist camera straight down at ``height`` over the table centre,
    image x along table +x and image down along table -y (a look-at pose), built by hand."""
    from iim_lerobot.geometry.camera import CameraCalibration

    h, w = size
    f = (h / 2) / math.tan(math.radians(vfov_deg) / 2)
    K = np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = np.column_stack([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    T[:3, 3] = [0.0, 0.0, height]
    return CameraCalibration("top", w, h, K, T, np.zeros(5))


def test_a_robot_top_camera_replaces_the_simulated_one(tmp_path) -> None:
    """With ``calibration_file``, φ's pixels and table points go through the file's top camera: a grasp at a
    pixel is on that camera's ray, not C_right's, and the reach mask is that camera's (a D435i at 0.60 m
    sees 0.61 x 0.46 m, all of it inside the 0.754 x 0.566 m workspace)."""
    from iim_lerobot.geometry.camera import save_calibrations

    cam = wrist_top_camera()
    path = tmp_path / "robot_cameras.json"
    save_calibrations(path, {"top": cam})
    policy = IIMSamPolicy(sam_config(size=TOP_SIZE, calibration_file=str(path)))
    assert policy.calibration == cam and policy.reach.all()
    assert not IIMSamPolicy(sam_config(size=TOP_SIZE)).reach.all()  # C_right sees past the workspace
    h, w = TOP_SIZE
    values = np.zeros((16, h, w))
    values[2, 30, 120] = 1.0
    vec, info = policy.plan_from_values(values, np.ones((h, w), bool), False, lambda xy: 0.03)
    r = decode(vec).R
    assert r[2] == pytest.approx(0.03)
    np.testing.assert_allclose(cam.project(r[None])[0][0], (120.5, 30.5), atol=1e-6)
    # by similar triangles: 40.5 px right of centre, f = 60 / tan(21°) px, 0.57 m from the camera
    f = 60 / math.tan(math.radians(21))
    np.testing.assert_allclose(r[:2], [40.5 / f * 0.57, 29.5 / f * 0.57], atol=1e-9)
    sim_uv = gs.table_point_to_pixel(r[None], top_calibration(TOP_SIZE))[0]
    assert np.hypot(*(sim_uv - (120.5, 30.5))) > 15  # C_right would have put this grasp elsewhere
    # training targets are that camera's pixels too
    idx, valid = grasp_targets(torch.from_numpy(vec[None]).float(), policy.calibration, 16)
    assert valid[0, 0] and (idx[0, 0, 0] // w) % h == 30 and idx[0, 0, 0] % w == 120

    side = cam.__class__("side_00", w, h, cam.K, cam.T_world_camera, np.zeros(5))
    save_calibrations(path, {"side_00": side})
    with pytest.raises(ValueError, match=r"no 'top' camera .*side_00"):
        IIMSamPolicy(sam_config(size=TOP_SIZE, calibration_file=str(path)))
    save_calibrations(path, {"top": wrist_top_camera(size=(60, 80))})
    with pytest.raises(ValueError, match=r"'top' is calibrated for \(60, 80\).*\(120, 160\)"):
        IIMSamPolicy(sam_config(size=TOP_SIZE, calibration_file=str(path)))


def test_iim_p2_min_value_is_checked() -> None:
    from lerobot_policy_iim.iim.configuration_iim import IIMConfig

    assert IIMConfig().p2_min_value is None and IIMConfig(p2_min_value="0.1").p2_min_value == 0.1
    with pytest.raises(ValueError, match="p2_min_value=1.0"):
        IIMConfig(p2_min_value=1.0)


def test_select_action_needs_a_depth_source_and_returns_valid_actions() -> None:
    policy = IIMSamPolicy(sam_config(fixed_grasp_height=None))
    x, _, _ = synthetic_demos(2, 5)
    with pytest.raises(ValueError, match="depth_fn"):
        policy.select_action({TOP_IMAGE_KEY: x})
    out = policy.select_action({TOP_IMAGE_KEY: x}, want_p2=[False, True], depth_fn=[lambda xy: 0.02] * 2)
    assert out.shape == (2, ACTION_DIM) and out.dtype == torch.float32
    kinds = [decode(row).kind for row in out.numpy()]
    assert kinds[0] is Primitive.P1 and kinds[1] in (Primitive.P1, Primitive.P2)
    assert out[0, ACTION_NAMES.index("R_z")].item() == pytest.approx(0.02)
    fixed = IIMSamPolicy(sam_config(fixed_grasp_height=0.04))
    fixed.load_state_dict(policy.state_dict())
    out = fixed.select_action({TOP_IMAGE_KEY: x})
    assert torch.allclose(out[:, ACTION_NAMES.index("R_z")], torch.tensor(0.04))


# ----------------------------------------------------------------------------------- save / load
def test_save_and_load_reproduce_outputs(tmp_path: Path) -> None:
    torch.manual_seed(2)
    policy = IIMSamPolicy(sam_config(channels=8, num_blocks=1, fixed_grasp_height=0.03))
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.1 * torch.randn_like(p))
    x, _, _ = synthetic_demos(2, 7)
    values, _ = policy.predict_heatmaps(x)
    actions = policy.select_action({TOP_IMAGE_KEY: x})
    policy.save_pretrained(tmp_path)
    loaded = IIMSamPolicy.from_pretrained(tmp_path)
    assert loaded.config.image_size == SMALL and loaded.config.channels == 8
    torch.testing.assert_close(loaded.predict_heatmaps(x)[0], values)
    torch.testing.assert_close(loaded.select_action({TOP_IMAGE_KEY: x}), actions)


# ------------------------------------------------------------------------------------------ errors
def test_missing_or_wrong_top_image_is_named() -> None:
    side = {"observation.images.side_00": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 240, 320))}
    with pytest.raises(ValueError, match=r"observation\.images\.top"):
        IIMSamPolicy(IIMSamConfig(input_features=side, device="cpu"))
    small = {TOP_IMAGE_KEY: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 48, 64))}
    with pytest.raises(ValueError, match=r"observation\.images\.top.*\(3, 48, 64\).*\(3, 120, 160\)"):
        IIMSamPolicy(IIMSamConfig(input_features=small, device="cpu"))
    policy = IIMSamPolicy(sam_config())
    with pytest.raises(ValueError, match=r"observation\.images\.top.*\(24, 32\)"):
        policy.forward({TOP_IMAGE_KEY: torch.zeros(1, 3, 24, 32), ACTION: torch.zeros(1, ACTION_DIM)})
    with pytest.raises(KeyError, match=r"observation\.images\.top"):
        policy.forward({"observation.images.side_00": torch.zeros(1, 3, *SMALL)})
    with pytest.raises(KeyError, match="action"):
        policy.forward({TOP_IMAGE_KEY: torch.zeros(1, 3, *SMALL)})


# ------------------------------------------------------------------------------------ lerobot-train
def _tiny_demo_dataset(root: Path) -> None:
    """A LeRobotDataset with the features of datasets/iim_demos.md (side / wrist views small): 2 episodes of
    3 synthetic p1 / p2 frames."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from iim_lerobot.sim.state import STATE_DIM

    def img(h: int, w: int) -> dict:
        return {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]}

    feats = {"observation.images.top": img(*TOP_SIZE)}
    feats.update({f"observation.images.side_{i:02d}": img(12, 16) for i in range(15)})
    feats.update({f"observation.images.wrist_{s}": img(12, 16) for s in ("right", "left")})
    feats["observation.state"] = {"dtype": "float32", "shape": (14,), "names": None}
    feats["observation.environment_state"] = {"dtype": "float32", "shape": (STATE_DIM,), "names": None}
    feats["action"] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": list(ACTION_NAMES)}
    feats["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
    feats["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
    feats["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    ds = LeRobotDataset.create("local/iim_demos_tiny", 1, feats, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(2):
        for step in range(3):
            top, grasps = synthetic_frame(rng, TOP_SIZE, handles=1 + step % 2)
            frame = {"observation.images.top": (top * 255).astype(np.uint8), "task": "knot the bag"}
            for key in feats:
                if key.startswith("observation.images.") and key != "observation.images.top":
                    frame[key] = rng.integers(0, 255, (12, 16, 3), dtype=np.uint8)
            frame["observation.state"] = np.zeros(14, np.float32)
            frame["observation.environment_state"] = np.zeros(STATE_DIM, np.float32)
            frame["action"] = demo_action(grasps, TOP_SIZE)
            frame["next.reward"] = np.zeros(1, np.float32)
            frame["next.done"] = np.array([step == 2])
            frame["next.success"] = np.array([False])
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()


def test_lerobot_train_writes_a_checkpoint_that_loads(tmp_path: Path) -> None:
    from lerobot.policies.factory import make_pre_post_processors

    root = tmp_path / "iim_demos_tiny"
    _tiny_demo_dataset(root)
    exe = Path(sys.executable).parent / "lerobot-train"
    out = tmp_path / "train"
    cmd = [
        str(exe) if exe.exists() else shutil.which("lerobot-train") or "lerobot-train",
        "--policy.type=iim_sam",
        "--dataset.repo_id=local/iim_demos_tiny",
        f"--dataset.root={root}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.channels=4",
        "--policy.num_blocks=1",
        "--steps=2",
        "--batch_size=2",
        "--save_freq=2",
        "--log_freq=1",
        "--eval_freq=0",
        "--num_workers=0",
        "--wandb.enable=false",
        f"--output_dir={out}",
    ]
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", MUJOCO_GL="egl")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-5000:])
    ckpt = out / "checkpoints" / "000002" / "pretrained_model"
    policy = IIMSamPolicy.from_pretrained(ckpt)
    assert policy.config.channels == 4 and policy.config.image_size == TOP_SIZE
    pre, post = make_pre_post_processors(
        policy.config,
        pretrained_path=str(ckpt),
        preprocessor_overrides={"device_processor": {"device": "cpu"}},
    )
    top, _ = synthetic_frame(np.random.default_rng(9), TOP_SIZE)
    batch = pre({TOP_IMAGE_KEY: torch.from_numpy(top.transpose(2, 0, 1).copy())})
    action = post(policy.select_action(batch, depth_fn=lambda xy: 0.03))
    assert action.shape == (1, ACTION_DIM)
    assert decode(action[0].numpy()).kind in (Primitive.P1, Primitive.P2)
