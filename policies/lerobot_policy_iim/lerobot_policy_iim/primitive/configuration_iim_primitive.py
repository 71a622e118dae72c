"""Config of ``iim_primitive``: the learned knot primitives of the paper (section 3.4), a 4-layer CNN per
knot action regressing its 3-D goal from one wrist image with a Huber loss."""

from __future__ import annotations

from dataclasses import dataclass, field

from iim_lerobot.task.actions import ACTION_DIM
from iim_lerobot.task.cameras import WRIST_SIZE
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.utils.constants import ACTION

from lerobot_policy_iim.config_common import SingleFrameAdamWPresets, identity_normalization

WRIST_RIGHT_KEY = "observation.images.wrist_right"
WRIST_LEFT_KEY = "observation.images.wrist_left"
# Mean goal (m) of knot action 1 and of knot action 2 of the simulation expert over 210 in-air starts (70 of
# each trained bag; seeds 20000-20069 white, 22000-22069 black, 21000-21034 and 23000-23034 red), at the
# paper's 0.5 m knot height, with the expert grasping each layer's film nearest the knot's standard grasp
# point (``task.primitives.KNOT_GRASP_OFFSETS``). rms spread 2.9 cm (action 1) and 3.2 cm (action 2); the
# layers' mid keypoints as goals spread 4.6 and 4.9 cm, which is why the expert grasps the film instead.
SIM_MEAN_KNOT_GOALS = (-0.079, -0.001, 0.479, -0.046, 0.001, 0.481)


@PreTrainedConfig.register_subclass("iim_primitive")
@dataclass
class IIMPrimitiveConfig(SingleFrameAdamWPresets, PreTrainedConfig):
    """Knot action 1's goal from the right wrist image, knot action 2's from the left one.

    Train with ``lerobot-train --policy.type=iim_primitive --dataset.repo_id=... --dataset.root=...`` on the
    IIM demonstrations: frames whose ``action[0]`` is 3 (knot action 1) train the right-wrist network on
    ``action[10:13]``, frames of kind 4 (knot action 2) the left-wrist one; all other frames are masked out.

    Args:
        right_key / left_key: the wrist image features.
        image_size: (height, width) the wrist images must have.
        channels: output channels of the 4 convolution layers (3x3, stride 2); the paper gives "4 layers,
            hidden size 256", read here as a 256-wide last layer and a 256-unit hidden layer of the head.
        hidden_dim: the head's hidden layer.
        goal_prior: the output when the network's correction is 0, per knot action: (x1, y1, z1, x2, y2, z2)
            m (three values: the same prior for both). The network regresses the offset from it, so the
            prior should be the mean demonstrated goal of each action: the default is that mean over the
            simulation expert's in-air starts of the three trained bags (210 per action), and
            ``iim-benchmark table1`` sets it from its own training frames (``mean_knot_goals``). A prior
            far from the goals (10 ``goal_scale`` units) leaves a short training on the Huber loss's
            linear part, which moves the output by a constant step: it then misses the goals.
        goal_scale: m per unit of the network's output and of the Huber loss: the loss is quadratic for
            errors below ``huber_delta * goal_scale`` (2 cm by default) and linear beyond, so a few frames
            whose handle hangs far off (the paper's Figure 5(b)) do not dominate.
        huber_delta: delta of the Huber loss, in units of ``goal_scale``.
        color_jitter: strength s of the colour augmentation in training (torchvision's ``ColorJitter``
            per image: brightness, contrast and saturation scaled by up to 1 +- s, hue turned by up to s / 4
            of a full turn); 0 turns it off. Colour only: the geometry, which carries the goal, is untouched.
            With 0.3, trained on 168 in-air starts and tested on 42 others (with the layers' mid keypoints
            as goals), knot action 1's goal falls within 25 mm in 33 % of them (without: 14 %), action 2's
            in 29 % (14 %).
        lr, weight_decay, warmup_steps, decay_steps, grad_clip_norm, schedule_start_step: AdamW and a
            cosine schedule (entered at ``schedule_start_step``, see ``SingleFrameAdamWPresets``).
    """

    right_key: str = WRIST_RIGHT_KEY
    left_key: str = WRIST_LEFT_KEY
    image_size: tuple[int, int] = WRIST_SIZE
    channels: tuple[int, int, int, int] = (32, 64, 128, 256)
    hidden_dim: int = 256
    goal_prior: tuple[float, ...] = SIM_MEAN_KNOT_GOALS
    goal_scale: float = 0.02
    huber_delta: float = 1.0
    color_jitter: float = 0.3
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 20
    decay_steps: int = 5_000
    schedule_start_step: int = 0
    grad_clip_norm: float = 5.0

    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=identity_normalization)

    def __post_init__(self) -> None:
        super().__post_init__()
        self.image_size = tuple(int(v) for v in self.image_size)
        self.channels = tuple(int(c) for c in self.channels)
        self.goal_prior = tuple(float(v) for v in self.goal_prior)
        if len(self.image_size) != 2 or min(self.image_size) < 16:
            raise ValueError(
                f"iim_primitive image_size={self.image_size} must be (height, width), each >= 16"
            )
        if len(self.channels) != 4 or min(self.channels) < 1:
            raise ValueError(f"iim_primitive channels={self.channels} must be 4 positive widths (4 layers)")
        if len(self.goal_prior) == 3:
            self.goal_prior = self.goal_prior * 2
        if len(self.goal_prior) != 6:
            raise ValueError(
                f"iim_primitive goal_prior={self.goal_prior} must be 6 values (action 1 xyz, action 2 xyz) "
                f"or 3 (one point for both)"
            )
        if self.goal_scale <= 0 or self.huber_delta <= 0:
            raise ValueError("iim_primitive goal_scale and huber_delta must be positive")
        if not 0.0 <= self.color_jitter <= 1.0:
            raise ValueError(f"iim_primitive color_jitter={self.color_jitter} must lie in [0, 1]")

    def validate_features(self) -> None:
        """Both wrist images at ``image_size``; when outputs are declared, the 19-float macro action."""
        feats = self.input_features or {}
        if feats:
            for key in (self.right_key, self.left_key):
                if key not in feats:
                    raise ValueError(
                        f"iim_primitive reads '{key}' (a wrist view of the knot stage); the input "
                        f"features are {sorted(feats)}: record the wrist views (no --no-wrist) or set "
                        f"--policy.right_key / --policy.left_key"
                    )
                shape = tuple(feats[key].shape)
                want = (3, *self.image_size)
                if shape != want:
                    raise ValueError(
                        f"iim_primitive: '{key}' has shape {shape}, expected {want}; set "
                        f"--policy.image_size to the recorded (height, width) if that size is intended"
                    )
        if self.output_features and ACTION in self.output_features:
            shape = tuple(self.output_features[ACTION].shape)
            if shape != (ACTION_DIM,):
                raise ValueError(
                    f"iim_primitive: '{ACTION}' must have shape ({ACTION_DIM},), the features say {shape}"
                )
