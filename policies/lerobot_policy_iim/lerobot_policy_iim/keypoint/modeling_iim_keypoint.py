"""``iim_keypoint``: the paper's keypoint detector f, RLE regression (Li et al., ICCV 2021) in plain torch.

The network regresses, per keypoint k, a mean mu_k and a scale sigma_k (both in image units: x / width
- 0.5, y / height - 0.5) from a torchvision ResNet trunk (``weights=None``). Training maximises RLE's
residual log-likelihood: with the normalised residual r = (x - mu) / sigma,

    -log P(x | I) = log sigma - log Q(r) - log G(r)

where Q is a fixed Laplace density (the base term of the residual formulation) and G is a RealNVP flow
(6 coupling layers on the 2-D residual, 64-unit MLPs, tanh on the scale nets, a standard normal latent)
that learns how the true residual departs from Q. The flow is only needed for the loss: at inference the
keypoint is mu and its confidence 1 - mean(sigma_x, sigma_y), as in RLE.

Top-down (``top_down``, the default): the network sees the bag's box cut out of the image
(``crop_windows`` then ``crop_images``, torchvision's ``roi_align``), and its outputs map back to the
image's pixels (``from_window``). The box is PBPose's ``observation.bbox`` in training, the side views'
segmentation at run time (``boxes_of_views``), or the caller's.

What a LeRobot user calls::

    policy = IIMKeypointPolicy.from_pretrained("outputs/train/.../checkpoints/last/pretrained_model")
    xy, conf = policy.predict_keypoints(images)  # (B, 3, H, W) float [0, 1] / uint8 -> (B, 19, 2) px, (B, 19)
    xy, conf = policy.predict_keypoints(images, boxes)  # with the bag's boxes (B, 4) x, y, w, h px
    out = policy.select_action({"observation.image": images})  # (B, 19, 3): x, y, confidence
    out = policy.select_action({"observation.images.side_00": ..., ...})  # 15 side views: (B, 15, 19, 3)
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
import torchvision
from iim_lerobot.perception.pbpose.labels import bbox_from
from iim_lerobot.perception.segmentation import segment_side_views
from iim_lerobot.task.skeleton import NUM_KEYPOINTS
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor, nn

from lerobot_policy_iim.hub import IIMCardMixin
from lerobot_policy_iim.keypoint.configuration_iim_keypoint import BBOX_KEY, KEYPOINTS_KEY, IIMKeypointConfig

LAPLACE_B = 1.0 / math.sqrt(2.0)  # unit-variance Laplace: Q(r) = exp(-|r| / b) / (2 b) per coordinate
IMAGE_MEAN, IMAGE_STD = 0.45, 0.25  # fixed input scaling: the normalizer is identity (any dataset works)
MIN_SIGMA = 1e-4
MIN_WINDOW_PX = 8.0  # the smallest crop: an empty box (nothing segmented) still gives a finite window


# ------------------------------------------------------------------------------------ RealNVP flow
def _mlp(hidden: int, tanh: bool) -> nn.Sequential:
    layers: list[nn.Module] = [
        nn.Linear(2, hidden),
        nn.LeakyReLU(),
        nn.Linear(hidden, hidden),
        nn.LeakyReLU(),
    ]
    layers.append(nn.Linear(hidden, 2))
    if tanh:
        layers.append(nn.Tanh())  # bounded log-scales keep the coupling well conditioned
    return nn.Sequential(*layers)


class RealNVP(nn.Module):
    """Density of 2-D points (Dinh et al., 2017). Each coupling layer keeps the coordinate selected by its
    mask and transforms the other one, z_j = (x_j - t(x_keep)) * exp(-s(x_keep)), alternating masks, so
    the Jacobian is triangular with log-determinant -sum(s). log p(x) = log N(z; 0, I) + sum log|det|."""

    def __init__(self, layers: int = 6, hidden: int = 64):
        super().__init__()
        masks = torch.tensor([[0.0, 1.0] if i % 2 == 0 else [1.0, 0.0] for i in range(layers)])
        self.register_buffer("masks", masks)
        self.s = nn.ModuleList(_mlp(hidden, tanh=True) for _ in range(layers))
        self.t = nn.ModuleList(_mlp(hidden, tanh=False) for _ in range(layers))

    def to_latent(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(N, 2) points -> (N, 2) latents and (N,) log|det dz/dx|."""
        log_det = torch.zeros(x.shape[0], device=x.device, dtype=x.dtype)
        z = x
        for mask, s_net, t_net in zip(self.masks, self.s, self.t, strict=True):
            kept = z * mask
            s = s_net(kept) * (1 - mask)
            t = t_net(kept) * (1 - mask)
            z = kept + (1 - mask) * (z - t) * torch.exp(-s)
            log_det = log_det - s.sum(dim=1)
        return z, log_det

    def log_prob(self, x: Tensor) -> Tensor:
        """(N, 2) -> (N,) log-density."""
        z, log_det = self.to_latent(x)
        return -0.5 * (z**2).sum(dim=1) - math.log(2 * math.pi) + log_det


