"""What the simulator and the robot share, as data: the action vector (``actions``), the 19-keypoint
skeleton (``skeleton``), the primitives' geometry and the one arm order (``primitives``), the camera rig
(``cameras``) and the layout of ``environment_state`` (``state``).

This package sits at the bottom of the project: it imports numpy, scipy and ``geometry.camera`` only (no
MuJoCo, no OpenCV), so the LeRobot plugins can read it at start-up."""
