"""What the two teleoperators share: they emit one macro-action vector per step (the layout of
``iim_lerobot.task.actions``), need no calibration, take no feedback and find the connected robot at each
``get_action`` (LeRobot's teleoperator API passes no observation)."""

from __future__ import annotations

from typing import Any

import numpy as np
from iim_lerobot.task import actions as A
from lerobot.teleoperators.teleoperator import Teleoperator
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError


class MacroActionTeleop(Teleoperator):
    """A teleoperator whose action is the macro-action vector, keyed by ``ACTION_NAMES``."""

    def __init__(self, config: Any):
        super().__init__(config)
        self.config = config
        self._connected = False

    @property
    def action_features(self) -> dict[str, type]:
        return {k: float for k in A.ACTION_NAMES}

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_calibrated(self) -> bool:
        return True

    def connect(self, calibrate: bool = True) -> None:
        # The robot is looked up at each get_action: lerobot-record connects the robot first, but a script
        # may connect in either order.
        if self._connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected")
        self._connected = True

    def calibrate(self) -> None:
        """Nothing to calibrate: the robot's own calibration is used."""

    def configure(self) -> None:
        """Nothing to configure."""

    def require_connected(self) -> None:
        if not self._connected:
            raise DeviceNotConnectedError(f"{self} is not connected")

    @staticmethod
    def as_action(vec: np.ndarray) -> dict[str, float]:
        """The vector as LeRobot's action dict."""
        return {k: float(vec[i]) for i, k in enumerate(A.ACTION_NAMES)}

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        """No feedback."""

    def disconnect(self) -> None:
        self.require_connected()
        self._connected = False
