"""The experiments of iim-lerobot: the paper's measurements and the commands that run them.

This is the one distribution that imports both LeRobot plugins (``lerobot_policy_iim``,
``lerobot_robot_dual_kinova``) besides the core library; nothing imports it. Commands: ``iim-benchmark``
(``benchmark``: the world's figures, ``table1``, ``decision-time``, ``end-step``, ``perception``,
``reachability``, ``view-search``), ``iim-quickstart`` (``quickstart``) and ``iim-eval-keypoints``
(``eval_keypoints``). Shared: one training loop (``training``: lerobot-train's update step) and one
rollout helper (``rollout``).
"""
