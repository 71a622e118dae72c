"""``iim_vbe``: the paper's VBE baselines (section 4.1), an image classifier in place of the task progress
module G (``iim_gcn``), to show what the keypoint skeleton adds.

From data to loss, in the order ``forward`` runs it:

1. The images of the step, float in [0, 1] (uint8 is accepted and scaled): VBE-S (``view="side"``) reads
   the h = 15 side views ``observation.images.side_00`` ... ``side_14``, each (B, 3, 240, 320); VBE-T
   (``view="top"``) reads the top-down view ``observation.images.top`` (B, 3, 120, 160). Each is checked
   for its key, shape and finiteness (:func:`check_image`).
2. Each image is resized to ``resize`` (antialiased bilinear; VBE-S 60x80 by default, VBE-T keeps its own
   size) and the views are concatenated along the channels in view order, the paper's "channel-wise
   concatenated side view images": (B, 3h, 60, 80) for VBE-S, (B, 3, 120, 160) for VBE-T; then a fixed
   scaling (x - 0.45) / 0.25 (the normalizer is identity).
3. :class:`StageCNN`: a few 3x3 stride-2 convolution blocks with GroupNorm and ReLU, global average
   pooling, dropout and a linear layer to 3 logits: ordinary pick (p1), final pick (p2), end. No
   pretrained weights: the paper trains the baseline on the same few hundred demonstrations as G.
4. Loss: cross entropy against the demonstrated category ``action[0]`` (0 p1, 1 p2, 2 end), as for G;
   knot frames (3, 4) are masked out.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from lerobot_policy_iim.gcn.modeling_iim_gcn import category_loss
from lerobot_policy_iim.hub import IIMCardMixin
from lerobot_policy_iim.vbe.configuration_iim_vbe import CATEGORY_NAMES, IIMVbeConfig

NUM_CLASSES = len(CATEGORY_NAMES)
IMAGE_MEAN, IMAGE_STD = 0.45, 0.25  # fixed input scaling; the normalizer is identity


def _norm(c: int) -> nn.GroupNorm:
    # GroupNorm: no train / eval gap after short trainings, and inference runs batch 1.
    return nn.GroupNorm(8 if c % 8 == 0 else 1, c)


class StageCNN(nn.Module):
    """(B, C, H, W) scaled, channel-concatenated images -> (B, 3) category logits."""

    def __init__(
        self, in_channels: int, channels: tuple[int, ...] = (32, 64, 128, 128), dropout: float = 0.1
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = in_channels
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1, bias=False), _norm(c), nn.ReLU()]
            c_in = c
        self.features = nn.Sequential(*layers)
        self.dropout = nn.Dropout(dropout)
        self.classifier = nn.Linear(c_in, NUM_CLASSES)

    def forward(self, x: Tensor) -> Tensor:
        return self.classifier(self.dropout(self.features(x).mean(dim=(2, 3))))


def shrink_views(images: Tensor, size: tuple[int, int]) -> Tensor:
    """Step 2: (N, 3, H, W) float images -> (N, 3, *size), antialiased bilinear (a no-op at ``size``). The one
    resize of VBE, also used to shrink a training set once before training (``iim-benchmark table1``)."""
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    return F.interpolate(images, size=tuple(size), mode="bilinear", antialias=True, align_corners=False)


def check_image(image: Any, key: str, size: tuple[int, int], shrunk: tuple[int, int] | None = None) -> Tensor:
    """(B, 3, H, W) or (3, H, W) float [0, 1] or uint8 at ``size`` (or already at ``shrunk`` by
    :func:`shrink_views`) -> float (B, 3, H, W); errors name ``key`` and the shape."""
    if not isinstance(image, Tensor):
        raise TypeError(f"iim_vbe: '{key}' must be a torch.Tensor, got {type(image).__name__}")
    if image.ndim == 3:
        image = image.unsqueeze(0)
    sizes = {tuple(size), tuple(shrunk or size)}
    if image.ndim != 4 or image.shape[1] != 3 or tuple(image.shape[-2:]) not in sizes:
        want = " or ".join(f"(B, 3, {h}, {w})" for h, w in sorted(sizes))
        raise ValueError(
            f"iim_vbe: '{key}' must have shape {want}, got {tuple(image.shape)}; set "
            f"--policy.image_size to the recorded (height, width) if that size is intended"
        )
    if image.dtype == torch.uint8:
        image = image.float() / 255.0
    elif not image.is_floating_point():
        raise ValueError(f"iim_vbe: '{key}' must be float in [0, 1] or uint8, got dtype {image.dtype}")
    if not torch.isfinite(image).all():
        bad = (~torch.isfinite(image)).flatten(1).any(dim=1).nonzero().flatten()
        rows = sorted({int(i) for i in bad})[:5]
        raise ValueError(
            f"iim_vbe: '{key}' (shape {tuple(image.shape)}) contains NaN or infinite values "
            f"(batch rows {rows})"
        )
    return image.float()


class IIMVbePolicy(IIMCardMixin, PreTrainedPolicy):
    """VBE-S / VBE-T as a LeRobot policy: ``forward`` is the training loss; ``predict_proba`` and
    ``select_action`` classify, like G (``IIMGcnPolicy``)."""

    config_class = IIMVbeConfig
    name = "iim_vbe"

    def __init__(self, config: IIMVbeConfig, **kwargs: Any) -> None:
        # make_policy passes dataset_stats / dataset_meta: the images are scaled by fixed constants.
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = StageCNN(config.in_channels, config.channels, config.dropout)

    def get_optim_params(self) -> Any:
        return self.parameters()

    def reset(self) -> None:
        """VBE classifies each step on its own."""

    @property
    def _device(self) -> torch.device:
        return self.model.classifier.weight.device

    def images(self, batch: dict[str, Tensor]) -> Tensor:
        """Steps 1-2: the batch's images of ``config.image_keys`` -> (B, 3 * views, *resize) scaled input."""
        missing = [k for k in self.config.image_keys if k not in batch]
        if missing:
            raise KeyError(
                f"iim_vbe (view={self.config.view!r}) reads '{missing[0]}'"
                f"{f' and {len(missing) - 1} more' if len(missing) > 1 else ''}; the batch has keys "
                f"{sorted(batch)}"
            )
        size, out = self.config.resolved_image_size, self.config.resolved_resize
        imgs = [check_image(batch[k], k, size, out) for k in self.config.image_keys]
        n = {k: int(im.shape[0]) for k, im in zip(self.config.image_keys, imgs, strict=True)}
        if len(set(n.values())) != 1:
            raise ValueError(f"iim_vbe: the image batches differ in size: {n}")
        x = torch.stack(imgs, dim=1).to(self._device)  # (B, V, 3, H, W)
        b, v = x.shape[:2]
        x = shrink_views(x.flatten(0, 1), out).reshape(b, v * 3, *out)
        return (x - IMAGE_MEAN) / IMAGE_STD

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        if ACTION not in batch:
            raise KeyError(
                f"iim_vbe trains on '{ACTION}' (its [0] is the category); batch has {sorted(batch)}"
            )
        logits = self.model(self.images(batch))
        return category_loss(logits, batch[ACTION], reduction)

    @torch.no_grad()
    def predict_proba(self, batch: dict[str, Tensor]) -> Tensor:
        """The batch's images (``config.image_keys``) -> (B, 3) probabilities of p1, p2, end (eval mode)."""
        x = self.images(batch)
        was = self.training
        self.eval()
        try:
            return F.softmax(self.model(x), dim=1)
        finally:
            self.train(was)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """The category as the classifier's "action": (B, 1) float, 0 p1, 1 p2, 2 end (the value of
        ``action[0]``). Like G it moves nothing itself; the IIM loop turns it into a primitive with φ."""
        return self.predict_proba(batch).argmax(dim=1, keepdim=True).float()

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        return self.select_action(batch).unsqueeze(1)
