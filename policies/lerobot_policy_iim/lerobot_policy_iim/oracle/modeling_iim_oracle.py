"""``iim_oracle``: the privileged simulation expert wrapped as a LeRobot policy."""

from __future__ import annotations

import numpy as np
import torch
from iim_lerobot.task.actions import ACTION_DIM
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_ENV_STATE
from torch import Tensor

from lerobot_policy_iim.hub import IIMCardMixin
from lerobot_policy_iim.oracle.configuration_iim_oracle import IIMOracleConfig


class IIMOraclePolicy(IIMCardMixin, PreTrainedPolicy):
    """Maps each row of ``observation.environment_state`` to the expert's macro action.

    The oracle has no parameters or buffers at all: ``save_pretrained`` writes an empty
    ``model.safetensors`` (checked with safetensors here), so no dummy tensor is needed.
    """

    config_class = IIMOracleConfig
    name = "iim_oracle"

    def __init__(self, config: IIMOracleConfig, **kwargs) -> None:
        # make_policy passes dataset_stats / dataset_meta when built from a dataset: nothing to use here.
        super().__init__(config)
        config.validate_features()
        self.config = config

    def get_optim_params(self) -> dict:
        return {}

    def reset(self) -> None:
        """The expert is a function of the current state: nothing to reset between episodes."""

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, D) float32 environment state -> (B, ACTION_DIM) float32 actions on the state's device."""
        from iim_lerobot.expert import expert_action_from_state  # lazy: imports the simulator

        if OBS_ENV_STATE not in batch:
            raise KeyError(
                f"iim_oracle needs '{OBS_ENV_STATE}' in the batch (the plastic_bag env provides it); "
                f"got keys {sorted(batch)}"
            )
        state = batch[OBS_ENV_STATE]
        if state.ndim == 1:
            state = state.unsqueeze(0)
        rows = state.detach().to("cpu", torch.float32).numpy()
        actions = np.stack([np.asarray(expert_action_from_state(row), dtype=np.float32) for row in rows])
        if actions.shape != (rows.shape[0], ACTION_DIM):
            raise ValueError(
                f"expert returned actions of shape {actions.shape[1:]}, expected ({ACTION_DIM},)"
            )
        return torch.from_numpy(actions).to(state.device)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """A chunk of one action: (B, 1, ACTION_DIM)."""
        return self.select_action(batch).unsqueeze(1)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict | None]:
        raise NotImplementedError(
            "iim_oracle is the privileged simulation expert and is not trained: use it with lerobot-eval "
            "or to record demonstrations, and train iim_keypoint / iim_sam / iim_gcn / iim_primitive instead."
        )
