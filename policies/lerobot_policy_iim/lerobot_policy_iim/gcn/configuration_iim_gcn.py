"""Config of ``iim_gcn``: the paper's task progress module G, a graph convolutional network over the
19-keypoint skeleton classifying a step as ordinary pick (p1), final pick (p2) or end (section 3.3)."""

from __future__ import annotations

from dataclasses import dataclass, field

from iim_lerobot.task.cameras import NUM_SIDE_VIEWS, SIDE_SIZE
from iim_lerobot.task.skeleton import NUM_KEYPOINTS
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode

from lerobot_policy_iim.config_common import SingleFrameAdamWPresets, identity_normalization

KEYPOINTS_KEY = "observation.keypoints"
CATEGORY_NAMES = ("p1", "p2", "end")  # class c is Primitive(c): the demonstrated category is action[0]


@PreTrainedConfig.register_subclass("iim_gcn")
@dataclass
class IIMGcnConfig(SingleFrameAdamWPresets, PreTrainedConfig):
    """G: per step, h = 15 keypoint skeletons (one per side view, detected by f) -> 3 categories.

    Train with ``lerobot-train --policy.type=iim_gcn --dataset.repo_id=... --dataset.root=...`` on IIM
    demonstrations annotated with ``observation.keypoints`` (float32 (h, 19, 3): pixel x, y and confidence per
    view, written by ``iim-annotate-keypoints``); the label is the demonstrated category ``action[0]``
    (0 p1, 1 p2, 2 end). Knot frames (kinds 3, 4) are not adjusting steps and do not count in the loss.

    Args:
        num_views: h, the side views per step (15 in the paper).
        view_size: (height, width) of the side images the keypoint pixels refer to; node positions are
            normalised by it. None takes it from an ``observation.images.side_*`` input feature, else the
            simulator's side size.
        hidden_dim / num_layers: width and depth of the GCN (plain normalised-adjacency layers).
        dropout: dropout on node features between layers (the demonstrations are a few hundred steps).
        lr, weight_decay, warmup_steps, decay_steps, grad_clip_norm, schedule_start_step: AdamW and a
            cosine schedule (entered at ``schedule_start_step``, see ``SingleFrameAdamWPresets``).
    """

    num_views: int = NUM_SIDE_VIEWS
    view_size: tuple[int, int] | None = None
    hidden_dim: int = 64
    num_layers: int = 3
    dropout: float = 0.1
    lr: float = 3e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 20
    decay_steps: int = 5_000
    schedule_start_step: int = 0
    grad_clip_norm: float = 5.0

    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=identity_normalization)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.view_size is not None:
            self.view_size = tuple(int(v) for v in self.view_size)
            if len(self.view_size) != 2 or min(self.view_size) <= 0:
                raise ValueError(f"iim_gcn view_size={self.view_size} must be (height, width)")
        if self.num_views < 1 or self.num_layers < 1 or self.hidden_dim < 1:
            raise ValueError("iim_gcn num_views, num_layers and hidden_dim must be >= 1")

    @property
    def resolved_view_size(self) -> tuple[int, int]:
        return tuple(self.view_size) if self.view_size is not None else tuple(SIDE_SIZE)

    def validate_features(self) -> None:
        """``observation.keypoints`` of shape (num_views, 19, 3) must be an input; fixes ``view_size``."""
        feats = self.input_features or {}
        if not feats:
            return  # built bare (predict on raw tensors): nothing to check
        if KEYPOINTS_KEY not in feats:
            raise ValueError(
                f"iim_gcn reads '{KEYPOINTS_KEY}' ((h, 19, 3) keypoints of the side views); the input "
                f"features are {sorted(feats)}: annotate the demonstrations first (iim-annotate-keypoints)"
            )
        shape = tuple(feats[KEYPOINTS_KEY].shape)
        want = (self.num_views, NUM_KEYPOINTS, 3)
        if shape != want:
            raise ValueError(
                f"iim_gcn: '{KEYPOINTS_KEY}' has shape {shape}, expected {want} (views, keypoints, "
                f"x/y/conf); set --policy.num_views if the dataset has another number of views"
            )
        if self.view_size is None:
            sides = sorted(k for k, ft in feats.items() if ft.type is FeatureType.VISUAL and ".side_" in k)
            if sides:
                self.view_size = tuple(int(v) for v in feats[sides[0]].shape[-2:])
