"""Pre/post-processing of ``iim_sam``: LeRobot's standard steps, normalisation identity (the model segments
and scales the raw top-down image itself, and the grasp targets in ``action`` are metres and radians).
"""

from __future__ import annotations

import torch

from lerobot_policy_iim.processor_common import PrePost, make_standard_pre_post_processors
from lerobot_policy_iim.sam.configuration_iim_sam import IIMSamConfig


def make_iim_sam_pre_post_processors(
    config: IIMSamConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> PrePost:
    return make_standard_pre_post_processors(config, dataset_stats)