def rle_nll(mu: Tensor, sigma: Tensor, target: Tensor, flow: RealNVP) -> Tensor:
    """Per-keypoint negative residual log-likelihood (B, K) of targets (B, K, 2) under (mu, sigma)."""
    r = (target - mu) / sigma
    log_g = flow.log_prob(r.reshape(-1, 2)).reshape(r.shape[:-1])
    log_q = (-torch.abs(r) / LAPLACE_B - math.log(2 * LAPLACE_B)).sum(dim=-1)
    return torch.log(sigma).sum(dim=-1) - log_q - log_g


# ----------------------------------------------------------------------------------------- network
class Trunk(nn.Module):
    """A torchvision ResNet (randomly initialised) without its pooling and classifier; returns the stride-4
    (layer1), stride-8 (layer2) and stride-32 (layer4) feature maps."""

    def __init__(self, name: str):
        super().__init__()
        if name == "resnet10":
            net = torchvision.models.resnet.ResNet(torchvision.models.resnet.BasicBlock, [1, 1, 1, 1])
        else:
            net = getattr(torchvision.models, name)(weights=None)
        # The stem is split after layer1 so the stride-4 map is there to read; the modules (and a
        # checkpoint's keys) are the same ones in the same order.
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2)
        self.deep = nn.Sequential(net.layer3, net.layer4)
        with torch.no_grad():
            f4 = self.stem[:5](torch.zeros(1, 3, 64, 64))
        self.c4, self.c8, self.c32 = int(f4.shape[1]), int(self.stem[5](f4).shape[1]), int(net.fc.in_features)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        f4 = self.stem[:5](x)
        f8 = self.stem[5](f4)
        return f4, f8, self.deep(f8)


def _conv_bn(cin: int, cout: int, k: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(True)
    )


