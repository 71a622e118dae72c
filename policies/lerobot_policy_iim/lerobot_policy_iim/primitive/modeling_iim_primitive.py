"""``iim_primitive``: the learned knot primitives (paper, section 3.4) in plain torch.

From data to loss, in the order ``forward`` runs it:

1. The frame's kind ``action[0]`` picks the network and the image: knot action 1 (kind 3) reads the right
   wrist image ``observation.images.wrist_right``, knot action 2 (kind 4) the left one. Frames of other
   kinds are dropped before any image is processed (they have no knot goal). In training each image's
   colours are jittered (``color_jitter``): the goal is in the handle's shape, not in the bag's colours.
2. Each network is a 4-layer CNN (3x3 convolutions, stride 2, 32-64-128-256 channels, GroupNorm, ReLU).
3. Readout: a spatial soft-argmax per channel (the expected image position of each feature) and the
   channel means, then a 256-unit hidden layer and 3 outputs. Position features, because where the
   handle hangs in the wrist view is what moves the goal; flattening the map instead would cost ~5 M
   weights for a hundred demonstrations, and average pooling alone throws the position away.
4. goal = the action's ``goal_prior`` (its mean demonstrated goal) + ``goal_scale`` * output (the last
   layer starts at zero: the prior).
5. Loss: Huber on (goal - demonstrated goal ``action[10:13]``) / ``goal_scale``, summed over x, y, z and
   averaged over the knot frames of the batch (the paper's Huber loss; quadratic within 2 cm, linear
   beyond, so a few odd hangs do not dominate).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from iim_lerobot.task.actions import ACTION_DIM, GOAL, KIND, WORKSPACE_HIGH, WORKSPACE_LOW, Primitive
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor, nn
from torchvision.transforms.v2 import ColorJitter

from lerobot_policy_iim.hub import IIMCardMixin
from lerobot_policy_iim.primitive.configuration_iim_primitive import IIMPrimitiveConfig

IMAGE_MEAN, IMAGE_STD = 0.45, 0.25  # fixed input scaling; the normalizer is identity
KNOT_ACTIONS = (Primitive.KNOT1, Primitive.KNOT2)


def _norm(c: int) -> nn.GroupNorm:
    # GroupNorm: no train / eval gap after short trainings, and inference runs batch 1.
    return nn.GroupNorm(4 if c % 4 == 0 else 1, c)


class KnotCNN(nn.Module):
    """(N, 3, H, W) scaled wrist images -> (N, 3) offsets of the goal from the prior, in goal_scale units."""

    def __init__(self, channels: tuple[int, ...] = (32, 64, 128, 256), hidden_dim: int = 256):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1, bias=False), _norm(c), nn.ReLU()]
            c_in = c
        self.features = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Linear(3 * c_in, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, 3))
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    @staticmethod
    def soft_argmax(f: Tensor) -> Tensor:
        """(N, C, h, w) -> (N, 2C): per channel the softmax-weighted mean (x, y) in [-1, 1]."""
        n, c, h, w = f.shape
        p = F.softmax(f.flatten(2), dim=-1).view(n, c, h, w)
        xs = torch.linspace(-1, 1, w, device=f.device, dtype=f.dtype)
        ys = torch.linspace(-1, 1, h, device=f.device, dtype=f.dtype)
        return torch.cat([(p.sum(2) * xs).sum(-1), (p.sum(3) * ys).sum(-1)], dim=1)

    def forward(self, x: Tensor) -> Tensor:
        f = self.features(x)
        return self.head(torch.cat([self.soft_argmax(f), f.mean(dim=(2, 3))], dim=1))


def mean_knot_goals(actions: Any) -> tuple[float, ...]:
    """``goal_prior`` from demonstrations: the mean goal ``action[10:13]`` of the knot action 1 frames and of
    the knot action 2 frames of (N, 19) actions; an action without frames keeps the default prior."""
    import numpy as np

    from lerobot_policy_iim.primitive.configuration_iim_primitive import SIM_MEAN_KNOT_GOALS

    a = np.asarray(actions, dtype=np.float64)
    kind = np.round(a[:, KIND]).astype(int)
    out = list(SIM_MEAN_KNOT_GOALS)
    for j, prim in enumerate(KNOT_ACTIONS):
        sel = kind == int(prim)
        if sel.any():
            out[3 * j : 3 * j + 3] = a[sel][:, GOAL].mean(axis=0).round(4).tolist()
    return tuple(float(v) for v in out)


def check_wrist_images(images: Any, key: str, size: tuple[int, int]) -> Tensor:
    """(B, 3, H, W) or (3, H, W) float [0, 1] or uint8 at ``size`` -> float (B, 3, H, W); errors name
    ``key``."""
    if not isinstance(images, Tensor):
        raise TypeError(f"iim_primitive: '{key}' must be a torch.Tensor, got {type(images).__name__}")
    if images.ndim == 3:
        images = images.unsqueeze(0)
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"iim_primitive: '{key}' must have shape (B, 3, H, W), got {tuple(images.shape)}")
    if tuple(images.shape[-2:]) != tuple(size):
        raise ValueError(
            f"iim_primitive: '{key}' is {tuple(images.shape[-2:])} (height, width); the model was built for "
            f"{tuple(size)} (policy.image_size)"
        )
    if images.dtype == torch.uint8:
        images = images.float() / 255.0
    elif not images.is_floating_point():
        raise ValueError(f"iim_primitive: '{key}' must be float in [0, 1] or uint8, got dtype {images.dtype}")
    if not torch.isfinite(images).all():
        raise ValueError(f"iim_primitive: '{key}' contains NaN or infinite values")
    return images.float()


class IIMPrimitivePolicy(IIMCardMixin, PreTrainedPolicy):
    """Both knot networks as one LeRobot policy: ``forward`` is the training loss, ``predict_goal`` the
    regression, ``select_action`` the knot action vector."""

    config_class = IIMPrimitiveConfig
    name = "iim_primitive"

    def __init__(self, config: IIMPrimitiveConfig, **kwargs: Any) -> None:
        # make_policy passes dataset_stats / dataset_meta: the goals are regressed in metres from the prior.
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.nets = nn.ModuleList(KnotCNN(config.channels, config.hidden_dim) for _ in KNOT_ACTIONS)
        prior = torch.tensor(config.goal_prior, dtype=torch.float32).view(len(KNOT_ACTIONS), 3)
        self.register_buffer("prior", prior, persistent=False)
        self._next = 0  # select_action without knot_action: knot action 1 first, then 2 (the knot's order)
        s = config.color_jitter
        self._jitter = ColorJitter(brightness=s, contrast=s, saturation=s, hue=s / 4) if s > 0 else None

    def get_optim_params(self) -> Any:
        return self.parameters()

    def reset(self) -> None:
        """A new episode's knot starts with action 1."""
        self._next = 0

    def _keys(self) -> tuple[str, str]:
        return self.config.right_key, self.config.left_key

    def _goal(self, j: int, images: Tensor) -> Tensor:
        """Steps 2-4 for knot action j + 1: (N, 3, H, W) [0, 1] -> (N, 3) goals in metres."""
        x = (images.to(self.prior.device) - IMAGE_MEAN) / IMAGE_STD
        return self.prior[j] + self.config.goal_scale * self.nets[j](x)

    def _augment(self, images: Tensor) -> Tensor:
        if not (self.training and self._jitter is not None):
            return images
        return torch.stack([self._jitter(im) for im in images])  # one draw per image, not one per batch

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        if ACTION not in batch:
            raise KeyError(
                f"iim_primitive trains on '{ACTION}' (kind and knot goal); batch has {sorted(batch)}"
            )
        action = batch[ACTION]
        if action.ndim != 2 or action.shape[1] != ACTION_DIM:
            raise ValueError(
                f"iim_primitive: '{ACTION}' must be (B, {ACTION_DIM}), got {tuple(action.shape)}"
            )
        action = action.to(self.prior.device).float()
        kind = torch.round(action[:, KIND]).long()
        per_frame = torch.zeros(action.shape[0], device=action.device)
        info: dict[str, float] = {}
        used = []
        for j, (key, prim) in enumerate(zip(self._keys(), KNOT_ACTIONS, strict=True)):
            sel = kind == int(prim)
            if not sel.any():
                continue
            if key not in batch:
                raise KeyError(
                    f"iim_primitive: knot action {j + 1} frames need '{key}'; batch has {sorted(batch)}"
                )
            images = check_wrist_images(batch[key], key, self.config.image_size)[sel.to(batch[key].device)]
            goal = self._goal(j, self._augment(images))
            target = action[sel][:, GOAL]
            loss_j = F.huber_loss(goal / self.config.goal_scale, target / self.config.goal_scale,
                                  delta=self.config.huber_delta, reduction="none").sum(dim=1)  # fmt: skip
            per_frame = per_frame.index_put((sel.nonzero().flatten(),), loss_j)
            used.append(sel)
            info[f"err_cm_{j + 1}"] = float((goal.detach() - target).norm(dim=1).mean() * 100)
        if reduction == "none":
            return per_frame, info
        mask = torch.stack(used).any(dim=0) if used else torch.zeros_like(kind, dtype=torch.bool)
        info["knot_frames"] = float(mask.sum())
        if not mask.any():
            # no knot frame in this batch: a zero that still touches every weight, so backward() works
            return sum(p.sum() for p in self.parameters()) * 0.0, info
        return per_frame[mask].mean(), info

    @torch.no_grad()
    def predict_goal(self, images: Tensor, knot_action: int | Primitive) -> Tensor:
        """(B, 3, H, W) or (3, H, W) wrist images -> (B, 3) goals (m) of knot action 1 (kind 3, right wrist
        image) or 2 (kind 4, left wrist image). Eval mode whatever the module's mode."""
        j = self._index(knot_action)
        images = check_wrist_images(images, self._keys()[j], self.config.image_size)
        was = self.training
        self.eval()
        try:
            return self._goal(j, images)
        finally:
            self.train(was)

    @staticmethod
    def _index(knot_action: int | Primitive) -> int:
        k = int(knot_action)
        if k not in (int(p) for p in KNOT_ACTIONS):
            raise ValueError(
                f"iim_primitive: knot_action must be {int(Primitive.KNOT1)} or {int(Primitive.KNOT2)}, "
                f"got {k}"
            )
        return k - int(Primitive.KNOT1)

    @torch.no_grad()
    def select_action(
        self, batch: dict[str, Tensor], knot_action: int | None = None, **kwargs: Any
    ) -> Tensor:
        """(B, 19) knot actions: kind 3 or 4 and the goal. Without ``knot_action`` the policy alternates,
        action 1 after ``reset()`` and action 2 next, the knot's fixed order."""
        j = self._next if knot_action is None else self._index(knot_action)
        key = self._keys()[j]
        if key not in batch:
            raise KeyError(f"iim_primitive: knot action {j + 1} reads '{key}'; batch has {sorted(batch)}")
        goal = self.predict_goal(batch[key], KNOT_ACTIONS[j])
        out = torch.zeros(goal.shape[0], ACTION_DIM, device=goal.device)
        out[:, KIND] = float(KNOT_ACTIONS[j])
        # the env refuses goals outside the workspace box: an extrapolating network is held at its edge
        lo = torch.as_tensor(WORKSPACE_LOW, dtype=goal.dtype, device=goal.device)
        hi = torch.as_tensor(WORKSPACE_HIGH, dtype=goal.dtype, device=goal.device)
        out[:, GOAL] = torch.maximum(torch.minimum(goal, hi), lo)
        if knot_action is None:
            self._next = 1 - j
        return out

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        return self.select_action(batch, **kwargs).unsqueeze(1)
