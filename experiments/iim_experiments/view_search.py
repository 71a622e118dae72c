"""``view_search``: print the reachable side-view positions of the left wrist camera nearest to the rig's
15 views, as the lines of ``VIEW_POSITIONS`` in ``lerobot_robot_dual_kinova.config_dual_kinova``.

Run it again after a base pose or the TCP changes, and paste its output over the stored positions (about a
minute: one IK search per candidate position). The search itself is
``lerobot_robot_dual_kinova.view_search.search_view_positions``.
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv: list[str] | None = None) -> int:
    """Print the reachable view positions nearest to the rig's 15 (paste them into ``VIEW_POSITIONS``)."""
    argparse.ArgumentParser(prog="view_search", description=__doc__.split("\n\n")[0]).parse_args(argv)
    from lerobot_robot_dual_kinova.view_search import search_view_positions

    from iim_lerobot.kinematics.ik import DualArmKinematics
    from iim_lerobot.task.cameras import SIDE_TARGET, side_view_positions

    rig = side_view_positions(15)
    pos, _ = search_view_positions(DualArmKinematics(), rig, SIDE_TARGET)
    for i, (p, r) in enumerate(zip(pos, rig, strict=True)):
        shift = float(np.linalg.norm(p - r))
        print(f"    ({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}),  # side_{i:02d}, {shift:.3f} m from the rig's")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