class KeypointNet(nn.Module):
    """ResNet trunk -> per keypoint a mean mu and a scale sigma, in image units.

    ``head="integral"`` (default): the stride-32 features, upsampled onto the stride-8 ones (one lateral
    step of a feature pyramid), give one score map per keypoint and mu is its soft-argmax, the expected
    pixel under the softmax of the map (integral regression, Sun et al. 2018). It is still a regression:
    mu is a coordinate and the loss is on coordinates; but a map is translation-equivariant, and from
    random weights it learned faster here (PBPose test PCK@0.05 0.13 / 0.14 for RLE / L1 after 250 steps,
    against 0.11 / 0.11 with the fully connected mean). ``head="fc"``: mu from a linear layer over the
    flattened stride-32 map (RLE's own head, which pools the map first). Either way sigma comes from a
    linear layer over the flattened stride-32 map, through a sigmoid.
    """

    def __init__(self, config: IIMKeypointConfig):
        super().__init__()
        self.config = config
        k, d = config.num_keypoints, config.head_channels
        self.trunk = Trunk(config.backbone)
        self.reduce = _conv_bn(self.trunk.c32, d, 1)
        with torch.no_grad():
            f4, f8, f32 = self.trunk(torch.zeros(1, 3, *config.input_size))
        flat = d * f32.shape[-2] * f32.shape[-1]
        if config.head == "integral":
            self.lateral = _conv_bn(self.trunk.c8, d, 1)
            if config.head_stride == 4:
                self.lateral4 = _conv_bn(self.trunk.c4, d, 1)
            self.fuse = _conv_bn(d, d, 3)
            self.score = nn.Conv2d(d, k, 1)
            h, w = (f4 if config.head_stride == 4 else f8).shape[-2:]
            # pixel-centre coordinates of the map cells in image units ([-0.5, 0.5] across the image)
            self.register_buffer("grid_x", (torch.arange(w) + 0.5) / w - 0.5, persistent=False)
            self.register_buffer("grid_y", (torch.arange(h) + 0.5) / h - 0.5, persistent=False)
        else:
            self.fc_mu = nn.Linear(flat, 2 * k)
            nn.init.zeros_(self.fc_mu.weight)
            nn.init.zeros_(self.fc_mu.bias)  # start at the image centre
        self.fc_sigma = nn.Linear(flat, 2 * k)
        # Start with sigma ~0.1 of the image (about the keypoints' spread round their mean), not sigmoid(0)
        # = 0.5: the mean's gradient scales with 1 / sigma, and a huge initial sigma stalls it.
        nn.init.constant_(self.fc_sigma.bias, math.log(0.1 / 0.9))
        self.flow = RealNVP(config.flow_layers, config.flow_hidden)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(B, 3, h, w) scaled images at ``input_size`` -> mu, sigma (B, K, 2) in image units."""
        k = self.config.num_keypoints
        f4, f8, f32 = self.trunk(x)
        r32 = self.reduce(f32)
        if self.config.head == "integral":
            up = F.interpolate(r32, size=f8.shape[-2:], mode="bilinear", align_corners=False)
            top = self.lateral(f8) + up
            if self.config.head_stride == 4:
                top = self.lateral4(f4) + F.interpolate(top, size=f4.shape[-2:], mode="bilinear",
                                                        align_corners=False)  # fmt: skip
            logits = self.score(self.fuse(top))  # (B, K, h, w)
            prob = torch.softmax(logits.flatten(2), dim=-1).view_as(logits)
            mu = torch.stack([(prob.sum(2) * self.grid_x).sum(-1), (prob.sum(3) * self.grid_y).sum(-1)], -1)
        else:
            mu = self.fc_mu(r32.flatten(1)).view(-1, k, 2)
        sigma = torch.sigmoid(self.fc_sigma(r32.flatten(1))).view(-1, k, 2) + MIN_SIGMA
        return mu, sigma


# ------------------------------------------------------------------------------------ top-down crop
def crop_windows(boxes: Tensor, input_size: tuple[int, int], margin: float) -> Tensor:
    """(B, 4) COCO boxes x, y, width, height -> (B, 4) crop windows x0, y0, x1, y1 in continuous pixels
    (pixel i spans [i, i + 1)): the box grown by ``margin`` of its size on each side, then widened to the
    input's aspect ratio about its centre, never below ``MIN_WINDOW_PX``."""
    x, y, w, h = boxes.float().unbind(-1)
    cx, cy = x + 0.5 * w, y + 0.5 * h
    aspect = input_size[1] / input_size[0]
    bw = (w * (1 + 2 * margin)).clamp_min(MIN_WINDOW_PX)
    bh = (h * (1 + 2 * margin)).clamp_min(MIN_WINDOW_PX)
    bw = torch.maximum(bw, bh * aspect)
    bh = bw / aspect
    return torch.stack([cx - 0.5 * bw, cy - 0.5 * bh, cx + 0.5 * bw, cy + 0.5 * bh], dim=-1)


def crop_images(images: Tensor, windows: Tensor, size: tuple[int, int]) -> Tensor:
    """Each image's window resampled to ``size`` (h, w) by ``roi_align`` (each output pixel the mean of
    the input under it, so a large box is shrunk without aliasing; outside the image reads 0)."""
    idx = torch.arange(images.shape[0], device=images.device, dtype=images.dtype)[:, None]
    rois = torch.cat([idx, windows.to(images.dtype)], dim=1)
    return torchvision.ops.roi_align(images, rois, size, spatial_scale=1.0, sampling_ratio=-1, aligned=True)


