"""``iim_gcn``: the task progress module G (normalised adjacency, training, save / load, feature errors)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION
from lerobot_policy_iim.gcn.configuration_iim_gcn import KEYPOINTS_KEY, IIMGcnConfig
from lerobot_policy_iim.gcn.modeling_iim_gcn import IIMGcnPolicy, normalized_adjacency
from lerobot_policy_iim.gcn.processor_iim_gcn import make_iim_gcn_pre_post_processors

from iim_lerobot.task.actions import ACTION_DIM
from iim_lerobot.task.cameras import SIDE_SIZE
from iim_lerobot.task.skeleton import KEYPOINT_INDEX, LEFT_RING, NUM_KEYPOINTS, RIGHT_RING, adjacency

torch.set_num_threads(1)
V = 15
VH, VW = SIDE_SIZE


def gcn_config(**kw) -> IIMGcnConfig:
    feats = {KEYPOINTS_KEY: PolicyFeature(type=FeatureType.STATE, shape=(V, NUM_KEYPOINTS, 3))}
    return IIMGcnConfig(
        input_features=feats,
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        device="cpu",
        **kw,
    )


# -------------------------------------------------------------------------------------- adjacency
def test_normalized_adjacency_by_hand_on_a_path() -> None:
    a = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=np.float32)
    # A + I has degrees 2, 3, 2
    s6 = 1 / math.sqrt(6)
    want = np.array([[1 / 2, s6, 0], [s6, 1 / 3, s6], [0, s6, 1 / 2]])
    np.testing.assert_allclose(normalized_adjacency(a).numpy(), want, rtol=1e-6)


def test_normalized_adjacency_of_the_skeleton() -> None:
    a_hat = normalized_adjacency(adjacency()).numpy()
    foot, mid = KEYPOINT_INDEX["left_ring_front_foot"], KEYPOINT_INDEX["left_ring_front_mid"]
    mouth = KEYPOINT_INDEX["mouth_centre"]
    # degrees + 1: the front foot has 2 ring neighbours and the mouth (4); the mid point 2 ring
    # neighbours (3); the mouth both front feet and the body centre (4)
    assert a_hat[foot, mid] == pytest.approx(1 / math.sqrt(4 * 3))
    assert a_hat[foot, mouth] == pytest.approx(1 / 4)
    assert a_hat[mid, mid] == pytest.approx(1 / 3)
    assert a_hat[foot, KEYPOINT_INDEX["bottom_centre"]] == 0.0
    np.testing.assert_allclose(a_hat, a_hat.T)
    with pytest.raises(ValueError, match="symmetric"):
        normalized_adjacency(np.triu(adjacency()))


# --------------------------------------------------------------------------------- synthetic data
def synthetic_steps(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Keypoints (n, 15, 19, 3) and actions (n, 19) of three separable kinds of step, imbalanced 50/30/20:
    p1 - a lying bag, handle points low in the image and barely confident; p2 - handles visible but both
    rings low; end - a standing bag, both rings high above the body and confident."""
    rng = np.random.default_rng(seed)
    labels = rng.choice(3, size=n, p=[0.5, 0.3, 0.2])
    kp = np.zeros((n, V, NUM_KEYPOINTS, 3), np.float32)
    rings = list(LEFT_RING) + list(RIGHT_RING)
    for i, c in enumerate(labels):
        x = rng.uniform(0.3, 0.7, (V, NUM_KEYPOINTS)) * VW
        y = rng.uniform(0.55, 0.75, (V, NUM_KEYPOINTS)) * VH
        conf = rng.uniform(0.6, 0.9, (V, NUM_KEYPOINTS))
        if c == 0:
            conf[:, rings] = rng.uniform(0.05, 0.4, (V, len(rings)))
        elif c == 2:
            y[:, rings] = rng.uniform(0.15, 0.35, (V, len(rings))) * VH
        kp[i] = np.stack([x, y, conf], axis=-1)
    act = np.zeros((n, ACTION_DIM), np.float32)
    act[:, 0] = labels
    return torch.from_numpy(kp), torch.from_numpy(act)


