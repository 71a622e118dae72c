"""Pre/post-processing of ``iim``: LeRobot's standard steps with identity normalisation (every part scales
its own inputs; the actions are metres and radians)."""

from __future__ import annotations

import torch

from .configuration_iim import IIMConfig
from .processor_common import PrePost, make_standard_pre_post_processors


def make_iim_pre_post_processors(
    config: IIMConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> PrePost:
    return make_standard_pre_post_processors(config, dataset_stats)
