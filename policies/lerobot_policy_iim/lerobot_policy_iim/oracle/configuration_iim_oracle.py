"""Config of ``iim_oracle``: the privileged simulation expert as a LeRobot policy (no learning)."""

from __future__ import annotations

from dataclasses import dataclass, field

from iim_lerobot.task.actions import ACTION_DIM
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.utils.constants import ACTION, OBS_ENV_STATE

from lerobot_policy_iim.config_common import UntrainedPresets, identity_normalization


@PreTrainedConfig.register_subclass("iim_oracle")
@dataclass
class IIMOracleConfig(UntrainedPresets, PreTrainedConfig):
    """The oracle reads the simulator's ground truth and returns the expert's macro action.

    It is the upper reference of the benchmark and the teacher that records demonstrations; it needs
    ``observation.environment_state`` (``iim_lerobot.task.state``) and outputs ``action`` of length
    ``iim_lerobot.task.actions.ACTION_DIM``. Nothing is trained: ``forward`` raises, the optimizer and
    scheduler presets exist only because ``PreTrainedConfig`` declares them abstract.

    ``device`` defaults to ``cuda`` when a GPU is there, else ``cpu``; ``push_to_hub`` to false. LeRobot's
    "built from scratch (random weights)" warning of ``lerobot-eval`` is dropped for this policy.

    Args:
        normalization_mapping: feature type -> normalization; identity everywhere, because the expert
            works on the raw state in metres and its actions are metres and radians.
    """

    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=identity_normalization)

    def validate_features(self) -> None:
        """Require the privileged state in the inputs and a flat macro action of ``ACTION_DIM``."""
        if self.input_features and OBS_ENV_STATE not in self.input_features:
            raise ValueError(
                f"iim_oracle needs '{OBS_ENV_STATE}' in its input features (the plastic_bag env has it); "
                f"got {sorted(self.input_features)}"
            )
        if self.output_features and ACTION in self.output_features:
            shape = tuple(self.output_features[ACTION].shape)
            if shape != (ACTION_DIM,):
                raise ValueError(
                    f"iim_oracle outputs actions of shape ({ACTION_DIM},), the features say {shape}"
                )
