"""``iim_vbe``: the VBE-S / VBE-T image classifiers (training on synthetic images, save / load, knot masking,
feature errors)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.utils.constants import ACTION
from lerobot_policy_iim.vbe.configuration_iim_vbe import TOP_KEY, IIMVbeConfig, side_keys
from lerobot_policy_iim.vbe.modeling_iim_vbe import IIMVbePolicy, shrink_views
from lerobot_policy_iim.vbe.processor_iim_vbe import make_iim_vbe_pre_post_processors

from iim_lerobot.task.actions import ACTION_DIM
from iim_lerobot.task.cameras import NUM_SIDE_VIEWS, SIDE_SIZE, TOP_SIZE

torch.set_num_threads(1)
V = NUM_SIDE_VIEWS
SMALL_SIDE = (40, 48)  # side images of the training tests, to stay a few seconds on one core
SMALL_CHANNELS = (16, 32, 32)
CLASS_COLOURS = np.array([[0.9, 0.15, 0.1], [0.1, 0.85, 0.2], [0.15, 0.2, 0.95]], np.float32)  # p1 p2 end


def vbe_config(view: str = "side", size: tuple[int, int] | None = None, **kw) -> IIMVbeConfig:
    size = size or (tuple(SIDE_SIZE) if view == "side" else tuple(TOP_SIZE))
    keys = side_keys(V) if view == "side" else [TOP_KEY]
    feats = {k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, *size)) for k in keys}
    return IIMVbeConfig(
        view=view,
        input_features=feats,
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        device="cpu",
        **kw,
    )


# --------------------------------------------------------------------------------- synthetic data
def synthetic_steps(
    n: int, seed: int, view: str, size: tuple[int, int]
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Images and actions (n, 19) of three kinds of step, imbalanced 45/30/25. Every image is noisy grey
    clutter; the class shows only as the colour of one blob (random place and radius) that appears in a
    random third of the side views (VBE-S) or in the top view (VBE-T)."""
    rng = np.random.default_rng(seed)
    labels = rng.choice(3, size=n, p=[0.45, 0.3, 0.25])
    nv = V if view == "side" else 1
    h, w = size
    img = rng.uniform(0.2, 0.6, (n, nv, 1, h, w)) + rng.normal(0, 0.08, (n, nv, 3, h, w))
    yy, xx = np.mgrid[0:h, 0:w]
    for i, c in enumerate(labels):
        views = rng.choice(nv, size=max(1, nv // 3), replace=False)
        for v in views:
            cy, cx = rng.uniform(0.2, 0.8) * h, rng.uniform(0.2, 0.8) * w
            r = rng.uniform(0.12, 0.2) * min(h, w)
            blob = ((yy - cy) ** 2 + (xx - cx) ** 2) <= r**2
            colour = CLASS_COLOURS[c] + rng.normal(0, 0.05, 3)
            img[i, v][:, blob] = colour[:, None] + rng.normal(0, 0.05, (3, int(blob.sum())))
    img = torch.from_numpy(np.clip(img, 0.0, 1.0).astype(np.float32))
    keys = side_keys(V) if view == "side" else [TOP_KEY]
    act = np.zeros((n, ACTION_DIM), np.float32)
    act[:, 0] = labels
    return {k: img[:, j] for j, k in enumerate(keys)}, torch.from_numpy(act)


def _rows(images: dict[str, torch.Tensor], i: torch.Tensor) -> dict[str, torch.Tensor]:
    return {k: v[i] for k, v in images.items()}


@pytest.mark.parametrize(
    ("view", "size", "resize"), [("side", SMALL_SIDE, (20, 24)), ("top", tuple(TOP_SIZE), (60, 80))]
)
def test_vbe_learns_the_category_from_images(
    view: str, size: tuple[int, int], resize: tuple[int, int]
) -> None:
    torch.manual_seed(0)
    x, a = synthetic_steps(192, 0, view, size)
    xt, at = synthetic_steps(120, 1, view, size)
    policy = IIMVbePolicy(vbe_config(view, size, resize=resize, channels=SMALL_CHANNELS))
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    policy.train()
    for _ in range(120):
        i = torch.from_numpy(rng.choice(len(a), 32, replace=False))
        loss, info = policy.forward({**_rows(x, i), ACTION: a[i]})
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert 0.0 <= info["accuracy"] <= 1.0 and info["frames"] == 32
    pred = policy.predict_proba(xt).argmax(dim=1)
    truth = at[:, 0].long()
    acc = float((pred == truth).float().mean())
    majority = float((truth == torch.mode(truth).values).float().mean())
    print(f"iim_vbe view={view}: held-out accuracy {acc:.3f} (majority class {majority:.3f}, chance 1/3)")
    assert acc >= 0.8 and acc >= majority + 0.3, (view, acc, majority)
    out = policy.select_action(_rows(xt, torch.arange(4)))
    assert out.shape == (4, 1) and out.dtype == torch.float32
    assert torch.equal(out[:, 0].long(), pred[:4])
    assert policy.predict_action_chunk(_rows(xt, torch.arange(4))).shape == (4, 1, 1)


def test_default_sizes_channel_concatenation_and_registration() -> None:
    side = IIMVbePolicy(vbe_config("side"))
    assert side.config.in_channels == 3 * V == 45 and side.config.resolved_resize == (60, 80)
    x, _ = synthetic_steps(1, 4, "side", tuple(SIDE_SIZE))
    assert side.images(x).shape == (1, 45, 60, 80)
    # channels 3j..3j+2 are side view j resized: a uniform view stays uniform after the resize
    x[side_keys(V)[7]][:] = 0.7
    torch.testing.assert_close(side.images(x)[0, 21:24], torch.full((3, 60, 80), (0.7 - 0.45) / 0.25))
    assert side.predict_proba(x).shape == (1, 3)
    # views shrunk once beforehand (iim-benchmark table1's training columns) give the model the same input,
    # also when stored as uint8 (within the 1/255 rounding)
    shrunk = {k: shrink_views(v, (60, 80)) for k, v in x.items()}
    torch.testing.assert_close(side.images(shrunk), side.images(x))
    as_u8 = {k: (v * 255).round().to(torch.uint8) for k, v in shrunk.items()}
    assert (side.images(as_u8) - side.images(x)).abs().max() <= 0.5 / 255 / 0.25 + 1e-6
    top = IIMVbePolicy(vbe_config("top"))
    xt, _ = synthetic_steps(2, 5, "top", tuple(TOP_SIZE))
    assert top.images(xt).shape == (2, 3, *TOP_SIZE)
    torch.testing.assert_close(top.predict_proba({TOP_KEY: xt[TOP_KEY][0]}).sum(dim=1), torch.ones(1))
    # image_size comes from the features; uint8 images are scaled like float ones
    small = IIMVbePolicy(vbe_config("side", (60, 80)))
    assert small.config.image_size == (60, 80)
    u8 = {k: (torch.rand(2, 3, 60, 80) * 255).round().to(torch.uint8) for k in side_keys(V)}
    as_float = {k: v.float() / 255.0 for k, v in u8.items()}
    torch.testing.assert_close(small.images(u8), small.images(as_float))
    assert get_policy_class("iim_vbe") is IIMVbePolicy


# ----------------------------------------------------------------------------------- knot frames
def test_knot_frames_do_not_count() -> None:
    torch.manual_seed(2)
    policy = IIMVbePolicy(vbe_config("side", SMALL_SIDE, resize=(20, 24), channels=SMALL_CHANNELS))
    policy.eval()  # no dropout: the two losses must match
    x, a = synthetic_steps(6, 2, "side", SMALL_SIDE)
    base, _ = policy.forward({**x, ACTION: a})
    knot_x, _ = synthetic_steps(2, 3, "side", SMALL_SIDE)
    a_knot = torch.zeros(2, ACTION_DIM)
    a_knot[:, 0] = torch.tensor([3.0, 4.0])
    mixed = {k: torch.cat([x[k], knot_x[k]]) for k in x}
    loss, info = policy.forward({**mixed, ACTION: torch.cat([a, a_knot])})
    assert info["frames"] == 6 and loss.item() == pytest.approx(base.item(), rel=1e-6)
    # only knot frames: a zero loss that still has a graph (backward works, every gradient is zero)
    policy.train()
    only, info = policy.forward({**knot_x, ACTION: a_knot})
    assert only.item() == 0.0 and only.requires_grad and info["frames"] == 0
    only.backward()
    grads = [p.grad for p in policy.parameters() if p.grad is not None]
    assert grads and all(torch.count_nonzero(g) == 0 for g in grads)


# ----------------------------------------------------------------------------------- save / load
@pytest.mark.parametrize("view", ["side", "top"])
def test_save_and_load_reproduce_outputs(tmp_path: Path, view: str) -> None:
    torch.manual_seed(1)
    size = SMALL_SIDE if view == "side" else tuple(TOP_SIZE)
    cfg = vbe_config(view, size, resize=(20, 24), channels=SMALL_CHANNELS)
    policy = IIMVbePolicy(cfg)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.1 * torch.randn_like(p))  # not the init: loading must restore trained weights
    pre, post = make_iim_vbe_pre_post_processors(cfg)
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    x, _ = synthetic_steps(5, 3, view, size)
    before = policy.predict_proba(x)
    loaded = IIMVbePolicy.from_pretrained(tmp_path)
    assert loaded.config.view == view and loaded.config.image_size == size
    assert loaded.config.resize == (20, 24) and loaded.config.channels == SMALL_CHANNELS
    assert torch.equal(loaded.predict_proba(x), before)
    pre2, post2 = make_pre_post_processors(
        loaded.config,
        pretrained_path=str(tmp_path),
        preprocessor_overrides={"device_processor": {"device": "cpu"}},
    )
    batch = pre2({k: v[0] for k, v in x.items()})
    assert torch.equal(post2(loaded.select_action(batch)), before[:1].argmax(dim=1, keepdim=True).float())


# ------------------------------------------------------------------------------------------ errors
def test_missing_or_wrong_images_are_named() -> None:
    with pytest.raises(ValueError, match=r"view='bogus'"):
        IIMVbeConfig(view="bogus")
    no_top = {"observation.images.side_00": PolicyFeature(type=FeatureType.VISUAL, shape=(3, *SIDE_SIZE))}
    with pytest.raises(ValueError, match=r"observation\.images\.top"):
        IIMVbePolicy(IIMVbeConfig(view="top", input_features=no_top, device="cpu"))
    with pytest.raises(ValueError, match=r"observation\.images\.side_01"):
        IIMVbePolicy(IIMVbeConfig(view="side", input_features=no_top, device="cpu"))
    feats = dict(vbe_config("side").input_features)
    feats[side_keys(V)[4]] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, 120, 160))
    with pytest.raises(ValueError, match=r"observation\.images\.side_04.*\(3, 120, 160\).*\(3, 240, 320\)"):
        IIMVbePolicy(IIMVbeConfig(view="side", input_features=feats, device="cpu"))

    policy = IIMVbePolicy(vbe_config("top"))
    good = torch.rand(2, 3, *TOP_SIZE)
    with pytest.raises(KeyError, match=r"observation\.images\.top"):
        policy.forward({ACTION: torch.zeros(2, ACTION_DIM)})
    with pytest.raises(KeyError, match=r"observation\.images\.top"):
        policy.predict_proba({"observation.images.side_00": good})
    with pytest.raises(ValueError, match=r"observation\.images\.top.*\(2, 3, 60, 80\)"):
        policy.predict_proba({TOP_KEY: torch.rand(2, 3, 60, 80)})
    with pytest.raises(ValueError, match=r"observation\.images\.top.*\(2, 1, 120, 160\)"):
        policy.predict_proba({TOP_KEY: torch.rand(2, 1, *TOP_SIZE)})
    bad = good.clone()
    bad[1, 0, 5, 5] = float("nan")
    with pytest.raises(ValueError, match=r"observation\.images\.top.*NaN.*rows \[1\]"):
        policy.select_action({TOP_KEY: bad})
    with pytest.raises(KeyError, match=r"action"):
        policy.forward({TOP_KEY: good})

    side = IIMVbePolicy(vbe_config("side", (60, 80)))
    x = {k: torch.rand(1, 3, 60, 80) for k in side_keys(V)}
    x[side_keys(V)[9]] = torch.rand(1, 3, 240, 320)
    with pytest.raises(ValueError, match=r"observation\.images\.side_09.*\(1, 3, 240, 320\)"):
        side.predict_proba(x)
    del x[side_keys(V)[9]]
    with pytest.raises(KeyError, match=r"observation\.images\.side_09"):
        side.predict_proba(x)
