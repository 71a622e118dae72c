"""``iim-benchmark``: every measurement of the project behind one command.

    iim-benchmark [world options]       the bag world's figures (wall time per primitive, render ms, DI
    iim-benchmark world ...             rate, expert ASR): ``world_figures``
    iim-benchmark table1 [--quick] ...  the paper's Table 1 and Fig. 7 in simulation (``table1``)
    iim-benchmark decision-time ...     one IIM decision's time by part, beside the exhaustive SfM
                                        (``decision_time``)
    iim-benchmark end-step ...          the learned end step from a detector at the expert's end states,
                                        beside the exact keypoints' (``end_step``)
    iim-benchmark perception ...        keypoint triangulation, ring planes and SfM grasp depth on the sim
                                        bag (``measure_perception``)
    iim-benchmark reachability ...      the arms' reach over the workspace, as numbers and a PNG map
                                        (``reachability``)
    iim-benchmark view-search           the reachable side-view positions nearest to the rig's 15
                                        (``view_search``)
    iim-benchmark knot-view ...         which image the knot primitive should see: goals from each view
                                        pair judged on held-out demonstrations (``knot_view``)
    iim-benchmark grasps ...            where φ's grasps close (handle, body, bottom seal, nothing) on
                                        held-out expert states, beside the expert's and RP's (``grasps``)
    iim-benchmark loops ...             how open the handle loops are after the drop and where the bag
                                        stands, and the dropped bag's footprint (``loops``)
    iim-benchmark set-down ...          where the expert's pick-and-places leave the bag: standing, on
                                        its bottom, let go in the air (``set_down``)

The command lives in ``iim_experiments``, the one distribution that imports both plugins; the core library
and the plugins never import it.
"""

from __future__ import annotations

import importlib
import sys

# subcommand -> module of iim_experiments with a ``main(argv) -> int``
SUBCOMMANDS = {
    "world": "world_figures",
    "table1": "table1",
    "decision-time": "decision_time",
    "end-step": "end_step",
    "perception": "measure_perception",
    "reachability": "reachability",
    "view-search": "view_search",
    "loops": "loops",
    "knot-view": "knot_view",
    "grasps": "grasps",
    "set-down": "set_down",
}


def main(argv: list[str] | None = None) -> int:
    """Run the subcommand ``argv[0]`` names on the rest; without one, the world's figures on all of it."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-h", "--help"):
        print(__doc__)
    if argv and argv[0] in SUBCOMMANDS:
        name, argv = SUBCOMMANDS[argv[0]], argv[1:]
    else:
        name = SUBCOMMANDS["world"]
    module = importlib.import_module(f"iim_experiments.{name}")
    return module.main(argv) or 0


if __name__ == "__main__":
    raise SystemExit(main())
