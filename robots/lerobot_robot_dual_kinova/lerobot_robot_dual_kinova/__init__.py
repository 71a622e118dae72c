"""LeRobot plugin of iim-lerobot: the dual Kinova Gen3 robot and two teleoperators.

Importing this package registers (LeRobot 0.4.4 imports every installed distribution whose name starts with
``lerobot_robot_``, ``lerobot_teleoperator_``, ``lerobot_camera_`` or ``lerobot_policy_`` at the start of each
``lerobot-*`` command, see ``lerobot/utils/import_utils.py: register_third_party_plugins``; any of those
prefixes imports the package, and the registration happens in the imported modules, so teleoperators need no
distribution of their own):

- ``RobotConfig`` ``dual_kinova`` (:class:`DualKinovaConfig`, backend ``sim`` :class:`SimBackendConfig` or
  ``kortex`` :class:`KortexBackendConfig`) -> device :class:`DualKinova`;
- ``TeleoperatorConfig`` ``iim_expert`` (:class:`IimExpertTeleopConfig`) -> :class:`IimExpertTeleop`;
- ``TeleoperatorConfig`` ``iim_click`` (:class:`IimClickTeleopConfig`) -> :class:`IimClickTeleop`.

LeRobot builds the device of a config by name (``make_device_from_device_class``: ``FooConfig`` -> ``Foo``,
looked up in this package first), so the device classes are attributes of this package; they are imported
lazily (``__getattr__``) because they pull in placo, MuJoCo and the env, which plugin discovery should not pay
for.
"""

from __future__ import annotations

from typing import Any

from .config_dual_kinova import (
    DualKinovaBackendConfig,
    DualKinovaConfig,
    KortexBackendConfig,
    SimBackendConfig,
)
from .teleop_iim_click import IimClickTeleop, IimClickTeleopConfig
from .teleop_iim_expert import IimExpertTeleop, IimExpertTeleopConfig

__all__ = [
    "DualKinova",
    "DualKinovaBackendConfig",
    "DualKinovaConfig",
    "IimClickTeleop",
    "IimClickTeleopConfig",
    "IimExpertTeleop",
    "IimExpertTeleopConfig",
    "KortexBackendConfig",
    "SimBackendConfig",
]


def __getattr__(name: str) -> Any:
    if name == "DualKinova":
        from .dual_kinova import DualKinova

        return DualKinova
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
