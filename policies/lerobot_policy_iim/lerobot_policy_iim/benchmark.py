"""``iim-benchmark``: every measurement of the project behind one command.

    iim-benchmark [sim options]         the bag world's figures (wall time per primitive, render ms, DI
                                        rate, expert ASR): ``iim_lerobot.cli.benchmark``
    iim-benchmark table1 [--quick] ...  the paper's Table 1 and Fig. 7 in simulation (``table1``)
    iim-benchmark decision-time ...     one IIM decision's time by part, beside the exhaustive SfM
                                        (``decision_time``)
    iim-benchmark end-step ...          the learned end step from a detector at the expert's end states,
                                        beside the exact keypoints' (``end_step``)

The command lives in the policy plugin because two of its parts train and run policies; the core library
never imports a plugin.
"""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "table1":
        from .table1 import main as table1

        return table1(argv[1:])
    if argv and argv[0] == "decision-time":
        from .decision_time import main as decision_time

        return decision_time(argv[1:])
    if argv and argv[0] == "end-step":
        from .end_step import main as end_step

        return end_step(argv[1:])
    from iim_lerobot.cli.benchmark import main as sim

    return sim(argv) or 0


if __name__ == "__main__":
    raise SystemExit(main())
