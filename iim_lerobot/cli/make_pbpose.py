"""``iim-make-pbpose``: generate the PBPose-style keypoint dataset from the simulated bag world.

Example::

    iim-make-pbpose --root data/pbpose                  # the paper's size: 43,200 images, a worker per core
    iim-make-pbpose --root data/small --scenes-per-variant 40 --views 12 --image-size 120x160
    iim-make-pbpose --root data/pbpose --coco data/pbpose_coco          # plus COCO JSON of every split
    iim-make-pbpose --root data/pbpose --export-only --coco out --splits test grey
    iim-make-pbpose --root data/pbpose --export-only --push-to-hub --repo-id USER/pbpose   # an existing one

Each scene (one LeRobot episode) is a new simulated bag state: variant, filler, placement (upright or
dropped), optionally lifted on both grippers, table texture; each of its frames a random camera view
under random light. Everything follows from ``--seed`` (see ``iim_lerobot.perception.pbpose`` and
``datasets/pbpose.md``); the output does not depend on ``--workers``. Interrupted, the same command
resumes: the scenes are written in shards of 40 (``<root>.parts/``), the finished ones are kept.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")

from iim_lerobot.perception.pbpose import FILLER_NAMES, VARIANT_NAMES, PBPoseConfig  # noqa: E402


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"size {text!r} must be HEIGHTxWIDTH, e.g. 120x160") from e
    return h, w


def build_parser() -> argparse.ArgumentParser:
    d = PBPoseConfig()
    ap = argparse.ArgumentParser(prog="iim-make-pbpose", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--root", required=True, help="dataset folder to create (or to resume, after an interruption)"
    )
    ap.add_argument(
        "--repo-id",
        default="local/pbpose",
        help="LeRobot repo id written into the dataset (USER/NAME with --push-to-hub)",
    )
    ap.add_argument("--variants", nargs="+", default=list(d.variants), choices=list(VARIANT_NAMES))
    ap.add_argument("--scenes-per-variant", type=int, default=d.scenes_per_variant)
    ap.add_argument("--views", type=int, default=d.views_per_scene, help="camera views per scene")
    ap.add_argument(
        "--image-size", type=_size, default=d.image_size, help="HEIGHTxWIDTH (default: the side views' size)"
    )
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--p-standing", type=float, default=d.p_standing)
    ap.add_argument("--p-in-air", type=float, default=d.p_in_air)
    ap.add_argument(
        "--p-adjusted", type=float, default=d.p_adjusted, help="share of dropped scenes the expert adjusts"
    )
    ap.add_argument("--max-adjust-steps", type=int, default=d.max_adjust_steps)
    ap.add_argument("--adjust-to-end", action="store_true", help="adjusted scenes run to the expert's end")
    ap.add_argument("--p-rig-view", type=float, default=d.p_rig_view, help="share of rig camera views")
    ap.add_argument("--fillers", nargs="+", default=list(d.fillers), choices=list(FILLER_NAMES))
    ap.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1, help="render scenes in this many processes"
    )
    ap.add_argument("--coco", default=None, help="also export COCO keypoints JSON + PNGs into this folder")
    ap.add_argument("--splits", nargs="+", default=None, help="splits to export (default: all of them)")
    ap.add_argument("--export-only", action="store_true", help="only export an existing dataset to COCO")
    ap.add_argument(
        "--push-to-hub",
        action="store_true",
        help="push the dataset to the Hub as --repo-id USER/NAME, with the card of datasets/pbpose.md",
    )
    ap.add_argument("--private", action="store_true", help="push as a private dataset")
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import datasets
    from iim_lerobot.perception.coco import export_coco
    from iim_lerobot.perception.pbpose import read_sidecar, write_dataset

    datasets.disable_progress_bars()  # one bar per saved episode otherwise
    root = Path(args.root)
    if args.push_to_hub:
        from iim_lerobot.hub import check_push_repo_id

        check_push_repo_id(args.repo_id)
    if not args.export_only:
        cfg = PBPoseConfig(
            variants=tuple(args.variants),
            scenes_per_variant=args.scenes_per_variant,
            views_per_scene=args.views,
            image_size=tuple(args.image_size),
            seed=args.seed,
            p_standing=args.p_standing,
            p_in_air=args.p_in_air,
            p_adjusted=args.p_adjusted,
            max_adjust_steps=args.max_adjust_steps,
            adjust_to_end=args.adjust_to_end,
            p_rig_view=args.p_rig_view,
            fillers=tuple(args.fillers),
        ).validate()
        t0 = time.perf_counter()
        try:
            write_dataset(cfg, args.repo_id, root, workers=args.workers, progress=not args.quiet)
        except (FileExistsError, ValueError) as e:
            raise SystemExit(str(e)) from e
        n = cfg.num_scenes * cfg.views_per_scene
        print(f"wrote {n} images of {cfg.num_scenes} scenes to {root} in {time.perf_counter() - t0:.0f}s")
    if args.coco:
        side = read_sidecar(root)
        for split in args.splits or list(side["splits"]):
            if side["splits"].get(split) == []:
                continue
            path = export_coco(root, args.coco, split, repo_id=args.repo_id)
            print(f"COCO {split}: {path}")
    if args.push_to_hub:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from iim_lerobot.hub import push_dataset

        if not (root / "meta" / "info.json").is_file():
            raise SystemExit(f"{root} holds no LeRobot dataset (no meta/info.json) to push")
        push_dataset(LeRobotDataset(args.repo_id, root=root), "pbpose", private=args.private)
        print(f"pushed {root} to the Hub as {args.repo_id}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
