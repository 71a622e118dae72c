"""``iim_keypoint``: the RealNVP flow, the RLE loss, input checks, lerobot-train, annotation of demos."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
import torch
from iim_experiments.eval_keypoints import keypoint_metrics, mean_pose, predict, train_detector
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot_policy_iim.keypoint.configuration_iim_keypoint import IIMKeypointConfig
from lerobot_policy_iim.keypoint.modeling_iim_keypoint import IIMKeypointPolicy, RealNVP, rle_nll

from iim_lerobot.perception.pbpose import PBPoseConfig, load_arrays, read_sidecar, write_dataset

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
SIZE = (48, 64)  # model input of the small test models: fast on one thread, enough to learn something


def _config(loss: str = "rle", **kw) -> IIMKeypointConfig:
    h, w = kw.pop("image_size", (60, 80))
    return IIMKeypointConfig(
        device="cpu",
        backbone="resnet10",
        input_size=SIZE,
        loss=loss,
        push_to_hub=False,
        input_features={
            "observation.image": PolicyFeature(FeatureType.VISUAL, (3, h, w)),
            "observation.keypoints": PolicyFeature(FeatureType.STATE, (19, 3)),
        },
        output_features={},
        **kw,
    )


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(HF_HUB_OFFLINE="1", MUJOCO_GL="egl", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    return env


@pytest.fixture(scope="module")
def small_root(tmp_path_factory) -> Path:
    """15 scenes x 8 views of the three demonstrated bags at 60x80 (dropped or set down, none adjusted): 12
    scenes train, 3 test."""
    import datasets

    datasets.disable_progress_bars()
    cfg = PBPoseConfig(
        variants=("white", "red", "black"),
        scenes_per_variant=5,
        views_per_scene=8,
        image_size=(60, 80),
        seed=11,
        p_adjusted=0.0,  # expert-adjusted scenes cost two thirds of the fixture's time, and no test needs one
    )
    root = tmp_path_factory.mktemp("pbpose_small") / "ds"
    write_dataset(cfg, "local/pbpose_small", root, progress=False)
    return root


# ------------------------------------------------------------------------------------------- flow
def test_plugin_registers_iim_keypoint() -> None:
    from lerobot.policies.factory import get_policy_class

    assert PreTrainedConfig.get_choice_class("iim_keypoint") is IIMKeypointConfig
    assert get_policy_class("iim_keypoint") is IIMKeypointPolicy
    assert PreTrainedConfig.get_choice_class("iim_oracle").__name__ == "IIMOracleConfig"


def test_flow_log_density_integrates_to_one() -> None:
    torch.manual_seed(0)
    flow = RealNVP(layers=6, hidden=64)
    # fit it a little to a skewed, heavy-tailed residual so the density is far from its initial Gaussian
    opt = torch.optim.Adam(flow.parameters(), lr=3e-3)
    for _ in range(150):
        x = torch.distributions.Laplace(0.0, 0.6).sample((512, 2))
        x[:, 1] = x[:, 1] + 0.5 * x[:, 0] ** 2 - 0.5
        loss = -flow.log_prob(x).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    g = torch.linspace(-15.0, 15.0, 1201)
    xx, yy = torch.meshgrid(g, g, indexing="ij")
    with torch.no_grad():
        dens = flow.log_prob(torch.stack([xx.flatten(), yy.flatten()], 1)).exp()
    integral = float(dens.sum() * (g[1] - g[0]) ** 2)
    assert integral == pytest.approx(1.0, abs=0.03)
    with torch.no_grad():  # and it learned the skew: the fitted density beats the standard normal
        x = torch.distributions.Laplace(0.0, 0.6).sample((2000, 2))
        x[:, 1] = x[:, 1] + 0.5 * x[:, 0] ** 2 - 0.5
        gauss = -0.5 * (x**2).sum(1) - math.log(2 * math.pi)
        assert float(flow.log_prob(x).mean()) > float(gauss.mean()) + 0.1


def test_rle_nll_prefers_the_right_scale() -> None:
    """For residuals of scale s, the likelihood is best near sigma ~ s (not at tiny or huge sigma)."""
    torch.manual_seed(0)
    flow = RealNVP()
    target = torch.randn(4000, 1, 2) * 0.05
    mu = torch.zeros_like(target)
    with torch.no_grad():
        nll = {
            s: float(rle_nll(mu, torch.full_like(target, s), target, flow).mean()) for s in (0.005, 0.05, 0.5)
        }
    assert nll[0.05] < nll[0.005] and nll[0.05] < nll[0.5]


def test_rle_loss_decreases_on_a_fixed_batch() -> None:
    torch.manual_seed(0)
    policy = IIMKeypointPolicy(_config(augment=False))
    images = torch.rand(8, 3, 60, 80)
    kp = torch.cat([torch.rand(8, 19, 2) * torch.tensor([80.0, 60.0]), torch.full((8, 19, 1), 2.0)], dim=2)
    whole = torch.tensor([[0.0, 0.0, 80.0, 60.0]]).repeat(8, 1)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    losses, errors = [], []
    for _ in range(25):
        loss, info = policy.forward(
            {"observation.image": images, "observation.keypoints": kp, "observation.bbox": whole}
        )
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        errors.append(info["l1_px"])
    assert np.mean(losses[-5:]) < np.mean(losses[:5]) - 10.0
    assert np.mean(errors[-5:]) < 0.85 * np.mean(errors[:5])


def test_corrupt_inputs_raise_errors_that_name_them() -> None:
    policy = IIMKeypointPolicy(_config())
    good_kp = torch.full((2, 19, 3), 2.0)
    with pytest.raises(ValueError, match=r"observation\.image.*\(2, 60, 80, 3\).*channel-last"):
        policy.forward({"observation.image": torch.rand(2, 60, 80, 3), "observation.keypoints": good_kp})
    with pytest.raises(ValueError, match=r"images must have shape.*\(2, 1, 60, 80\)"):
        policy.predict_keypoints(torch.rand(2, 1, 60, 80))
    bad_kp = good_kp.clone()
    bad_kp[1, 4, 0] = float("nan")
    with pytest.raises(ValueError, match=r"observation\.keypoints.*NaN.*rows \[1\]"):
        policy.forward({"observation.image": torch.rand(2, 3, 60, 80), "observation.keypoints": bad_kp})
    with pytest.raises(ValueError, match=r"observation\.keypoints.*shape"):
        policy.forward(
            {"observation.image": torch.rand(2, 3, 60, 80), "observation.keypoints": good_kp[:, :5]}
        )
    nan_img = torch.rand(1, 3, 60, 80)
    nan_img[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        policy.predict_keypoints(nan_img)
    with pytest.raises(KeyError, match=r"observation\.keypoints"):
        policy.forward({"observation.image": torch.rand(2, 3, 60, 80)})
    with pytest.raises(KeyError, match=r"observation\.bbox.*top_down=false"):
        policy.forward({"observation.image": torch.rand(2, 3, 60, 80), "observation.keypoints": good_kp})
    with pytest.raises(ValueError, match=r"observation\.bbox.*\(2, 4\).*got \(2, 3\)"):
        policy.forward(
            {
                "observation.image": torch.rand(2, 3, 60, 80),
                "observation.keypoints": good_kp,
                "observation.bbox": torch.ones(2, 3),
            }
        )
    with pytest.raises(ValueError, match=r"boxes.*NaN"):
        policy.predict_keypoints(torch.rand(1, 3, 60, 80), torch.tensor([[0.0, 0.0, float("nan"), 5.0]]))
    with pytest.raises(ValueError, match="backbone"):
        IIMKeypointConfig(backbone="vgg16")


def test_crop_window_is_the_grown_box_at_the_input_aspect_and_maps_back() -> None:
    """The window of a box: grown by the margin, widened to the input's aspect about the box's centre; a
    point's window units map back to the same pixel, and the crop shows at a window pixel what the image
    shows at the pixel it maps back to."""
    from lerobot_policy_iim.keypoint.modeling_iim_keypoint import (
        crop_images,
        crop_windows,
        from_window,
        to_window,
    )

    boxes = torch.tensor([[40.0, 20.0, 60.0, 100.0], [100.0, 50.0, 80.0, 20.0], [5.0, 5.0, 0.0, 0.0]])
    win = crop_windows(boxes, (64, 48), margin=0.25)  # input 64 high, 48 wide: aspect w / h = 0.75
    # box 1: 60 x 100 grows to 90 x 150, then the width is what the height needs: 150 x 0.75 = 112.5
    torch.testing.assert_close(win[0], torch.tensor([70.0 - 56.25, 70.0 - 75.0, 70.0 + 56.25, 70.0 + 75.0]))
    # box 2: 80 x 20 grows to 120 x 30; the height widens to 120 / 0.75 = 160
    torch.testing.assert_close(win[1], torch.tensor([80.0, -20.0, 200.0, 140.0]))
    size = win[:, 2:] - win[:, :2]
    torch.testing.assert_close(size[:, 0] / size[:, 1], torch.full((3,), 0.75))
    assert float(size[2].min()) >= 8.0  # an empty box still gives a window
    xy = torch.rand(3, 19, 2) * 200.0
    torch.testing.assert_close(from_window(to_window(xy, win), win), xy, atol=1e-4, rtol=0)

    # a smooth image: the crop's pixel centre (i + 0.5) maps back to where the image has the same value
    yy, xx = torch.meshgrid(torch.arange(240.0), torch.arange(320.0), indexing="ij")
    img = torch.stack([(xx + 0.5) / 320.0, (yy + 0.5) / 240.0, torch.zeros_like(xx)])[None]
    win = crop_windows(torch.tensor([[100.0, 60.0, 90.0, 120.0]]), (64, 48), margin=0.1)
    crop = crop_images(img, win, (64, 48))
    r, c = 40, 10
    u = torch.tensor([[[(c + 0.5) / 48 - 0.5, (r + 0.5) / 64 - 0.5]]])
    px = from_window(u, win)[0, 0]
    assert abs(float(crop[0, 0, r, c]) * 320.0 - float(px[0])) < 0.05
    assert abs(float(crop[0, 1, r, c]) * 240.0 - float(px[1])) < 0.05


def test_top_down_prediction_follows_the_box() -> None:
    """The same bag image placed at two spots of a larger frame, each with its box: the top-down detector
    sees the same crop, so its keypoints move with the box, to the pixel."""
    torch.manual_seed(0)
    policy = IIMKeypointPolicy(_config())
    patch = torch.rand(3, 40, 30)
    frames = torch.zeros(2, 3, 120, 160)
    frames[0, :, 10:50, 20:50] = patch
    frames[1, :, 60:100, 110:140] = patch
    boxes = torch.tensor([[20.0, 10.0, 30.0, 40.0], [110.0, 60.0, 30.0, 40.0]])
    xy, _ = policy.predict_keypoints(frames, boxes)
    torch.testing.assert_close(xy[1] - xy[0], torch.tensor([90.0, 50.0]).expand(19, 2), atol=1e-3, rtol=0)


def test_inference_shapes_one_image_and_15_views() -> None:
    policy = IIMKeypointPolicy(_config())
    xy, conf = policy.predict_keypoints(torch.rand(3, 240, 320))
    assert xy.shape == (1, 19, 2) and conf.shape == (1, 19)
    assert torch.all((conf > 0) & (conf <= 1))
    views = {f"observation.images.side_{i:02d}": torch.rand(2, 3, 120, 160) for i in range(15)}
    out = policy.select_action(views)
    assert out.shape == (2, 15, 19, 3)
    xy, conf = policy.predict_keypoints((torch.rand(15, 3, 120, 160) * 255).to(torch.uint8))
    assert xy.shape == (15, 19, 2)


@pytest.mark.parametrize("stride", [4, 8])
def test_integral_head_puts_a_peaked_map_at_its_cell_centre(stride: int) -> None:
    """The soft-argmax's grid: a score map peaked in cell (row i, col j) gives the centre of the input
    pixels that cell covers at the head's stride, (stride * j + stride / 2) / width - 0.5."""
    from lerobot_policy_iim.keypoint.modeling_iim_keypoint import KeypointNet

    net = KeypointNet(_config(head_stride=stride)).eval()
    h, w = SIZE[0] // stride, SIZE[1] // stride
    cells = [(k % h, (3 * k) % w) for k in range(19)]

    class Peaked(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            assert x.shape[-2:] == (h, w), x.shape
            logits = torch.full((x.shape[0], 19, h, w), -50.0)
            for k, (i, j) in enumerate(cells):
                logits[:, k, i, j] = 50.0
            return logits

    net.score = Peaked()
    with torch.no_grad():
        mu, _ = net(torch.rand(2, 3, *SIZE))
    centre = stride / 2
    want = torch.tensor([[(stride * j + centre) / SIZE[1] - 0.5, (stride * i + centre) / SIZE[0] - 0.5]
                         for i, j in cells])  # fmt: skip
    torch.testing.assert_close(mu, want.expand(2, -1, -1), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="head_stride=16"):
        IIMKeypointConfig(head_stride=16)


# --------------------------------------------------------------------------------------- learning
def test_briefly_trained_model_beats_the_mean_pose(small_root: Path) -> None:
    """A few hundred steps on a small fixed split (96 images of 12 scenes) must fit it far better than its
    mean pose. (Generalisation to unseen scenes and RLE against L1 are measured by iim-eval-keypoints.)"""
    splits = read_sidecar(small_root)["splits"]
    train = load_arrays(small_root, splits["train"], "local/pbpose_small")
    assert len(train) == 96
    policy, _ = train_detector(_config(augment=False), train, steps=250, batch_size=16, seed=0, log=False)
    xy, conf = predict(policy, train.images, train.bbox)
    model = keypoint_metrics(xy, conf, train, has_conf=True)
    mp = mean_pose(train) * np.array([80.0, 60.0])
    base = keypoint_metrics(np.broadcast_to(mp, xy.shape), np.ones(conf.shape), train, has_conf=False)
    assert model["PCK"] >= base["PCK"] + 0.15, (model, base)
    assert model["mean_error_px"] <= 0.7 * base["mean_error_px"], (model, base)
    # and the confidence means something: the most confident third is right more often
    assert model["PCK_most_confident_third"] > model["PCK_least_confident_third"]


def test_lerobot_train_makes_a_checkpoint_that_loads_and_predicts(small_root: Path, tmp_path: Path) -> None:
    from lerobot.policies.factory import make_pre_post_processors

    exe = VENV_BIN / "lerobot-train"
    out = tmp_path / "train"
    cmd = [
        str(exe) if exe.exists() else shutil.which("lerobot-train") or "lerobot-train",
        "--policy.type=iim_keypoint",
        "--dataset.repo_id=local/pbpose_small",
        f"--dataset.root={small_root}",
        "--policy.backbone=resnet10",
        f"--policy.input_size=[{SIZE[0]},{SIZE[1]}]",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--steps=2",
        "--batch_size=4",
        "--num_workers=0",
        "--save_freq=2",
        "--log_freq=1",
        "--eval_freq=0",
        "--wandb.enable=false",
        f"--output_dir={out}",
    ]
    proc = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-6000:])
    # a run stopped at step 2 resumes from its last checkpoint (LeRobot's --resume) and goes on to step 4
    config = out / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    resume = [cmd[0], f"--config_path={config}", "--resume=true", "--steps=4"]
    proc = subprocess.run(resume, env=_env(), capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-6000:])
    log = proc.stdout + proc.stderr
    assert "step:3 " in log and "step:4 " in log and "step:1 " not in log, log[-3000:]
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["000002", "000004", "last"]
    state = json.loads((out / "checkpoints" / "last" / "training_state" / "training_step.json").read_text())
    assert state["step"] == 4

    # the learning curve of the resumed run, one row per checkpoint, its PCK that of the saved weights
    from iim_experiments import eval_keypoints

    curve = tmp_path / "curve.json"
    args = ["--root", str(small_root), "--repo-id", "local/pbpose_small", "--curve", str(out)]
    args += [
        "--train-split",
        "train",
        "--val-split",
        "test",
        "--output",
        str(curve),
        "--plot",
        str(tmp_path / "c.png"),
    ]
    assert eval_keypoints.main(args) == 0
    rows = json.loads(curve.read_text())["curve"]
    assert [r["step"] for r in rows] == [2, 4] and (tmp_path / "c.png").stat().st_size > 5000
    test = load_arrays(small_root, read_sidecar(small_root)["splits"]["test"], "local/pbpose_small")
    last = IIMKeypointPolicy.from_pretrained(out / "checkpoints" / "000004" / "pretrained_model")
    xy, conf = predict(last, test.images, test.bbox)
    assert rows[-1]["val_PCK"] == pytest.approx(
        keypoint_metrics(xy, conf, test, has_conf=True)["PCK"], abs=1e-3
    )
    assert all(np.isfinite(r["train_loss"]) and np.isfinite(r["val_loss"]) for r in rows)
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    policy = IIMKeypointPolicy.from_pretrained(ckpt)
    assert policy.config.backbone == "resnet10" and tuple(policy.config.input_size) == SIZE
    assert policy.config.image_feature_key == "observation.image"
    xy, conf = policy.predict_keypoints(torch.rand(15, 3, 60, 80))
    assert xy.shape == (15, 19, 2) and conf.shape == (15, 19)
    pre, post = make_pre_post_processors(
        policy.config,
        pretrained_path=str(ckpt),
        preprocessor_overrides={
            "device_processor": {"device": "cpu"},
            "rename_observations_processor": {"rename_map": {}},
        },
    )
    batch = pre({"observation.image": torch.rand(3, 60, 80)})
    kp = post(policy.select_action(batch))
    assert kp.shape == (1, 19, 3)

    # a fresh machine goes on from the release: lerobot-train --policy.path=<release> starts from its
    # weights and enters the schedule at the release's 4 steps (a near-zero rate keeps the weights in view)
    from iim_experiments.release import release_part, trained_steps
    from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig
    from safetensors.torch import load_file

    info = {"command": "c", "data": "d", "seed": 0, "cpu_hours": 0.0}
    release = release_part("keypoint", ckpt, info, root=tmp_path / "release")
    warm = tmp_path / "warm"
    peak = 1e-12
    # as configs/README.md says it: the run's config file, the release as --policy.path
    run_config = tmp_path / "run.json"
    run_config.write_text(
        json.dumps(
            {
                "dataset": {"repo_id": "local/pbpose_small", "root": str(small_root)},
                "policy": {"type": "iim_keypoint", "device": "cpu", "push_to_hub": False},
                "steps": 2,
                "batch_size": 4,
                "num_workers": 0,
                "save_freq": 2,
                "log_freq": 1,
                "eval_freq": 0,
                "wandb": {"enable": False},
                "output_dir": str(warm),
            }  # fmt: skip
        )
    )
    cont = [cmd[0], f"--config_path={run_config}", f"--policy.path={release}", f"--policy.lr={peak}"]
    proc = subprocess.run(cont, env=_env(), capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-6000:])
    last = warm / "checkpoints" / "last"
    train_config = json.loads((last / "pretrained_model" / "train_config.json").read_text())
    assert train_config["policy"]["schedule_start_step"] == 4
    assert train_config["scheduler"]["type"] == "cosine_decay_with_warmup_from"
    whole = CosineDecayWithWarmupSchedulerConfig(
        num_warmup_steps=50, num_decay_steps=20_000, peak_lr=peak, decay_lr=peak * 0.01
    ).build(torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=peak), 4 + 2)
    scheduler = json.loads((last / "training_state" / "scheduler_state.json").read_text())
    assert scheduler["_last_lr"][0] == pytest.approx(peak * whole.lr_lambdas[0](4 + 2), rel=1e-6)
    start = load_file(str(release / "model.safetensors"))
    after = load_file(str(last / "pretrained_model" / "model.safetensors"))
    learned = [k for k in start if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert len(learned) > 20  # batch norm's statistics move in training whatever the rate; weights do not
    assert max(float((after[k] - start[k].float()).abs().max()) for k in learned) < 1e-6
    assert trained_steps(last / "pretrained_model") == 6
    # its learning curve continues the first run's: steps 2 and 4 logged, the warm run's checkpoint is 6
    log = tmp_path / "curve.jsonl"
    marked = [{**rows[0], "val_PCK": 9.9}, *rows[1:]]  # a value no measurement gives
    log.write_text("".join(json.dumps(r) + "\n" for r in marked))
    assert eval_keypoints.main([*args, "--curve-log", str(log)]) == 0  # steps 2 and 4 logged: not redone
    assert json.loads(log.read_text().splitlines()[0])["val_PCK"] == 9.9
    assert eval_keypoints.main([*args[:5], str(warm), *args[6:], "--curve-log", str(log)]) == 0
    assert [json.loads(line)["step"] for line in log.read_text().splitlines()] == [2, 4, 6]
    assert [r["step"] for r in json.loads(curve.read_text())["curve"]] == [2, 4, 6]


def test_eval_command_reports_both_heads(small_root: Path, tmp_path: Path) -> None:
    from iim_experiments import eval_keypoints

    report_path = tmp_path / "report.json"
    rc = eval_keypoints.main(
        [
            "--root",
            str(small_root),
            "--repo-id",
            "local/pbpose_small",
            "--train-split",
            "train",
            "--val-split",
            "test",
            "--test-splits",
            "test",
            "--steps",
            "4",
            "--batch-size",
            "4",
            "--backbone",
            "resnet10",
            "--input-size",
            "48x64",
            "--threads",
            "1",
            "--eval-every",
            "2",
            "--output",
            str(report_path),
            "--save-dir",
            str(tmp_path / "models"),
        ]
    )
    assert rc == 0
    rep = json.loads(report_path.read_text())
    res = rep["results"]["test"]
    assert set(res) == {"rle", "l1", "mean_pose"}
    for key in ("PCK", "PCK_visible", "PCK_occluded", "AP", "AP50", "mean_error_px"):
        assert key in res["rle"] and key in res["l1"]
    assert "PCK_most_confident_third" in res["rle"] and "PCK_most_confident_third" not in res["l1"]
    assert rep["training"]["rle"]["steps"] == rep["training"]["l1"]["steps"] == 4
    assert set(rep["inference_ms_15_views"]["rle"]) == {"60x80", "240x320"}
    assert (tmp_path / "models" / "rle" / "model.safetensors").is_file()


# -------------------------------------------------------------------------------------- annotation
def _fake_demos(root: Path, views: int = 3) -> None:
    """A recorded-demonstration-like dataset: side views, a state, an action, a bool, two episodes."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = {
        f"observation.images.side_{i:02d}": {
            "dtype": "image",
            "shape": (30, 40, 3),
            "names": ["height", "width", "channels"],
        }
        for i in range(views)
    }
    feats["observation.state"] = {"dtype": "float32", "shape": (4,), "names": None}
    feats["action"] = {"dtype": "float32", "shape": (3,), "names": None}
    feats["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
    ds = LeRobotDataset.create("local/fake_demos", fps=1, features=feats, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for ep in range(2):
        for t in range(2):
            frame = {k: rng.integers(0, 255, (30, 40, 3), dtype=np.uint8) for k in feats if "images" in k}
            frame["observation.state"] = np.full(4, ep + 0.1 * t, dtype=np.float32)
            frame["action"] = np.arange(3, dtype=np.float32) + ep
            frame["next.done"] = np.array([t == 1])
            ds.add_frame({**frame, "task": "knot the bag"})
        ds.save_episode()
    ds.finalize()
    (root / "meta" / "iim_record_demos.json").write_text('{"episodes": []}')


def test_annotate_writes_keypoints_beside_the_original_features(tmp_path: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot_policy_iim import annotate_keypoints

    import datasets

    datasets.disable_progress_bars()
    src, dst, model = tmp_path / "demos", tmp_path / "demos_kp", tmp_path / "model"
    _fake_demos(src)
    IIMKeypointPolicy(_config()).save_pretrained(model)
    rc = annotate_keypoints.main(
        [
            "--policy-path",
            str(model),
            "--src-root",
            str(src),
            "--src-repo-id",
            "local/fake_demos",
            "--dst-root",
            str(dst),
            "--threads",
            "1",
            "--quiet",
        ]
    )
    assert rc == 0
    a = LeRobotDataset("local/fake_demos", root=src)
    b = LeRobotDataset("local/fake_demos_keypoints", root=dst)
    assert b.meta.total_episodes == 2 and b.meta.total_frames == 4
    assert b.features["observation.keypoints"]["shape"] == [3, 19, 3] or tuple(
        b.features["observation.keypoints"]["shape"]
    ) == (3, 19, 3)
    for i in range(4):
        x, y = a[i], b[i]
        assert y["observation.keypoints"].shape == (3, 19, 3)
        assert torch.all((y["observation.keypoints"][..., 2] > 0) & (y["observation.keypoints"][..., 2] <= 1))
        for k in ("observation.state", "action", "next.done", "episode_index", "frame_index"):
            assert torch.equal(x[k], y[k]), k
        assert torch.equal(x["observation.images.side_01"], y["observation.images.side_01"])  # lossless
        assert x["task"] == y["task"]
    assert (dst / "meta" / "iim_record_demos.json").is_file()
    assert json.loads((dst / "meta" / "iim_annotate_keypoints.json").read_text())["frames"] == 4
