"""LeRobot plugin for the dual Kinova Gen3 robot.

Empty for now: the ``dual_kinova`` robot config, its sim / Kortex backends and the ``iim_expert`` /
``iim_click`` teleoperators are the robot issue's work. Nothing is registered yet, on purpose: a robot
type that cannot move anything would mislead ``lerobot-record`` users.
"""
