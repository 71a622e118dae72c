"""LeRobot plugin of iim-lerobot.

Importing this package (LeRobot does it for every installed ``lerobot_policy_*`` distribution) registers:

- ``EnvConfig`` ``plastic_bag`` (``env_config.PlasticBagEnv``): the simulated bag world;
- ``PreTrainedConfig`` ``iim_oracle`` (``IIMOracleConfig``): the privileged simulation expert;
- ``PreTrainedConfig`` ``iim_keypoint`` (``IIMKeypointConfig``): the RLE keypoint detector f (train it with
  ``lerobot-train --policy.type=iim_keypoint`` on a PBPose dataset; detect with
  ``IIMKeypointPolicy.predict_keypoints(images)``);
- ``iim_sam``, ``iim_gcn``, ``iim_primitive``, ``iim_vbe``: the spatial action maps, the task-progress GCN,
  the learned knot primitives and the VBE baselines' image classifier (registered at the end of this file);
- ``iim``: the whole decision loop from observations, composed of three strategies (progress, pick, knot
  goal), so each of the paper's rows (IIM, DI, RP, VBE-S, VBE-T, HKT) is one ``--policy.baseline`` value.

One sub-package per policy, as LeRobot's own tree (``keypoint/``, ``sam/``, ``gcn/``, ``primitive/``,
``vbe/``, ``oracle/``, ``iim/``), each with ``configuration_<type>.py``, ``modeling_<type>.py`` and
``processor_<type>.py``. LeRobot finds the policy class and processor factory of a type by module name
(``configuration_x`` -> ``modeling_x`` / ``processor_x``), so only the configurations are imported here.
"""

from __future__ import annotations

from typing import Any

from .env_config import PlasticBagEnv
from .keypoint.configuration_iim_keypoint import IIMKeypointConfig
from .oracle.configuration_iim_oracle import IIMOracleConfig

__all__ = [
    "IIMKeypointConfig",
    "IIMKeypointPolicy",
    "IIMOracleConfig",
    "IIMOraclePolicy",
    "PlasticBagEnv",
    "make_iim_keypoint_pre_post_processors",
    "make_iim_oracle_pre_post_processors",
]


def __getattr__(name: str) -> Any:
    if name == "IIMOraclePolicy":
        from .oracle.modeling_iim_oracle import IIMOraclePolicy

        return IIMOraclePolicy
    if name == "make_iim_oracle_pre_post_processors":
        from .oracle.processor_iim_oracle import make_iim_oracle_pre_post_processors

        return make_iim_oracle_pre_post_processors
    if name == "IIMKeypointPolicy":
        from .keypoint.modeling_iim_keypoint import IIMKeypointPolicy

        return IIMKeypointPolicy
    if name == "make_iim_keypoint_pre_post_processors":
        from .keypoint.processor_iim_keypoint import make_iim_keypoint_pre_post_processors

        return make_iim_keypoint_pre_post_processors
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# --- iim, iim_sam, iim_gcn, iim_primitive, iim_vbe ---
# Registers the configs of the whole loop (``iim``, with the paper's baselines as switches), φ (spatial
# action maps), G (task progress GCN), the learned knot primitives and the VBE image classifier; their
# policies live in the matching modeling_* modules (found by LeRobot).
from .gcn.configuration_iim_gcn import IIMGcnConfig as IIMGcnConfig  # noqa: E402
from .iim.configuration_iim import IIMConfig as IIMConfig  # noqa: E402
from .primitive.configuration_iim_primitive import IIMPrimitiveConfig as IIMPrimitiveConfig  # noqa: E402

# A saved iim preprocessor names this step: it must be registered before LeRobot loads one.
from .processor_robot_state import RobotStateToAgentPosStep as RobotStateToAgentPosStep  # noqa: E402
from .sam.configuration_iim_sam import IIMSamConfig as IIMSamConfig  # noqa: E402
from .vbe.configuration_iim_vbe import IIMVbeConfig as IIMVbeConfig  # noqa: E402
