"""Pre/post-processing of ``iim_gcn``: LeRobot's standard steps, normalisation identity (the model scales
the keypoint pixels by the view size itself; the category label travels in ``action[0]`` unchanged).
"""

from __future__ import annotations

import torch

from lerobot_policy_iim.gcn.configuration_iim_gcn import IIMGcnConfig
from lerobot_policy_iim.processor_common import PrePost, make_standard_pre_post_processors


def make_iim_gcn_pre_post_processors(
    config: IIMGcnConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> PrePost:
    return make_standard_pre_post_processors(config, dataset_stats)
