"""Config of ``iim_vbe``: the paper's VBE baselines (section 4.1), an image classifier in place of the task
progress module G. VBE-S reads the h = 15 side views channel-concatenated, VBE-T the top-down view; both
classify a step as ordinary pick (p1), final pick (p2) or end, the categories of ``iim_gcn``."""

from __future__ import annotations

from dataclasses import dataclass, field

from iim_lerobot.task.cameras import NUM_SIDE_VIEWS, SIDE_SIZE, TOP_SIZE, side_view_names
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.utils.constants import OBS_IMAGES

from lerobot_policy_iim.config_common import SingleFrameAdamWPresets, identity_normalization
from lerobot_policy_iim.gcn.configuration_iim_gcn import (
    CATEGORY_NAMES as CATEGORY_NAMES,  # the classes: 0 p1, 1 p2, 2 end
)

VIEWS = ("side", "top")
TOP_KEY = f"{OBS_IMAGES}.top"
SIDE_RESIZE = (60, 80)  # VBE-S: each side view is shrunk to this before the 3h channels are stacked


def side_keys(num_views: int = NUM_SIDE_VIEWS) -> list[str]:
    """``observation.images.side_00`` ... in view order: the order of VBE-S's channel concatenation."""
    return [f"{OBS_IMAGES}.{name}" for name in side_view_names(num_views)]


@PreTrainedConfig.register_subclass("iim_vbe")
@dataclass
class IIMVbeConfig(SingleFrameAdamWPresets, PreTrainedConfig):
    """VBE-S (``view="side"``) / VBE-T (``view="top"``): per step, images -> 3 categories.

    Train with ``lerobot-train --policy.type=iim_vbe --policy.view=side --dataset.repo_id=...
    --dataset.root=...`` on the IIM demonstrations (the same frames G trains on, no keypoint annotation
    needed); the label is the demonstrated category ``action[0]`` (0 p1, 1 p2, 2 end). Knot frames (kinds
    3, 4) are not adjusting steps and do not count in the loss.

    Args:
        view: "side" (VBE-S: the ``num_views`` side views ``observation.images.side_XX``, each resized to
            ``resize`` and concatenated along the channels, 3 * num_views channels) or "top" (VBE-T:
            ``observation.images.top``, C_right's top-down view).
        num_views: h, the side views per step (15 in the paper); unused by VBE-T.
        image_size: (height, width) the recorded images must have. None takes it from the input features,
            else the simulator's size (``SIDE_SIZE`` for side views, ``TOP_SIZE`` for the top view).
        resize: (height, width) the CNN sees; each image is resized to it inside the model (antialiased
            bilinear). None: ``SIDE_RESIZE`` (60, 80) for VBE-S, the top image's own size for VBE-T.
        channels: output widths of the convolution blocks (3x3, stride 2, GroupNorm, ReLU).
        dropout: dropout before the linear classifier (the demonstrations are a few hundred steps).
        lr, weight_decay, warmup_steps, decay_steps, grad_clip_norm, schedule_start_step: AdamW and a
            cosine schedule (entered at ``schedule_start_step``, see ``SingleFrameAdamWPresets``).
    """

    view: str = "side"
    num_views: int = NUM_SIDE_VIEWS
    image_size: tuple[int, int] | None = None
    resize: tuple[int, int] | None = None
    channels: tuple[int, ...] = (32, 64, 128, 128)
    dropout: float = 0.1
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 20
    decay_steps: int = 5_000
    schedule_start_step: int = 0
    grad_clip_norm: float = 5.0

    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=identity_normalization)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.view not in VIEWS:
            raise ValueError(f"iim_vbe view={self.view!r} must be one of {VIEWS} (VBE-S, VBE-T)")
        for name in ("image_size", "resize"):
            value = getattr(self, name)
            if value is not None:
                value = tuple(int(v) for v in value)
                if len(value) != 2 or min(value) < 8:
                    raise ValueError(f"iim_vbe {name}={value} must be (height, width), each >= 8")
                setattr(self, name, value)
        self.channels = tuple(int(c) for c in self.channels)
        if not self.channels or min(self.channels) < 1:
            raise ValueError(f"iim_vbe channels={self.channels} must be one or more positive widths")
        if self.num_views < 1:
            raise ValueError("iim_vbe num_views must be >= 1")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"iim_vbe dropout={self.dropout} must be in [0, 1)")

    @property
    def image_keys(self) -> list[str]:
        """The image features read, in channel order."""
        return side_keys(self.num_views) if self.view == "side" else [TOP_KEY]

    @property
    def resolved_image_size(self) -> tuple[int, int]:
        if self.image_size is not None:
            return tuple(self.image_size)
        return tuple(SIDE_SIZE) if self.view == "side" else tuple(TOP_SIZE)

    @property
    def resolved_resize(self) -> tuple[int, int]:
        if self.resize is not None:
            return tuple(self.resize)
        return SIDE_RESIZE if self.view == "side" else self.resolved_image_size

    @property
    def in_channels(self) -> int:
        return 3 * len(self.image_keys)

    def validate_features(self) -> None:
        """Every image of ``image_keys`` must be an input of shape (3, H, W), all of one size; fixes
        ``image_size`` from them when it is None."""
        feats = self.input_features or {}
        if not feats:
            return  # built bare (predict on raw tensors): nothing to check
        missing = [k for k in self.image_keys if k not in feats]
        if missing:
            hint = "record the side views or set --policy.num_views" if self.view == "side" else ""
            raise ValueError(
                f"iim_vbe (view={self.view!r}) reads {missing[:3]}{' ...' if len(missing) > 3 else ''}; the "
                f"input features are {sorted(feats)}" + (f": {hint}" if hint else "")
            )
        want = (3, *self.image_size) if self.image_size is not None else None
        for key in self.image_keys:
            shape = tuple(feats[key].shape)
            if want is None:
                if len(shape) != 3 or shape[0] != 3:
                    raise ValueError(f"iim_vbe: '{key}' has shape {shape}, expected (3, height, width)")
                want = shape
            elif shape != want:
                raise ValueError(
                    f"iim_vbe: '{key}' has shape {shape}, expected {want}; all {self.view} images must share "
                    f"one size (set --policy.image_size to the recorded (height, width) if intended)"
                )
        if self.image_size is None:
            self.image_size = tuple(int(v) for v in want[1:])
