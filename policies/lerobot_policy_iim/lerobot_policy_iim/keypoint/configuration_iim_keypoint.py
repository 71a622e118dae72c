"""Config of ``iim_keypoint``: the paper's 2D keypoint detector f, an RLE regression network (Li et al.,
"Human Pose Regression with Residual Log-likelihood Estimation", ICCV 2021) on a torchvision ResNet."""

from __future__ import annotations

from dataclasses import dataclass, field

from iim_lerobot.task.skeleton import NUM_KEYPOINTS
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode

from lerobot_policy_iim.config_common import SingleFrameAdamWPresets, identity_normalization

BACKBONES = ("resnet10", "resnet18", "resnet34", "resnet50")
LOSSES = ("rle", "l1")
HEADS = ("integral", "fc")
HEAD_STRIDES = (4, 8)
KEYPOINTS_KEY = "observation.keypoints"
BBOX_KEY = "observation.bbox"  # PBPose's COCO box (x, y, width, height) of the bag, in pixels


@PreTrainedConfig.register_subclass("iim_keypoint")
@dataclass
class IIMKeypointConfig(SingleFrameAdamWPresets, PreTrainedConfig):
    """RLE keypoint regression of the 19-point bag skeleton from one image.

    Train with ``lerobot-train --policy.type=iim_keypoint --dataset.repo_id=... --dataset.root=...`` on a
    PBPose dataset (``iim-make-pbpose``): the image is the one visual input feature and the target is
    ``observation.keypoints`` (19, 3) = pixel x, y, visibility (COCO: 2 seen, 1 hidden, 0 outside the
    image; only points inside the image are supervised). The targets are an ``observation.*`` feature
    because only those reach ``forward``; they are never an input of the network.

    Top-down, as RLE is (a person detector's box first, then the keypoints inside it): the network sees
    the bag's box cut out of the image at ``input_size``, not the whole image shrunk, so the bag fills its
    input at every distance. Training reads the box from ``observation.bbox`` (PBPose carries it); at run
    time it is the box of the side views' bag segmentation (``segment_side_views``), or one given.

    Args:
        backbone: torchvision ResNet trunk, always built with ``weights=None`` (nothing is downloaded).
            ``resnet10`` (default) is torchvision's ``ResNet(BasicBlock, [1, 1, 1, 1])``: about 0.6x the
            cost of ResNet-18, which is what one busy CPU core affords (``iim-eval-keypoints`` numbers).
        input_size: (height, width) of the network's input: the box crop (``top_down``) or the whole
            image is resampled to it. Outputs are pixels of the image as given.
        top_down: crop the bag's box before the network (RLE's top-down setting; default). False: the
            whole image, resized.
        box_margin: the box grows by this fraction of its size on each side, then widens to the input's
            aspect ratio about its centre (a ring poking past a segmentation's box stays in view).
        loss: ``rle`` (residual log-likelihood with a RealNVP flow; confidences are meaningful) or ``l1``
            (plain L1 regression of the means, the baseline; its confidence is a constant 1).
        head: ``integral`` (mu = soft-argmax of one score map per keypoint on the stride-8 features, fed
            by the stride-32 ones; the default, it trains several times faster from scratch) or ``fc``
            (mu from a linear layer over the flattened stride-32 map, RLE's own kind of head).
        head_channels: channels of the head's convolutions.
        head_stride: 8 (default) or 4: the stride of the integral head's score maps. At 4 the layer1
            features join the pyramid, one more lateral step, so the maps have four times the cells (24x32
            at the default input size): a ring of six keypoints spans one or two stride-8 cells there.
        flow_layers / flow_hidden: RealNVP coupling layers and MLP width (the RLE reference: 6 and 64).
        augment: random zoom / shift (of the box, when ``top_down``) and brightness / contrast during
            training (keypoints follow).
        image_key: the image feature to read; None picks the only visual input feature.
        lr, weight_decay, warmup_steps, decay_steps, grad_clip_norm, schedule_start_step: AdamW and a
            cosine schedule, entered at ``schedule_start_step`` (see ``SingleFrameAdamWPresets``); LeRobot
            shrinks the schedule to ``--steps`` when that is shorter than ``decay_steps``.
    """

    backbone: str = "resnet10"
    input_size: tuple[int, int] = (128, 128)
    top_down: bool = True
    box_margin: float = 0.15
    loss: str = "rle"
    num_keypoints: int = NUM_KEYPOINTS
    head: str = "integral"
    head_channels: int = 64
    head_stride: int = 8
    flow_layers: int = 6
    flow_hidden: int = 64
    augment: bool = True
    image_key: str | None = None
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 50
    decay_steps: int = 20_000
    schedule_start_step: int = 0
    grad_clip_norm: float = 5.0

    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=identity_normalization)

    def __post_init__(self) -> None:
        super().__post_init__()
        self.input_size = tuple(int(v) for v in self.input_size)
        if self.backbone not in BACKBONES:
            raise ValueError(f"iim_keypoint backbone={self.backbone!r} must be one of {BACKBONES}")
        if self.head not in HEADS:
            raise ValueError(f"iim_keypoint head={self.head!r} must be one of {HEADS}")
        if self.head_stride not in HEAD_STRIDES:
            raise ValueError(f"iim_keypoint head_stride={self.head_stride} must be one of {HEAD_STRIDES}")
        if self.loss not in LOSSES:
            raise ValueError(f"iim_keypoint loss={self.loss!r} must be one of {LOSSES}")
        if len(self.input_size) != 2 or min(self.input_size) < 32:
            raise ValueError(f"iim_keypoint input_size={self.input_size} must be (height, width), each >= 32")
        if not 0.0 <= self.box_margin <= 1.0:
            raise ValueError(f"iim_keypoint box_margin={self.box_margin} must lie in [0, 1]")
        if self.num_keypoints != NUM_KEYPOINTS:
            raise ValueError(
                f"iim_keypoint num_keypoints={self.num_keypoints}: the skeleton has {NUM_KEYPOINTS}"
            )

    @property
    def image_feature_key(self) -> str | None:
        """The image the detector reads: ``image_key`` or the only visual input feature."""
        if self.image_key is not None:
            return self.image_key
        visual = [k for k, ft in (self.input_features or {}).items() if ft.type is FeatureType.VISUAL]
        return visual[0] if len(visual) == 1 else None

    def validate_features(self) -> None:
        """One image to read (or ``image_key``) and, when training targets are given, (19, 3) keypoints."""
        feats = self.input_features or {}
        if not feats:
            return  # built bare (predict_keypoints on raw tensors): nothing to check
        visual = [k for k, ft in feats.items() if ft.type is FeatureType.VISUAL]
        if self.image_key is None and len(visual) != 1:
            raise ValueError(
                f"iim_keypoint reads one image; the input features hold {len(visual)} visual features "
                f"{visual}: set --policy.image_key"
            )
        if self.image_key is not None and self.image_key not in feats:
            raise ValueError(
                f"iim_keypoint image_key={self.image_key!r} is not an input feature: {sorted(feats)}"
            )
        if KEYPOINTS_KEY in feats:
            shape = tuple(feats[KEYPOINTS_KEY].shape)
            if shape != (NUM_KEYPOINTS, 3):
                raise ValueError(
                    f"iim_keypoint trains on '{KEYPOINTS_KEY}' of shape ({NUM_KEYPOINTS}, 3) (x, y, "
                    f"visibility); the dataset says {shape}"
                )
