"""``iim_sam``: spatial action maps φ (paper, section 3.3, "Visual Grasping Module") in plain torch.

From data to loss, in the order ``forward`` runs it:

1. ``observation.images.top`` (B, 3, 120, 160), float in [0, 1]: C_right's top-down view I_right.
2. The bag is segmented from the table (``perception.segmentation.segment_bag``, the same function the
   placement rule uses). The network input is (RGB scaled) * mask plus the mask itself: 4 channels,
   the background zero.
3. 16 rotated copies at multiples of 22.5° are laid on a square canvas (``grasp_selection.rotate_to_copies``;
   copy k is the image turned by -a_k, so the network always scores one gripper yaw).
4. A small fully convolutional network (stride-4 residual trunk with dilations, one skip at stride 2)
   gives one logit per canvas pixel of each copy, at stride 2.
5. Each map is turned back by +a_k and read bilinearly at every image pixel
   (``grasp_selection.copies_to_maps``): logits (B, 16, 120, 160) in the image frame, one per (yaw, pixel).
6. Targets: the demonstrated grasp points of ``action`` (R for p1, R and L for p2) are projected with
   C_right's calibration to a pixel; theta gives two equivalent maps k and k + 8 (a parallel-jaw grasp at
   yaw a and a + 180° is the same grasp). Frames of other kinds carry no top-down grasp and are masked out.
7. Loss (Transporter-style): a softmax over all 16 x 120 x 160 (map, pixel) candidates and the negative
   log-likelihood of the demonstrated grasp, marginalised over its two equivalent maps:

       L = -log( P(k, p) + P(k + 8, p) ),   P = softmax over every map and pixel;

   for p2 the mean of the R and L terms. Why this loss: a demonstration names one good grasp and no bad
   ones, so a ranking of that grasp against all others is what can be learned; a per-pixel sigmoid would
   need weights for ~300 000 negatives per positive. The softmax's argmax is exactly the selection rule's
   R, and ratios of its probabilities give the rule's threshold a meaning: the value of a candidate is
   the probability of its physical grasp, P(k, p) + P(k + 8, p), over the largest one
   (``grasp_selection.heatmap_values``), so L is accepted when φ finds it at least 0.8 times as likely as
   R to be the expert's grasp. Training p2 frames on both grasps with equal weight is what makes two
   equally valued peaks appear where the expert would use both arms.

Inference (``select_action`` / ``plan``): values restricted to the segmentation mask -> the selection
rule (``grasp_selection.select_grasps``) -> pixels to table points on their viewing rays, the height from a
depth callable (the SfM cylinder rule at run time) -> the place side from the placement rule on the same
mask -> the shared 19-float action vector.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from iim_lerobot.geometry.camera import CameraCalibration
from iim_lerobot.perception.segmentation import segment_bag
from iim_lerobot.planning import grasp_selection as gs
from iim_lerobot.planning.placement import placement_side
from iim_lerobot.task.actions import (
    ACTION_DIM,
    KIND,
    MIN_GRASP_SEPARATION,
    THETA_L,
    THETA_R,
    L,
    MacroAction,
    Primitive,
    R,
    encode,
)
from iim_lerobot.task.cameras import top_view_calibration
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from lerobot_policy_iim.hub import IIMCardMixin
from lerobot_policy_iim.sam.configuration_iim_sam import IIMSamConfig

IMAGE_MEAN, IMAGE_STD = 0.5, 0.25  # fixed input scaling; the normalizer is identity
DepthFn = gs.DepthFn  # table xy (2,) -> grasp height z (m), NaN when unknown


# ----------------------------------------------------------------------------------------- network
def _norm(c: int) -> nn.GroupNorm:
    # GroupNorm, not BatchNorm: no train / eval gap after short trainings, and inference runs batch 1.
    return nn.GroupNorm(4 if c % 4 == 0 else 1, c)


class _ResBlock(nn.Module):
    def __init__(self, c: int, dilation: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c, c, 3, padding=dilation, dilation=dilation, bias=False)
        self.n1 = _norm(c)
        self.conv2 = nn.Conv2d(c, c, 3, padding=dilation, dilation=dilation, bias=False)
        self.n2 = _norm(c)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(x + self.n2(self.conv2(F.relu(self.n1(self.conv1(x))))))


class SamFCN(nn.Module):
    """(N, 4, S, S) canvases -> (N, 1, S/2, S/2) grasp logits for the yaw-0 gripper at every pixel."""

    def __init__(self, channels: int = 16, num_blocks: int = 3):
        super().__init__()
        c = channels
        self.stem = nn.Sequential(nn.Conv2d(4, c, 3, stride=2, padding=1, bias=False), _norm(c), nn.ReLU())
        self.down = nn.Sequential(
            nn.Conv2d(c, 2 * c, 3, stride=2, padding=1, bias=False), _norm(2 * c), nn.ReLU()
        )
        # Dilations 1, 2, 4, ...: the receptive field must cover a handle and the bag around it.
        self.blocks = nn.Sequential(*[_ResBlock(2 * c, 2**i) for i in range(num_blocks)])
        self.fuse = nn.Sequential(nn.Conv2d(3 * c, c, 3, padding=1, bias=False), _norm(c), nn.ReLU())
        self.head = nn.Conv2d(c, 1, 1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)  # start uniform: every grasp equally likely

    def forward(self, x: Tensor) -> Tensor:
        s2 = self.stem(x)
        s4 = self.blocks(self.down(s2))
        up = F.interpolate(s4, size=s2.shape[-2:], mode="bilinear", align_corners=False)
        return self.head(self.fuse(torch.cat([up, s2], dim=1)))


# ------------------------------------------------------------------------------------- data helpers
def check_top_images(images: Any, key: str, size: tuple[int, int]) -> Tensor:
    """(B, 3, H, W) or (3, H, W) float [0, 1] or uint8 at ``size`` -> float (B, 3, H, W); errors name
    ``key``."""
    if not isinstance(images, Tensor):
        raise TypeError(f"iim_sam: '{key}' must be a torch.Tensor, got {type(images).__name__}")
    if images.ndim == 3:
        images = images.unsqueeze(0)
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"iim_sam: '{key}' must have shape (B, 3, H, W), got {tuple(images.shape)}")
    if tuple(images.shape[-2:]) != tuple(size):
        raise ValueError(
            f"iim_sam: '{key}' is {tuple(images.shape[-2:])} (height, width); the model was built for "
            f"{tuple(size)} (policy.image_size), the size its pixel targets and calibration use"
        )
    if images.dtype == torch.uint8:
        images = images.float() / 255.0
    elif not images.is_floating_point():
        raise ValueError(f"iim_sam: '{key}' must be float in [0, 1] or uint8, got dtype {images.dtype}")
    if not torch.isfinite(images).all():
        raise ValueError(f"iim_sam: '{key}' contains NaN or infinite values")
    return images.float()


def segment_batch(images: Tensor, threshold: float) -> Tensor:
    """(B, 3, H, W) -> (B, H, W) bool masks (OpenCV on the CPU, one image at a time)."""
    rgb = images.detach().cpu().numpy()
    masks = np.stack([segment_bag(img, threshold=threshold) for img in rgb])
    return torch.from_numpy(masks).to(images.device)


def grasp_targets(action: Tensor, calib: CameraCalibration, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat candidate indices of the demonstrated grasps.

    Returns ``idx`` (B, 2, 2) int64: for grasp g (0 = R, 1 = L) the flat indices into (n, H, W) of its two
    equivalent maps; and ``valid`` (B, 2) bool: the grasp exists (R for p1 / p2, L for p2) and its pixel
    lies inside the image."""
    a = action.detach().cpu().double().numpy()
    if a.ndim != 2 or a.shape[1] != ACTION_DIM:
        raise ValueError(f"iim_sam: '{ACTION}' must have shape (B, {ACTION_DIM}), got {tuple(action.shape)}")
    h, w = calib.height, calib.width
    kind = np.round(a[:, KIND]).astype(int)
    idx = np.zeros((len(a), 2, 2), dtype=np.int64)
    valid = np.zeros((len(a), 2), dtype=bool)
    for g, (pt, th, kinds) in enumerate(
        ((R, THETA_R, (Primitive.P1, Primitive.P2)), (L, THETA_L, (Primitive.P2,)))
    ):
        uv = gs.table_point_to_pixel(a[:, pt], calib)
        ok = np.isin(kind, [int(x) for x in kinds]) & np.all(np.isfinite(uv), axis=1)
        col = np.floor(np.nan_to_num(uv[:, 0], nan=-1.0)).astype(int)
        row = np.floor(np.nan_to_num(uv[:, 1], nan=-1.0)).astype(int)
        ok &= (col >= 0) & (col < w) & (row >= 0) & (row < h)
        for b in np.flatnonzero(ok):
            for j, k in enumerate(gs.theta_to_bins(a[b, th], n)):
                idx[b, g, j] = (k * h + row[b]) * w + col[b]
        valid[:, g] = ok
    return idx, valid


