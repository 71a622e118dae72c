"""Pre/post-processing of ``iim_keypoint``: LeRobot's standard steps; normalisation is identity (the model
scales its images itself and the keypoint targets are pixels), so a checkpoint reads any dataset's images.

The keypoint targets travel as ``observation.keypoints`` (a STATE feature, identity-normalised) because only
``observation.*`` keys reach ``forward``; the factor labels (``label.*``) are dropped by the pipeline.
"""

from __future__ import annotations

import torch

from lerobot_policy_iim.keypoint.configuration_iim_keypoint import IIMKeypointConfig
from lerobot_policy_iim.processor_common import PrePost, make_standard_pre_post_processors


def make_iim_keypoint_pre_post_processors(
    config: IIMKeypointConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> PrePost:
    return make_standard_pre_post_processors(config, dataset_stats)
