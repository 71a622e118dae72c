"""Pre/post-processing of ``iim_oracle``: LeRobot's standard steps, all identity for the raw-state expert."""

from __future__ import annotations

import torch

from lerobot_policy_iim.oracle.configuration_iim_oracle import IIMOracleConfig
from lerobot_policy_iim.processor_common import PrePost, make_standard_pre_post_processors


def make_iim_oracle_pre_post_processors(
    config: IIMOracleConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> PrePost:
    return make_standard_pre_post_processors(config, dataset_stats)
