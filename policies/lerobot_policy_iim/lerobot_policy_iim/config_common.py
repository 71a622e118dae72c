"""What the iim policy configs share: identity normalization, single-frame inputs and AdamW with a cosine
schedule."""

from __future__ import annotations

from lerobot.configs.types import NormalizationMode
from lerobot.optim.optimizers import AdamWConfig, OptimizerConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig, LRSchedulerConfig


def identity_normalization() -> dict[str, NormalizationMode]:
    """``normalization_mapping`` of every iim config: identity for every feature type. Each model scales its
    own images; keypoints are pixels, goals and grasp points metres, the category rides in ``action[0]``,
    and all must reach the losses and the env unchanged (the normalizer would also cast the label through
    the stats dtype, and the action stats mix the knot goals with the zeros other kinds write there)."""
    return {k: NormalizationMode.IDENTITY for k in ("VISUAL", "STATE", "ENV", "ACTION")}


class SingleFrameAdamWPresets:
    """Mixin for a ``PreTrainedConfig`` dataclass with fields ``lr``, ``weight_decay``, ``grad_clip_norm``,
    ``warmup_steps`` and ``decay_steps``; list it before ``PreTrainedConfig`` in the bases.

    Every iim model decides from the current frame alone (no observation or action history, no chunks),
    and trains with AdamW, a linear warm-up and a cosine decay to 1 % of the peak rate."""

    lr: float
    weight_decay: float
    grad_clip_norm: float
    warmup_steps: int
    decay_steps: int

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> OptimizerConfig:
        return AdamWConfig(lr=self.lr, weight_decay=self.weight_decay, grad_clip_norm=self.grad_clip_norm)

    def get_scheduler_preset(self) -> LRSchedulerConfig | None:
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.warmup_steps,
            num_decay_steps=self.decay_steps,
            peak_lr=self.lr,
            decay_lr=self.lr * 0.01,
        )