# ------------------------------------------------------------------------------------------ policy
class IIMSamPolicy(IIMCardMixin, PreTrainedPolicy):
    """φ as a LeRobot policy: ``forward`` is the training loss, ``select_action`` the grasp planner."""

    config_class = IIMSamConfig
    name = "iim_sam"

    def __init__(self, config: IIMSamConfig, **kwargs: Any) -> None:
        # make_policy passes dataset_stats / dataset_meta: the model scales its own input, nothing to use.
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = SamFCN(config.channels, config.num_blocks)
        self.use_top_calibration(top_view_calibration(config.calibration_file, tuple(config.image_size)))
        self.depth_fn: DepthFn | Sequence[DepthFn] | None = None  # set by the IIM loop (SfM depth)
        self.last_plans: list[dict] = []

    def use_top_calibration(self, calib: CameraCalibration) -> None:
        """Take ``calib`` as the top view's camera: the demonstrated grasps' pixel targets, the pixels in
        the arms' reach (``grasp_selection.reach_mask``: the view is wider than the reach) and every pixel
        -> table point go through it."""
        size = tuple(self.config.image_size)
        if (calib.height, calib.width) != size:
            raise ValueError(
                f"iim_sam: top camera {calib.name!r} is calibrated for {(calib.height, calib.width)} "
                f"(height, width); the model reads {size} (policy.image_size)"
            )
        self.calibration = calib
        self.reach = gs.reach_mask(calib)

    def get_optim_params(self) -> Any:
        return self.parameters()

    def reset(self) -> None:
        """φ has no state between steps."""

    # ---------------------------------------------------------------- shared image path (steps 2-5)
    def _image(self, batch: dict[str, Tensor]) -> Tensor:
        key = self.config.image_key
        if key not in batch:
            raise KeyError(f"iim_sam reads '{key}' (the top-down view); the batch has keys {sorted(batch)}")
        return check_top_images(batch[key], key, self.config.image_size)

    def logits_and_masks(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """(B, 3, H, W) float [0, 1] -> logits (B, n, H, W) in the image frame and bag masks (B, H, W)."""
        masks = segment_batch(images, self.config.segment_threshold)
        m = masks[:, None].to(images.dtype)
        x = torch.cat([(images - IMAGE_MEAN) / IMAGE_STD * m, m], dim=1)
        copies = gs.rotate_to_copies(x, self.config.num_rotations)
        logits = gs.copies_to_maps(
            self.model(copies), tuple(self.config.image_size), self.config.num_rotations
        )
        return logits, masks

    # ---------------------------------------------------------------- training (steps 6-7)
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        images = self._image(batch)
        if ACTION not in batch:
            raise KeyError(
                f"iim_sam trains on '{ACTION}' (the demonstrated grasps); batch has {sorted(batch)}"
            )
        logits, _ = self.logits_and_masks(images)
        b = logits.shape[0]
        idx, valid = grasp_targets(batch[ACTION], self.calibration, self.config.num_rotations)
        logp = F.log_softmax(logits.reshape(b, -1), dim=1)
        idx_t = torch.from_numpy(idx).to(logp.device)
        valid_t = torch.from_numpy(valid).to(logp.device)
        # log(P(k, p) + P(k + n/2, p)) for each grasp, then the mean over the grasps a frame has
        pair = torch.gather(logp, 1, idx_t.view(b, 4)).view(b, 2, 2)
        nll = -torch.logsumexp(pair, dim=2) * valid_t
        n_grasps = valid_t.sum(dim=1)
        per_frame = nll.sum(dim=1) / n_grasps.clamp_min(1)
        has = n_grasps > 0
        if reduction == "none":
            loss = per_frame
        elif has.any():
            loss = per_frame[has].mean()
        else:
            loss = logits.sum() * 0.0  # no grasp frame in this batch (end / knot): keep the graph, no signal
        info: dict[str, float] = {"grasp_frames": float(has.sum())}
        if has.any():
            with torch.no_grad():
                h, w = self.config.image_size
                best = logits.reshape(b, -1).argmax(dim=1).cpu().numpy()
                target = idx[:, 0, 0]
                err = np.hypot(best % w - target % w, (best // w) % h - (target // w) % h)[valid[:, 0]]
                info["px_err"] = float(err.mean())
                info["hit_5px"] = float((err <= 5).mean())
        return loss, info

    # ---------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_heatmaps(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """Values (B, n, H, W) in [0, 1] (``heatmap_values``: softmax / its max over the bag mask) and the
        bag masks (B, H, W). Eval mode whatever the module's mode, on the model's device."""
        images = check_top_images(images, self.config.image_key, self.config.image_size)
        was = self.training
        self.eval()
        try:
            dev = next(self.parameters()).device
            logits, masks = self.logits_and_masks(images.to(dev))
        finally:
            self.train(was)
        vals = [
            gs.heatmap_values(lg, gs.reachable_bag(m, self.reach))
            for lg, m in zip(logits.cpu().numpy(), masks.cpu().numpy(), strict=True)
        ]
        return torch.from_numpy(np.stack(vals)).float(), masks.cpu()

    def plan_from_values(
        self,
        values: np.ndarray,
        mask: np.ndarray,
        want_p2: bool,
        depth_fn: DepthFn,
        p2_min_value: float | None = None,
    ) -> tuple[np.ndarray, dict]:
        """One frame: the selection rule (L's threshold ``p2_min_value``, default the config's), the grasp
        points and the place side -> (action (19,), info)."""
        cfg = self.config
        threshold = cfg.p2_min_value if p2_min_value is None else p2_min_value
        choice = gs.select_grasps(values, want_p2, cfg.blank_radius_px, threshold)
        best = choice.R
        if cfg.right_arm_takes_right:
            choice = gs.assign_arms(choice)
        r_pt, r_ok = gs.grasp_point(choice.R.uv, self.calibration, depth_fn, cfg.placeholder_height)
        l_pt, l_ok, theta_l = None, True, 0.0
        if choice.L is not None:
            l_pt, l_ok = gs.grasp_point(choice.L.uv, self.calibration, depth_fn, cfg.placeholder_height)
            theta_l = choice.L.theta
            if np.linalg.norm(l_pt[:2] - r_pt[:2]) < MIN_GRASP_SEPARATION:
                # 5 px is 2.4 cm on the table at 160x120, less than two jaws need: the rule's p1 fallback
                choice = gs.GraspChoice(Primitive.P1, best, p2_refused=True, L_candidate=choice.L)
                r_pt, r_ok = gs.grasp_point(best.uv, self.calibration, depth_fn, cfg.placeholder_height)
                l_pt, l_ok, theta_l = None, True, 0.0
        place = placement_side(mask)
        act = MacroAction(choice.kind, R=r_pt, theta_R=choice.R.theta, L=l_pt, theta_L=theta_l, place=place)
        info = {"choice": choice, "depth_ok": bool(r_ok and l_ok), "place": place, "R": r_pt, "L": l_pt}
        return encode(act), info

    def _depth_for(self, i: int, depth_fn: DepthFn | Sequence[DepthFn] | None) -> DepthFn:
        fn = depth_fn if depth_fn is not None else self.depth_fn
        if fn is None:
            if self.config.fixed_grasp_height is None:
                raise ValueError(
                    "iim_sam needs a grasp depth: pass depth_fn=(xy -> z) to select_action (the IIM loop "
                    "uses perception.sfm.grasp_depth on the side views' cloud), set policy.depth_fn, or set "
                    "policy.fixed_grasp_height"
                )
            z = float(self.config.fixed_grasp_height)
            return lambda xy: z
        if callable(fn):
            return fn
        return fn[i]

    @torch.no_grad()
    def select_action(
        self,
        batch: dict[str, Tensor],
        want_p2: bool | Sequence[bool] | Tensor | None = None,
        depth_fn: DepthFn | Sequence[DepthFn] | None = None,
        **kwargs: Any,
    ) -> Tensor:
        """(B, 19) macro actions (p1 or p2, grasp points, yaws, place side) for the top-down images.

        ``want_p2`` (one flag or one per row; default ``config.want_p2``) asks the selection rule for p2;
        ``depth_fn`` (one callable or one per row; default ``self.depth_fn``) maps a table xy to the grasp
        height. The rule's details per row are kept in ``self.last_plans``."""
        images = self._image(batch)
        values, masks = self.predict_heatmaps(images)
        b = images.shape[0]
        if want_p2 is None:
            flags = [self.config.want_p2] * b
        elif isinstance(want_p2, bool):
            flags = [want_p2] * b
        else:
            flags = [bool(f) for f in (want_p2.tolist() if isinstance(want_p2, Tensor) else want_p2)]
        if len(flags) != b:
            raise ValueError(f"iim_sam: want_p2 has {len(flags)} entries for a batch of {b}")
        out, self.last_plans = [], []
        for i in range(b):
            vec, info = self.plan_from_values(
                values[i].numpy(), masks[i].numpy(), flags[i], self._depth_for(i, depth_fn)
            )
            out.append(vec)
            self.last_plans.append(info)
        return torch.from_numpy(np.stack(out)).to(images.device)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        return self.select_action(batch, **kwargs).unsqueeze(1)