def to_window(xy: Tensor, windows: Tensor) -> Tensor:
    """(B, K, 2) image pixels -> window units ([-0.5, 0.5] across each window)."""
    lo, hi = windows[:, None, :2], windows[:, None, 2:]
    return (xy - lo) / (hi - lo) - 0.5


def from_window(u: Tensor, windows: Tensor) -> Tensor:
    """The inverse of ``to_window``: window units -> image pixels."""
    lo, hi = windows[:, None, :2], windows[:, None, 2:]
    return lo + (u + 0.5) * (hi - lo)


def boxes_of_views(images: Tensor) -> Tensor:
    """(V, 3, H, W) views of one scene -> (V, 4) bag boxes x, y, w, h from their segmentation together
    (``segment_side_views``: one table colour for all views); a view with nothing segmented gets the whole
    image."""
    h, w = images.shape[-2:]
    no_points = np.zeros((0, 3), dtype=np.float32)
    out = [bbox_from(no_points, m) if m.any() else [0, 0, w, h] for m in segment_side_views(list(images))]
    return torch.tensor(np.asarray(out, dtype=np.float32), device=images.device)


def check_boxes(boxes: Tensor, batch: int, name: str = BBOX_KEY) -> Tensor:
    if not isinstance(boxes, Tensor) or boxes.shape != (batch, 4):
        shape = tuple(boxes.shape) if isinstance(boxes, Tensor) else type(boxes).__name__
        raise ValueError(f"iim_keypoint: '{name}' must be a ({batch}, 4) tensor (x, y, w, h), got {shape}")
    if not torch.isfinite(boxes).all():
        raise ValueError(f"iim_keypoint: '{name}' contains NaN or infinite values")
    return boxes.float()


# -------------------------------------------------------------------------------------- validation
def check_images(images: Tensor, name: str = "images") -> Tensor:
    """(3, H, W) or (B, 3, H, W), float in [0, 1] or uint8 -> finite float (B, 3, H, W)."""
    if not isinstance(images, Tensor):
        raise TypeError(f"iim_keypoint: {name} must be a torch.Tensor, got {type(images).__name__}")
    if images.ndim == 3:
        images = images.unsqueeze(0)
    if images.ndim != 4 or images.shape[1] != 3:
        hint = " (channel-last? LeRobot images are (B, 3, H, W))" if images.shape[-1] == 3 else ""
        raise ValueError(
            f"iim_keypoint: {name} must have shape (B, 3, H, W) or (3, H, W), got {tuple(images.shape)}{hint}"
        )
    if images.shape[2] < 8 or images.shape[3] < 8:
        raise ValueError(f"iim_keypoint: {name} of shape {tuple(images.shape)} is too small to detect on")
    if images.dtype == torch.uint8:
        images = images.float() / 255.0
    elif not images.is_floating_point():
        raise ValueError(f"iim_keypoint: {name} must be float in [0, 1] or uint8, got dtype {images.dtype}")
    if not torch.isfinite(images).all():
        raise ValueError(f"iim_keypoint: {name} contains NaN or infinite values")
    return images.float()


def check_keypoints(kp: Tensor, batch: int) -> Tensor:
    if kp.ndim != 3 or kp.shape[0] != batch or kp.shape[1] != NUM_KEYPOINTS or kp.shape[2] != 3:
        raise ValueError(
            f"iim_keypoint: '{KEYPOINTS_KEY}' must have shape ({batch}, {NUM_KEYPOINTS}, 3) "
            "(x, y, visibility), "
            f"got {tuple(kp.shape)}"
        )
    bad = ~torch.isfinite(kp)
    if bad.any():
        rows = sorted({int(i) for i in bad.any(dim=2).any(dim=1).nonzero().flatten()})[:5]
        raise ValueError(
            f"iim_keypoint: '{KEYPOINTS_KEY}' contains NaN or infinite values (batch rows {rows})"
        )
    return kp.float()