def test_gcn_beats_the_majority_class() -> None:
    torch.manual_seed(0)
    x, a = synthetic_steps(160, 0)
    xt, at = synthetic_steps(120, 1)
    policy = IIMGcnPolicy(gcn_config(hidden_dim=32, num_layers=2))
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    for _ in range(150):
        i = torch.from_numpy(rng.choice(len(x), 32, replace=False))
        loss, _ = policy.forward({KEYPOINTS_KEY: x[i], ACTION: a[i]})
        opt.zero_grad()
        loss.backward()
        opt.step()
    pred = policy.predict_proba(xt).argmax(dim=1)
    truth = at[:, 0].long()
    acc = float((pred == truth).float().mean())
    majority = float((truth == torch.mode(truth).values).float().mean())
    assert acc >= majority + 0.3 and acc > 0.9, (acc, majority)
    out = policy.select_action({KEYPOINTS_KEY: xt[:4]})
    assert out.shape == (4, 1) and out.dtype == torch.float32
    assert torch.equal(out[:, 0].long(), pred[:4])


def test_knot_frames_do_not_count_and_mean_state() -> None:
    policy = IIMGcnPolicy(gcn_config())
    policy.eval()
    x, a = synthetic_steps(6, 2)
    base, _ = policy.forward({KEYPOINTS_KEY: x, ACTION: a})
    a_knot = torch.cat([a, torch.zeros(2, ACTION_DIM)])
    a_knot[6:, 0] = torch.tensor([3.0, 4.0])
    x_knot = torch.cat([x, torch.rand(2, V, NUM_KEYPOINTS, 3) * 100])
    loss, info = policy.forward({KEYPOINTS_KEY: x_knot, ACTION: a_knot})
    assert info["frames"] == 6 and loss.item() == pytest.approx(base.item(), rel=1e-6)
    # node features: pixels normalised by the view size, then the mean over the views
    s = policy.mean_state(x[:1])
    want_x = (x[0, :, :, 0] / VW - 0.5).mean(dim=0)
    torch.testing.assert_close(s[0, :, 0], want_x)
    torch.testing.assert_close(s[0, :, 2], x[0, :, :, 2].mean(dim=0))


# ----------------------------------------------------------------------------------- save / load
def test_save_and_load_reproduce_outputs(tmp_path: Path) -> None:
    torch.manual_seed(1)
    cfg = gcn_config()
    policy = IIMGcnPolicy(cfg)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.1 * torch.randn_like(p))  # not the init: loading must restore trained weights
    pre, post = make_iim_gcn_pre_post_processors(cfg)
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    x, _ = synthetic_steps(5, 3)
    before = policy.predict_proba(x)
    loaded = IIMGcnPolicy.from_pretrained(tmp_path)
    assert loaded.config.resolved_view_size == tuple(SIDE_SIZE)
    torch.testing.assert_close(loaded.predict_proba(x), before)
    pre2, post2 = make_pre_post_processors(
        loaded.config,
        pretrained_path=str(tmp_path),
        preprocessor_overrides={"device_processor": {"device": "cpu"}},
    )
    batch = pre2({KEYPOINTS_KEY: x[0]})
    assert torch.equal(post2(loaded.select_action(batch)), before[:1].argmax(dim=1, keepdim=True).float())


# ------------------------------------------------------------------------------------------ errors
def test_missing_or_wrong_keypoints_are_named() -> None:
    no_kp = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(14,))}
    with pytest.raises(ValueError, match=r"observation\.keypoints.*iim-annotate-keypoints"):
        IIMGcnPolicy(IIMGcnConfig(input_features=no_kp, device="cpu"))
    bad = {KEYPOINTS_KEY: PolicyFeature(type=FeatureType.STATE, shape=(3, NUM_KEYPOINTS, 3))}
    with pytest.raises(ValueError, match=r"observation\.keypoints.*\(3, 19, 3\).*\(15, 19, 3\)"):
        IIMGcnPolicy(IIMGcnConfig(input_features=bad, device="cpu"))
    policy = IIMGcnPolicy(gcn_config())
    with pytest.raises(KeyError, match=r"observation\.keypoints"):
        policy.forward({ACTION: torch.zeros(2, ACTION_DIM)})
    with pytest.raises(ValueError, match=r"observation\.keypoints.*\(2, 15, 19, 2\)"):
        policy.predict_proba(torch.zeros(2, V, NUM_KEYPOINTS, 2))
    with pytest.raises(ValueError, match="NaN"):
        policy.predict_proba(torch.full((1, V, NUM_KEYPOINTS, 3), float("nan")))


def test_view_size_comes_from_the_side_images() -> None:
    feats = {
        KEYPOINTS_KEY: PolicyFeature(type=FeatureType.STATE, shape=(V, NUM_KEYPOINTS, 3)),
        "observation.images.side_00": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 60, 80)),
    }
    policy = IIMGcnPolicy(IIMGcnConfig(input_features=feats, device="cpu"))
    assert policy.config.view_size == (60, 80)
