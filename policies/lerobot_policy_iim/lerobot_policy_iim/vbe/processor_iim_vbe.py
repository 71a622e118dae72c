"""Pre/post-processing of ``iim_vbe``: LeRobot's standard steps, normalisation identity (the model resizes
and scales the images itself; the category label travels in ``action[0]`` unchanged).
"""

from __future__ import annotations

import torch

from lerobot_policy_iim.processor_common import PrePost, make_standard_pre_post_processors
from lerobot_policy_iim.vbe.configuration_iim_vbe import IIMVbeConfig


def make_iim_vbe_pre_post_processors(
    config: IIMVbeConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> PrePost:
    return make_standard_pre_post_processors(config, dataset_stats)
