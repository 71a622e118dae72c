"""``RobotStateToAgentPosStep``: the ``dual_kinova`` joint state as the env's ``agent_pos``, a processor step
of ``iim``'s preprocessor. Registered when the plugin is imported (a saved pipeline names it), so this module
imports nothing heavy."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from iim_lerobot.kinematics.robot_state import AGENT_POS_DIM, ROBOT_STATE_DIM, agent_pos_from_robot_state
from lerobot.configs.types import PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry
from lerobot.utils.constants import OBS_STATE


@dataclass
@ProcessorStepRegistry.register(name="iim_robot_state_to_agent_pos")
class RobotStateToAgentPosStep(ObservationProcessorStep):
    """``observation.state`` of the ``dual_kinova`` robot (12 joint angles, 2 gripper positions: (B, 14))
    becomes the env's ``agent_pos`` layout (B, 8) by forward kinematics (``iim_lerobot.kinematics.
    robot_state``); the env's own (B, 8) passes unchanged; any other width is an error naming it."""

    def __post_init__(self) -> None:
        self._kinematics: Any = None

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        state = observation.get(OBS_STATE)
        if state is None:
            return observation  # the policy names the missing key
        width = int(state.shape[-1])
        if width == AGENT_POS_DIM:
            return observation
        if width != ROBOT_STATE_DIM:
            raise ValueError(
                f"iim: '{OBS_STATE}' has {width} values; it reads the env's agent_pos ({AGENT_POS_DIM}) or "
                f"the dual_kinova joint state ({ROBOT_STATE_DIM})"
            )
        if self._kinematics is None:
            from iim_lerobot.kinematics.ik import DualArmKinematics

            self._kinematics = DualArmKinematics()
        t = torch.as_tensor(state)
        pos = agent_pos_from_robot_state(t.detach().cpu().double().numpy(), self._kinematics)
        out = dict(observation)
        out[OBS_STATE] = torch.from_numpy(pos.astype(np.float32)).to(t.device)
        return out

    def get_config(self) -> dict[str, Any]:
        return {}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        if OBS_STATE in obs and tuple(obs[OBS_STATE].shape) == (ROBOT_STATE_DIM,):
            obs[OBS_STATE] = PolicyFeature(type=obs[OBS_STATE].type, shape=(AGENT_POS_DIM,))
        return {**features, PipelineFeatureType.OBSERVATION: obs}
