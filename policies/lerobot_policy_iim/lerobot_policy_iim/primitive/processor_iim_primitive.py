"""Pre/post-processing of ``iim_primitive``: LeRobot's standard steps, normalisation identity (the model
scales its wrist images itself; the knot goals in ``action`` must reach the Huber loss in metres).
"""

from __future__ import annotations

import torch

from lerobot_policy_iim.primitive.configuration_iim_primitive import IIMPrimitiveConfig
from lerobot_policy_iim.processor_common import PrePost, make_standard_pre_post_processors


def make_iim_primitive_pre_post_processors(
    config: IIMPrimitiveConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> PrePost:
    return make_standard_pre_post_processors(config, dataset_stats)
