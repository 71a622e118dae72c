"""``iim_primitive``: knot goal regression (training vs the mean-goal baseline, masking, save / load,
errors)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION
from lerobot_policy_iim.primitive.configuration_iim_primitive import (
    WRIST_LEFT_KEY,
    WRIST_RIGHT_KEY,
    IIMPrimitiveConfig,
)
from lerobot_policy_iim.primitive.modeling_iim_primitive import IIMPrimitivePolicy, mean_knot_goals
from lerobot_policy_iim.primitive.processor_iim_primitive import make_iim_primitive_pre_post_processors

from iim_lerobot.task.actions import ACTION_DIM, GOAL, Primitive

torch.set_num_threads(1)
SIZE = (48, 64)


def prim_config(size=SIZE, **kw) -> IIMPrimitiveConfig:
    feats = {
        k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, *size)) for k in (WRIST_RIGHT_KEY, WRIST_LEFT_KEY)
    }
    return IIMPrimitiveConfig(
        input_features=feats,
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        image_size=size,
        device="cpu",
        **kw,
    )


def knot_frames(n: int, seed: int) -> dict[str, torch.Tensor]:
    """Wrist images with a handle-coloured blob whose image position fixes the goal (a different linear map
    per knot action), mixed with frames of other kinds whose goal fields hold garbage."""
    rng = np.random.default_rng(seed)
    h, w = SIZE
    right = np.zeros((n, 3, h, w), np.float32)
    left = np.zeros((n, 3, h, w), np.float32)
    act = np.zeros((n, ACTION_DIM), np.float32)
    kinds = rng.choice(
        [int(Primitive.KNOT1), int(Primitive.KNOT2), int(Primitive.P1)], size=n, p=[0.4, 0.4, 0.2]
    )
    for i, kind in enumerate(kinds):
        u, v = rng.uniform(0.15, 0.85) * w, rng.uniform(0.15, 0.85) * h
        imgs = []
        for _ in range(2):
            img = np.full((h, w, 3), 0.3, np.float32) + rng.normal(0, 0.02, (h, w, 3)).astype(np.float32)
            imgs.append(img)
        target = imgs[0] if kind != int(Primitive.KNOT2) else imgs[1]
        cv2.circle(target, (int(u), int(v)), 4, (0.9, 0.2, 0.2), -1)
        right[i], left[i] = imgs[0].transpose(2, 0, 1), imgs[1].transpose(2, 0, 1)
        act[i, 0] = kind
        if kind == int(Primitive.KNOT1):
            act[i, GOAL] = (0.15 * (u / w - 0.5), 0.05 + 0.1 * (v / h - 0.5), 0.30 + 0.05 * (u / w))
        elif kind == int(Primitive.KNOT2):
            act[i, GOAL] = (-0.02 + 0.1 * (v / h - 0.5), 0.15 * (u / w - 0.5), 0.38 - 0.05 * (v / h))
        else:
            act[i, GOAL] = rng.uniform(-5, 5, 3)  # nonsense: must not reach the loss
    return {WRIST_RIGHT_KEY: torch.from_numpy(right), WRIST_LEFT_KEY: torch.from_numpy(left),
            ACTION: torch.from_numpy(act)}  # fmt: skip


def test_loss_decreases_and_beats_the_mean_goal_baseline() -> None:
    torch.manual_seed(0)
    train, test = knot_frames(160, 0), knot_frames(80, 1)
    policy = IIMPrimitivePolicy(prim_config(goal_prior=mean_knot_goals(train[ACTION].numpy())))
    opt = torch.optim.Adam(policy.parameters(), lr=2e-3)
    rng = np.random.default_rng(0)
    losses = []
    for _ in range(120):
        i = torch.from_numpy(rng.choice(160, 16, replace=False))
        loss, _ = policy.forward({k: v[i] for k, v in train.items()})
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-20:]) < 0.3 * np.mean(losses[:5]), (losses[:5], losses[-20:])
    for kind, key in ((Primitive.KNOT1, WRIST_RIGHT_KEY), (Primitive.KNOT2, WRIST_LEFT_KEY)):
        tr = train[ACTION][:, 0] == int(kind)
        te = test[ACTION][:, 0] == int(kind)
        mean_goal = train[ACTION][tr][:, GOAL].mean(dim=0)
        truth = test[ACTION][te][:, GOAL]
        baseline = (truth - mean_goal).norm(dim=1).mean()
        err = (policy.predict_goal(test[key][te], kind) - truth).norm(dim=1).mean()
        assert err < 0.5 * baseline, (kind, float(err), float(baseline))


def test_the_prior_is_each_actions_mean_goal() -> None:
    batch = knot_frames(40, 3)
    prior = mean_knot_goals(batch[ACTION].numpy())
    kinds = batch[ACTION][:, 0]
    for j, kind in enumerate((Primitive.KNOT1, Primitive.KNOT2)):
        want = batch[ACTION][kinds == int(kind)][:, GOAL].double().mean(dim=0).numpy()
        assert np.allclose(prior[3 * j : 3 * j + 3], want, atol=1e-4)  # other kinds' garbage left out
    assert abs(prior[0] - prior[3]) > 0.01 or abs(prior[2] - prior[5]) > 0.01  # two different means
    policy = IIMPrimitivePolicy(prim_config(goal_prior=prior))
    for j, (kind, key) in enumerate(((Primitive.KNOT1, WRIST_RIGHT_KEY), (Primitive.KNOT2, WRIST_LEFT_KEY))):
        out = policy.predict_goal(batch[key][:5], kind)  # untrained: the last layer is zero
        assert torch.allclose(out, torch.tensor(prior[3 * j : 3 * j + 3]).float().expand(5, 3), atol=1e-6)
    assert IIMPrimitiveConfig(goal_prior=(0.1, 0.2, 0.3)).goal_prior == (0.1, 0.2, 0.3) * 2
    with pytest.raises(ValueError, match=r"goal_prior"):
        IIMPrimitiveConfig(goal_prior=(0.1, 0.2))


def test_other_kinds_are_masked_out_of_the_loss() -> None:
    policy = IIMPrimitivePolicy(prim_config())
    batch = knot_frames(12, 2)
    knot = (batch[ACTION][:, 0] >= 3).nonzero().flatten()
    only_knot, _ = policy.forward({k: v[knot] for k, v in batch.items()})
    loss, info = policy.forward(batch)
    assert info["knot_frames"] == len(knot) < 12
    assert loss.item() == pytest.approx(only_knot.item(), rel=1e-5)
    p1 = {k: v[:3].clone() for k, v in batch.items()}
    p1[ACTION][:, 0] = float(Primitive.P1)
    zero, _ = policy.forward(p1)
    zero.backward()  # a batch without knot frames still back-propagates (zero gradient)
    assert zero.item() == 0.0


def test_select_action_alternates_knot_actions_and_save_load(tmp_path: Path) -> None:
    torch.manual_seed(3)
    cfg = prim_config()
    policy = IIMPrimitivePolicy(cfg)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    batch = knot_frames(3, 4)
    obs = {WRIST_RIGHT_KEY: batch[WRIST_RIGHT_KEY], WRIST_LEFT_KEY: batch[WRIST_LEFT_KEY]}
    a1, a2 = policy.select_action(obs), policy.select_action(obs)
    assert a1.shape == (3, ACTION_DIM) and torch.all(a1[:, 0] == 3) and torch.all(a2[:, 0] == 4)
    torch.testing.assert_close(a1[:, GOAL], policy.predict_goal(obs[WRIST_RIGHT_KEY], Primitive.KNOT1))
    torch.testing.assert_close(a2[:, GOAL], policy.predict_goal(obs[WRIST_LEFT_KEY], Primitive.KNOT2))
    policy.reset()
    assert torch.all(policy.select_action(obs)[:, 0] == 3)

    pre, post = make_iim_primitive_pre_post_processors(cfg)
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    loaded = IIMPrimitivePolicy.from_pretrained(tmp_path)
    assert loaded.config.channels == (32, 64, 128, 256) and loaded.config.hidden_dim == 256
    torch.testing.assert_close(loaded.select_action(obs, knot_action=4), a2)
    pre2, post2 = make_pre_post_processors(
        loaded.config,
        pretrained_path=str(tmp_path),
        preprocessor_overrides={"device_processor": {"device": "cpu"}},
    )
    out = post2(loaded.select_action(pre2({k: v[0] for k, v in obs.items()}), knot_action=3))
    torch.testing.assert_close(out, a1[:1])


def test_missing_or_wrong_wrist_images_are_named() -> None:
    only_right = {WRIST_RIGHT_KEY: PolicyFeature(type=FeatureType.VISUAL, shape=(3, *SIZE))}
    with pytest.raises(ValueError, match=r"observation\.images\.wrist_left"):
        IIMPrimitivePolicy(IIMPrimitiveConfig(input_features=only_right, image_size=SIZE, device="cpu"))
    with pytest.raises(ValueError, match=r"observation\.images\.wrist_right.*\(3, 48, 64\).*\(3, 120, 160\)"):
        IIMPrimitivePolicy(_default_size_with(SIZE))
    policy = IIMPrimitivePolicy(prim_config())
    batch = knot_frames(4, 5)
    batch[ACTION][:, 0] = float(Primitive.KNOT2)
    del batch[WRIST_LEFT_KEY]
    with pytest.raises(KeyError, match=r"observation\.images\.wrist_left"):
        policy.forward(batch)
    with pytest.raises(ValueError, match=r"observation\.images\.wrist_right.*\(24, 32\)"):
        policy.predict_goal(torch.zeros(1, 3, 24, 32), Primitive.KNOT1)
    with pytest.raises(ValueError, match="knot_action must be 3 or 4"):
        policy.predict_goal(torch.zeros(1, 3, *SIZE), 1)


def _default_size_with(size: tuple[int, int]) -> IIMPrimitiveConfig:
    """A config at the default 120 x 160 size whose dataset recorded ``size`` wrist images."""
    feats = {
        k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, *size)) for k in (WRIST_RIGHT_KEY, WRIST_LEFT_KEY)
    }
    return IIMPrimitiveConfig(input_features=feats, device="cpu")


def test_color_jitter_changes_colours_per_image_in_training_only() -> None:
    """The augmentation recolours each training image on its own draw and leaves the geometry (where the
    blob, the handle, lies) alone; eval and an unaugmented config see the images unchanged."""
    torch.manual_seed(0)
    batch = knot_frames(8, 4)
    first = int((batch[ACTION][:, 0] != int(Primitive.KNOT2)).nonzero()[0])  # its right image has the blob
    images = batch[WRIST_RIGHT_KEY][first : first + 1].expand(6, -1, -1, -1).clone()  # six copies
    policy = IIMPrimitivePolicy(prim_config(color_jitter=0.4)).train()
    out = policy._augment(images)
    means = out.mean(dim=(2, 3))
    assert (means.max(dim=0).values - means.min(dim=0).values).max() > 0.02, means  # different draws
    blob = (images[0] - images[0].mean(dim=(1, 2), keepdim=True)).abs().sum(dim=0) > 0.5
    for im in out:
        moved = (im - im.mean(dim=(1, 2), keepdim=True)).abs().sum(dim=0)
        assert moved[blob].mean() > 2 * moved[~blob].mean()  # the blob is still where it was
    assert torch.equal(policy.eval()._augment(images), images)
    assert torch.equal(IIMPrimitivePolicy(prim_config(color_jitter=0.0)).train()._augment(images), images)
    with pytest.raises(ValueError, match="color_jitter"):
        prim_config(color_jitter=1.5)
