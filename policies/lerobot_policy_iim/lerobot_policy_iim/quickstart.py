"""``iim-quickstart``: the README's main job, the whole IIM loop at a small size next to the oracle.

It runs ``iim-benchmark table1 --quick`` with the rows ``IIM`` and ``oracle`` in ``--output-dir``
(default ``outputs/quickstart``): a small PBPose set and a briefly trained keypoint detector f, one expert
demonstration per trained bag (white, red, black), keypoint annotation, brief training of G, φ and the
knot primitives (the parts these rows run), then whole-task episodes on a trained and the held-out bag and
knot-task episodes for both rows, the Table 1 layout, Fig. 7 and a strip of one IIM episode. At this size
the learned rows are a smoke run of the pipeline, not a result: ``iim-benchmark table1`` is the
experiment. The expert alone on every variant: ``python -m iim_lerobot.cli.quickstart``.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="iim-quickstart", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--output-dir", type=Path, default=Path("outputs/quickstart"))
    ap.add_argument("--eval-bags", nargs="+", default=["white", "grey"])
    args = ap.parse_args(argv)
    from .table1 import main as table1

    argv = ["--quick", "--output-dir", str(args.output_dir), "--rows", "IIM", "oracle"]
    return table1([*argv, "--eval-bags", *args.eval_bags])


if __name__ == "__main__":
    raise SystemExit(main())