# ------------------------------------------------------------------------------------------ policy
class IIMKeypointPolicy(IIMCardMixin, PreTrainedPolicy):
    """A thin LeRobot wrapper around ``KeypointNet``: ``forward`` is the training loss, ``predict_keypoints``
    and ``select_action`` the detector."""

    config_class = IIMKeypointConfig
    name = "iim_keypoint"

    def __init__(self, config: IIMKeypointConfig, **kwargs) -> None:
        # make_policy passes dataset_stats / dataset_meta: the model normalises its own input.
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = KeypointNet(config)

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self) -> None:
        """A detector has no state between frames."""

    # -------------------------------------------------------------- shared image path
    def _prepare(self, images: Tensor, windows: Tensor | None = None) -> Tensor:
        size = tuple(self.config.input_size)
        if windows is not None:
            x = crop_images(images, windows, size)
        else:
            x = F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=True)
        return (x - IMAGE_MEAN) / IMAGE_STD

    def windows(self, images: Tensor, boxes: Tensor | None, name: str = "boxes") -> Tensor | None:
        """The crop windows of ``images`` (None when not ``top_down``): from ``boxes`` (B, 4) x, y, w, h
        (errors name them ``name``), or from the segmentation of the images as the views of one scene."""
        if not self.config.top_down:
            return None
        if boxes is None:
            boxes = boxes_of_views(images)
        boxes = check_boxes(boxes, images.shape[0], name).to(images.device)
        return crop_windows(boxes, tuple(self.config.input_size), self.config.box_margin)

    @staticmethod
    def _jitter_windows(windows: Tensor) -> Tensor:
        """Random zoom (0.85-1.15) and shift (8 % of the window) of each window: a segmentation's box is
        never PBPose's."""
        b = windows.shape[0]
        s = torch.empty(b, 1, device=windows.device).uniform_(0.85, 1.15)
        t = torch.empty(b, 2, device=windows.device).uniform_(-0.08, 0.08)
        lo, hi = windows[:, :2], windows[:, 2:]
        size = hi - lo
        centre = 0.5 * (lo + hi) + t * size
        return torch.cat([centre - 0.5 * s * size, centre + 0.5 * s * size], dim=1)

    @staticmethod
    def _photometric(x: Tensor) -> Tensor:
        b = x.shape[0]
        gain = torch.empty(b, 1, 1, 1, device=x.device).uniform_(0.7, 1.3)
        bias = torch.empty(b, 1, 1, 1, device=x.device).uniform_(-0.3, 0.3)
        return x * gain + bias

    def _augment(self, x: Tensor, target: Tensor, weight: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Random zoom (0.85-1.15) and shift (8 % of the frame) by one affine resample per image, applied to
        the targets too; brightness / contrast jitter. Points pushed out of the frame stop counting."""
        b = x.shape[0]
        dev = x.device
        s = torch.empty(b, device=dev).uniform_(0.85, 1.15)
        t = torch.empty(b, 2, device=dev).uniform_(-0.08, 0.08)
        theta = torch.zeros(b, 2, 3, device=dev)
        theta[:, 0, 0] = theta[:, 1, 1] = s
        theta[:, :, 2] = 2 * t  # affine_grid works in [-1, 1], targets in [-0.5, 0.5]
        grid = F.affine_grid(theta, list(x.shape), align_corners=False)
        x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        # output point p samples input s * p + t, so an input keypoint q lands at (q - t) / s
        target = (target - t[:, None, :]) / s[:, None, None]
        weight = weight * (target.abs() <= 0.5).all(dim=-1).float()
        return self._photometric(x), target, weight

    # -------------------------------------------------------------- training
    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        key = self._image_key(batch)
        images = check_images(batch[key], key)
        if KEYPOINTS_KEY not in batch:
            raise KeyError(
                f"iim_keypoint trains on '{KEYPOINTS_KEY}' (a PBPose dataset); batch has {sorted(batch)}"
            )
        kp = check_keypoints(batch[KEYPOINTS_KEY], images.shape[0])
        weight = (kp[..., 2] > 0).float()  # COCO: points inside the image (seen or hidden) are labelled
        augment = self.training and self.config.augment
        if self.config.top_down:
            if BBOX_KEY not in batch:
                raise KeyError(
                    f"iim_keypoint (top_down) crops the bag's box '{BBOX_KEY}' (PBPose has it); the batch "
                    f"has {sorted(batch)}: add it, or train with --policy.top_down=false"
                )
            windows = self.windows(images, batch[BBOX_KEY], BBOX_KEY)
            if augment:
                windows = self._jitter_windows(windows)
            x = self._prepare(images, windows)
            target = to_window(kp[..., :2], windows)
            weight = weight * (target.abs() <= 0.5).all(dim=-1).float()  # outside the crop: not seen
            size = (windows[:, 2:] - windows[:, :2])[:, None, :]  # px per window unit
            if augment:
                x = self._photometric(x)
        else:
            h, w = images.shape[-2:]
            size = torch.tensor([w, h], device=kp.device, dtype=torch.float32)
            target = kp[..., :2] / size - 0.5
            x = self._prepare(images)
            if augment:
                x, target, weight = self._augment(x, target, weight)
        mu, sigma = self.model(x)
        n = weight.sum().clamp_min(1.0)
        err_px = ((mu - target).abs() * size).sum(-1)
        if self.config.loss == "rle":
            per_point = rle_nll(mu, sigma, target, self.model.flow)
        else:
            per_point = (mu - target).abs().sum(-1)
        # RLE's reduction: sum over labelled points, mean over images
        loss = (per_point * weight).sum() / images.shape[0]
        return loss, {
            "l1_px": float((err_px * weight).sum().detach() / n),
            "sigma": float(sigma.detach().mean()),
        }

    # -------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_keypoints(self, images: Tensor, boxes: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """(3, H, W) or (B, 3, H, W) images (float [0, 1] or uint8) -> pixel keypoints (B, 19, 2) of the
        images as given and a confidence (B, 19) in (0, 1]: 1 - mean sigma for RLE, 1 for the L1 head.
        ``boxes`` (B, 4) x, y, w, h: the bag's box in each image (``top_down``); None segments the images
        as the views of one scene. Runs in eval mode whatever the module's mode, on the images' device."""
        images = check_images(images)
        was_training = self.training
        self.eval()
        try:
            dev = next(self.parameters()).device
            images = images.to(dev)
            windows = self.windows(images, boxes)
            mu, sigma = self.model(self._prepare(images, windows))
        finally:
            self.train(was_training)
        if windows is not None:
            xy = from_window(mu, windows)
        else:
            h, w = images.shape[-2:]
            xy = (mu + 0.5) * torch.tensor([w, h], device=dev, dtype=mu.dtype)
        conf = 1.0 - sigma.mean(-1) if self.config.loss == "rle" else torch.ones_like(mu[..., 0])
        return xy, conf.clamp(0.0, 1.0)

    def _image_key(self, batch: dict[str, Tensor]) -> str:
        key = self.config.image_feature_key
        if key is not None and key in batch:
            return key
        images = [k for k in batch if k.startswith("observation.image")]
        if len(images) == 1:
            return images[0]
        raise KeyError(
            f"iim_keypoint: cannot tell which image to read (configured {key!r}); image keys in the batch: "
            f"{images}"
        )

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Keypoints as the "action" of a detector: (B, 19, 3) = x, y, confidence for the configured image;
        or, when the batch holds several ``observation.images.*`` cameras (the 15 side views) and not the
        configured one, (B, V, 19, 3) over those cameras in sorted name order."""
        key = self.config.image_feature_key
        if key is None or key not in batch:
            cams = sorted(k for k in batch if k.startswith("observation.images."))
            if len(cams) > 1:
                views = torch.stack([check_images(batch[c], c) for c in cams], dim=1)  # (B, V, 3, H, W)
                out = []
                for one in views:  # one scene's views are segmented together (one table colour)
                    xy, conf = self.predict_keypoints(one)
                    out.append(torch.cat([xy, conf[..., None]], dim=-1))
                return torch.stack(out)
        key = self._image_key(batch)
        xy, conf = self.predict_keypoints(check_images(batch[key], key))
        return torch.cat([xy, conf[..., None]], dim=-1)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.select_action(batch).unsqueeze(1)
