"""Config of ``iim_sam``: the paper's visual grasping module φ, spatial action maps over 16 rotations of the
segmented top-down image (section 3.3, "Visual Grasping Module")."""

from __future__ import annotations

from dataclasses import dataclass, field

from iim_lerobot.task.actions import ACTION_DIM
from iim_lerobot.task.cameras import TOP_SIZE
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.utils.constants import ACTION

from lerobot_policy_iim.config_common import SingleFrameAdamWPresets, identity_normalization

TOP_IMAGE_KEY = "observation.images.top"


@PreTrainedConfig.register_subclass("iim_sam")
@dataclass
class IIMSamConfig(SingleFrameAdamWPresets, PreTrainedConfig):
    """Spatial action maps φ: a fully convolutional network scoring every (pixel, yaw) grasp of I_right.

    Train with ``lerobot-train --policy.type=iim_sam --dataset.repo_id=... --dataset.root=...`` on the IIM
    demonstrations (``datasets/iim_demos.md``). The network reads ``image_key`` (C_right's top-down view);
    the targets come from ``action``: the demonstrated grasp points R (p1, p2) and L (p2), projected into
    the image with the top view's calibration (``calibration_file``, else the simulated C_right's), and
    the angle bins of theta_R / theta_L.
    Frames of other kinds (end, knot) carry no top-down grasp and do not count in the loss. At run time a
    grasp is chosen among the bag's pixels over the arms' workspace (``grasp_selection.reachable_bag``):
    the view reaches past it.

    Args:
        image_key: the top-down image feature.
        image_size: (height, width) the image must have: 120 x 160 in the paper. The pixel targets and the
            pixel -> table conversion use C_right's calibration at this size.
        num_rotations: rotated copies (16: multiples of 22.5°, the paper).
        channels: width of the FCN (stem; the stride-4 blocks have twice as many).
        num_blocks: residual blocks at stride 4, dilations 1, 2, 4, ... (receptive field about 11 + 16 *
            sum of dilations px, ~120 px for 3 blocks: a handle is judged with the bag around it).
        blank_radius_px / p2_min_value: the selection rule (5 px, 0.8; ``planning.grasp_selection``).
        want_p2: ask the rule for p2 in ``select_action`` when the caller does not say (the task progress
            module G decides this in the IIM loop).
        right_arm_takes_right: for p2, give the right arm the grasp further right (arms never cross).
        calibration_file: JSON of the cameras (``geometry.camera.save_calibrations``) whose ``top`` entry is
            the top view's calibration at ``image_size``: a robot's (``python -m
            lerobot_robot_dual_kinova.side_cameras`` writes it), for training on its demonstrations and
            picking from its images. None: the simulated C_right (``task.cameras.top_calibration``).
        placeholder_height: height (m) of the plane a grasp pixel is first put on before its depth is known.
        fixed_grasp_height: grasp height (m) used when ``select_action`` gets no ``depth_fn``: 3 cm, the
            height ``iim``'s ``depth_source=fixed`` uses, so ``lerobot-eval --policy.path=<an iim_sam
            checkpoint>`` runs as it is; None makes a missing depth source an error. In the IIM loop the
            depth comes from the SfM cloud of the side views and this value is not used.
        segment_threshold: Lab distance of ``perception.segmentation.segment_bag``.
        lr, weight_decay, warmup_steps, decay_steps, grad_clip_norm, schedule_start_step: AdamW and a
            cosine schedule (entered at ``schedule_start_step``, see ``SingleFrameAdamWPresets``).
    """

    image_key: str = TOP_IMAGE_KEY
    image_size: tuple[int, int] = TOP_SIZE
    num_rotations: int = 16
    channels: int = 16
    num_blocks: int = 3
    blank_radius_px: float = 5.0
    p2_min_value: float = 0.8
    want_p2: bool = False
    right_arm_takes_right: bool = True
    calibration_file: str | None = None
    placeholder_height: float = 0.03
    fixed_grasp_height: float | None = 0.03
    segment_threshold: float = 12.0
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 50
    decay_steps: int = 20_000
    schedule_start_step: int = 0
    grad_clip_norm: float = 10.0

    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=identity_normalization)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.fixed_grasp_height is not None:
            self.fixed_grasp_height = float(self.fixed_grasp_height)
        self.image_size = tuple(int(v) for v in self.image_size)
        if len(self.image_size) != 2 or min(self.image_size) < 16:
            raise ValueError(f"iim_sam image_size={self.image_size} must be (height, width), each >= 16")
        if self.num_rotations < 2 or self.num_rotations % 2:
            raise ValueError(f"iim_sam num_rotations={self.num_rotations} must be even (yaw symmetry)")
        if self.channels < 4 or self.num_blocks < 0:
            raise ValueError(f"iim_sam channels={self.channels} must be >= 4, num_blocks >= 0")

    def validate_features(self) -> None:
        """The top-down image at ``image_size`` and, when outputs are declared, the macro action."""
        feats = self.input_features or {}
        if feats:
            if self.image_key not in feats:
                raise ValueError(
                    f"iim_sam reads '{self.image_key}' (C_right's top-down view); the input features are "
                    f"{sorted(feats)}: record it or set --policy.image_key"
                )
            shape = tuple(feats[self.image_key].shape)
            want = (3, *self.image_size)
            if shape != want:
                raise ValueError(
                    f"iim_sam: '{self.image_key}' has shape {shape}, expected {want} (3 x height x width); "
                    f"set --policy.image_size to the recorded (height, width) if that size is intended"
                )
        if self.output_features and ACTION in self.output_features:
            shape = tuple(self.output_features[ACTION].shape)
            if shape != (ACTION_DIM,):
                raise ValueError(
                    f"iim_sam: '{ACTION}' must have shape ({ACTION_DIM},), the features say {shape}"
                )
