"""Pre/post-processing of ``iim``: LeRobot's standard steps with identity normalisation (every part scales
its own inputs; the actions are metres and radians), plus ``RobotStateToAgentPosStep``: on the
``dual_kinova`` robot the loop reads the grippers' positions and held flags from the joint state, so that the
same bundle runs under ``lerobot-eval --env.type=plastic_bag`` and ``lerobot-record --robot.type=dual_kinova
--policy.path=...``."""

from __future__ import annotations

import torch
from lerobot.processor import AddBatchDimensionProcessorStep

from lerobot_policy_iim.iim.configuration_iim import IIMConfig
from lerobot_policy_iim.processor_common import PrePost, make_standard_pre_post_processors
from lerobot_policy_iim.processor_robot_state import RobotStateToAgentPosStep


def make_iim_pre_post_processors(
    config: IIMConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> PrePost:
    pre, post = make_standard_pre_post_processors(config, dataset_stats)
    # after the batch dimension is added, before the device move (forward kinematics runs on the CPU)
    at = next(i for i, s in enumerate(pre.steps) if isinstance(s, AddBatchDimensionProcessorStep)) + 1
    pre.steps.insert(at, RobotStateToAgentPosStep())
    return pre, post
