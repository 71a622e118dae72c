"""``iim-release-part``: a part's checkpoint as shipped (fp16 weights, its files, a model card), loaded
back through LeRobot and the ``iim`` bundle; a missing or broken checkpoint is an error naming both."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import cv2
import numpy as np
import pytest
import torch
from iim_experiments.release import main as release_main
from iim_experiments.release import release_part, trained_steps
from iim_experiments.training import save_policy
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot_policy_iim.checkpoint import shipped_part
from lerobot_policy_iim.iim.modeling_iim import load_part
from lerobot_policy_iim.keypoint.configuration_iim_keypoint import IIMKeypointConfig
from lerobot_policy_iim.keypoint.modeling_iim_keypoint import IIMKeypointPolicy
from safetensors import safe_open

torch.set_num_threads(1)
INFO = {"command": "lerobot-train --config_path=x.json", "data": "PBPose test", "seed": 3, "cpu_hours": 0.01}


@pytest.fixture()
def checkpoint(tmp_path: Path) -> tuple[Path, IIMKeypointPolicy]:
    torch.manual_seed(0)
    cfg = IIMKeypointConfig(
        device="cpu",
        input_size=(48, 64),
        push_to_hub=False,
        input_features={
            "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 60, 80)),
            "observation.keypoints": PolicyFeature(FeatureType.STATE, (19, 3)),
        },
        output_features={},
    )
    policy = IIMKeypointPolicy(cfg)
    with torch.no_grad():  # weights away from their initial values, as a trained model's are
        for p in policy.parameters():
            p.add_(0.01 * torch.randn_like(p))
    path = tmp_path / "pretrained_model"
    save_policy(policy, path)
    return path, policy.eval()


def test_release_halves_the_weights_and_loads_back_to_the_same_predictions(checkpoint, tmp_path) -> None:
    src, policy = checkpoint
    out = release_part("keypoint", src, {**INFO, "steps": 7}, root=tmp_path / "checkpoints")
    assert out == tmp_path / "checkpoints" / "keypoint"
    with safe_open(str(out / "model.safetensors"), framework="pt") as f:
        dtypes = {f.get_tensor(k).dtype for k in f.keys() if f.get_tensor(k).is_floating_point()}
    assert dtypes == {torch.float16}
    ratio = (out / "model.safetensors").stat().st_size / (src / "model.safetensors").stat().st_size
    assert 0.45 < ratio < 0.55
    for f in src.iterdir():
        if f.name not in ("model.safetensors",):
            assert (out / f.name).is_file(), f.name  # config and processor files travel with it
    card = (out / "README.md").read_text()
    wanted = ("lerobot-train --config_path=x.json", "PBPose test", "| seed | 3 |", "| steps | 7 ", "fp16")
    for text in wanted:
        assert text in card, text
    assert json.loads((out / "release.json").read_text())["seed"] == 3  # the card's fields, for code
    # a warm start from the release goes on along the schedule from the steps it already had
    assert json.loads((out / "config.json").read_text())["schedule_start_step"] == 7

    back = load_part("keypoint", str(out), "iim_keypoint")
    assert next(back.parameters()).dtype == torch.float32
    images = torch.rand(4, 3, 60, 80)
    boxes = torch.tensor([[10.0, 5.0, 50.0, 40.0]]).repeat(4, 1)
    want, _ = policy.predict_keypoints(images, boxes)
    got, _ = back.predict_keypoints(images, boxes)
    assert float((got - want).abs().max()) < 0.5  # px: fp16 weights change a prediction by a fraction of one

    # released again: replaced, not added to
    (out / "stale.txt").write_text("x")
    release_main(
        ["--part", "keypoint", "--checkpoint", str(src), "--command", "c", "--data", "d", "--seed", "1",
         "--cpu-hours", "2", "--steps", "3", "--root", str(tmp_path / "checkpoints")]
    )  # fmt: skip
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["keypoint"]
    assert not (out / "stale.txt").exists() and "| seed | 1 |" in (out / "README.md").read_text()


def test_missing_or_broken_checkpoint_names_the_path_and_file(checkpoint, tmp_path: Path) -> None:
    src, _ = checkpoint
    with pytest.raises(ValueError, match="cpu_hours"):
        release_part("keypoint", src, {k: v for k, v in INFO.items() if k != "cpu_hours"}, root=tmp_path)
    with pytest.raises(ValueError, match="'iim_gcn'"):
        release_part("gcn", src, INFO, root=tmp_path)
    broken = tmp_path / "broken"
    shutil.copytree(src, broken)
    (broken / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match=rf"keypoint_path.*{broken}.*model\.safetensors is unreadable"):
        load_part("keypoint", str(broken), "iim_keypoint")
    (broken / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match=rf"keypoint_path.*{broken}.*holds no model\.safetensors"):
        load_part("keypoint", str(broken), "iim_keypoint")
    with pytest.raises(SystemExit, match="holds no model.safetensors"):
        release_main(
            ["--part", "keypoint", "--checkpoint", str(broken), "--command", "c", "--data", "d",
             "--seed", "1", "--cpu-hours", "2", "--root", str(tmp_path / "rel")]
        )  # fmt: skip


def test_steps_of_a_continued_run_add_to_the_steps_it_started_from(checkpoint, tmp_path: Path) -> None:
    src, _ = checkpoint
    # lerobot-train's layout: checkpoints/NNNNNN/{pretrained_model, training_state/training_step.json}
    ckpt = tmp_path / "run" / "checkpoints" / "000005"
    shutil.copytree(src, ckpt / "pretrained_model")
    config = json.loads((src / "config.json").read_text())
    (ckpt / "pretrained_model" / "config.json").write_text(json.dumps({**config, "schedule_start_step": 100}))
    (ckpt / "training_state").mkdir()
    (ckpt / "training_state" / "training_step.json").write_text(json.dumps({"step": 5}))
    assert trained_steps(ckpt / "pretrained_model") == 105
    assert trained_steps(src) is None  # not inside a lerobot-train checkpoint
    out = release_part("keypoint", ckpt / "pretrained_model", INFO, root=tmp_path / "checkpoints")
    assert json.loads((out / "config.json").read_text())["schedule_start_step"] == 105
    assert "| steps | 105 " in (out / "README.md").read_text()
    with pytest.raises(ValueError, match=r"needs \['steps'\].*--steps"):
        release_part("keypoint", src, INFO, root=tmp_path / "other")


def test_the_shipped_f_predicts_within_its_cards_held_out_error() -> None:
    """``checkpoints/keypoint`` (the released f) loads through LeRobot's ``from_pretrained`` and, on a few
    held-out PBPose frames shipped with the tests (``fixtures/make_pbpose_heldout.py``), is as far off as its
    model card says it is on the whole held-out splits, and far nearer than a guess at the box centre."""
    import cv2
    import numpy as np
    from iim_experiments.eval_keypoints import predict
    from lerobot.policies.factory import get_policy_class

    shipped = shipped_part("keypoint")
    assert shipped is not None, "checkpoints/keypoint (the released f) is missing"
    fixture = Path(__file__).resolve().parent / "fixtures" / "pbpose_heldout"
    card = json.loads((shipped / "release.json").read_text())
    policy = get_policy_class("iim_keypoint").from_pretrained(shipped).eval()
    frames = json.loads((fixture / "labels.json").read_text())["frames"]
    for split in ("test_no_grey", "grey"):
        sel = [f for f in frames if f["split"] == split]
        assert len(sel) >= 4, split
        images = np.stack([cv2.imread(str(fixture / f["image"]))[..., ::-1] for f in sel])
        gt = np.array([f["keypoints"] for f in sel], dtype=np.float32)
        boxes = np.array([f["bbox"] for f in sel], dtype=np.float32)
        xy, _ = predict(policy, images, boxes)
        lab = gt[..., 2] > 0
        err = float(np.linalg.norm(xy - gt[..., :2], axis=-1)[lab].mean())
        centre = boxes[:, None, :2] + boxes[:, None, 2:] / 2
        guess = float(np.linalg.norm(centre - gt[..., :2], axis=-1)[lab].mean())
        held_out = card["figures"]["results"][split]["model"]["mean_error_px"]
        # a dozen frames scatter about the split's mean: half again plus 2 px of slack
        assert err <= 1.5 * held_out + 2.0, (split, err, held_out)
        assert err < 0.5 * guess, (split, err, guess)


def test_the_iim_bundle_takes_the_released_part_where_no_path_is_given(monkeypatch) -> None:
    from lerobot_policy_iim.iim.configuration_iim import IIMConfig
    from lerobot_policy_iim.iim.modeling_iim import IIMPolicy, encode_part_config
    from lerobot_policy_iim.primitive.configuration_iim_primitive import IIMPrimitiveConfig
    from safetensors.torch import load_file

    shipped = shipped_part("keypoint")
    assert shipped is not None, "checkpoints/keypoint (the released f) is missing"
    primitive = encode_part_config(IIMPrimitiveConfig(channels=(4, 4, 4, 4), hidden_dim=8))
    cfg = IIMConfig(baseline="di", parts={"primitive": primitive})  # DI: f and the knot primitive
    assert cfg.row.parts == ("keypoint", "primitive") and cfg.keypoint_path is None
    policy = IIMPolicy(cfg)
    assert policy.config.keypoint_path == str(shipped)
    released = load_file(str(shipped / "model.safetensors"))
    loaded = policy.parts["keypoint"].state_dict()
    assert set(released) <= set(loaded)
    assert all(torch.equal(loaded[k].float(), released[k].float()) for k in released)
    import lerobot_policy_iim.iim.modeling_iim as modeling_iim

    # a part with no release (a checkout without checkpoints/gcn) still needs its path
    monkeypatch.setattr(modeling_iim, "shipped_part", lambda p: None if p == "gcn" else shipped_part(p))
    with pytest.raises(ValueError, match="gcn_path"):
        IIMPolicy(IIMConfig(baseline="iim"))


def test_every_part_is_released_with_a_card_within_the_size_budget() -> None:
    from iim_experiments.release import PARTS
    from lerobot_policy_iim.checkpoint import check_checkpoint

    assert sorted(PARTS) == ["gcn", "keypoint", "primitive", "sam", "vbe_s", "vbe_t"]
    total = 0.0
    for part, want in PARTS.items():
        path = shipped_part(part)
        assert path is not None, f"checkpoints/{part} is not released"
        check_checkpoint(path, want)
        card = json.loads((path / "release.json").read_text())
        assert card["part"] == part and card["steps"] > 0 and card["command"] and card["data"]
        assert (path / "README.md").read_text().count(card["commit"]) >= 1
        total += (path / "model.safetensors").stat().st_size / 2**20
    assert total <= 60.0, f"the released parts take {total:.1f} MB (budget 60)"


def test_one_iim_decision_from_the_released_parts_picks_the_bag() -> None:
    """The bundle with no path given loads every released part; its first decision on a dropped bag is a
    pick-and-place whose grasp lies on the film (the released φ learned where the bag is), on a few drops."""
    import gymnasium as gym
    from iim_experiments.rollout import obs_to_batch
    from lerobot_policy_iim.iim.configuration_iim import IIMConfig
    from lerobot_policy_iim.iim.modeling_iim import IIMPolicy

    import iim_lerobot.envs  # noqa: F401
    from iim_lerobot.task.actions import KIND, Primitive, R

    policy = IIMPolicy(IIMConfig(baseline="iim"))
    assert policy.config.gcn_path == str(shipped_part("gcn"))
    env = gym.make("iim/PlasticBag-v0", bag="white")
    near, picks = 0, 0
    for seed in (100_000, 100_001, 100_002):
        obs, _ = env.reset(seed=seed)
        policy.reset()
        a = policy.select_action(obs_to_batch(obs))[0].numpy()
        assert np.isfinite(a).all()
        if round(float(a[KIND])) in (Primitive.P1, Primitive.P2):
            picks += 1
            world = env.unwrapped.world
            (u, v), _ = (x[0] for x in world.calibration("top").project(a[R][None]))
            mask = cv2.dilate(world.bag_mask("top").astype(np.uint8), np.ones((5, 5), np.uint8))
            inside = 0 <= int(v) < mask.shape[0] and 0 <= int(u) < mask.shape[1]
            near += bool(inside and mask[int(v), int(u)])
    env.close()
    assert picks >= 2, "the first decision on a freshly dropped bag should mostly be a pick-and-place"
    assert near >= picks - 1, f"{picks - near} of {picks} grasps off the bag in the top view (2 px margin)"
