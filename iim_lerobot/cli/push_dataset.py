"""``iim-push-dataset``: push a local LeRobot dataset of this project to the Hub with the project's card.

Example::

    lerobot-record --robot.type=dual_kinova ... --dataset.repo_id=USER/iim_demos_white \\
        --dataset.root=data/iim_demos_white --dataset.push_to_hub=false
    iim-push-dataset --root data/iim_demos_white --repo-id USER/iim_demos_white --card iim_demos

``lerobot-record --dataset.push_to_hub=true`` uploads LeRobot's template card (LeRobot's recording script
offers a plugin no hook into its push); this command uploads the same files with the card of
``datasets/<card>.md`` (``iim_lerobot.hub.push_dataset``). ``iim-record-demos`` and ``iim-make-pbpose``
push with their card themselves (``--push-to-hub``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from iim_lerobot.hub import DATASET_CARDS, check_push_repo_id


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="iim-push-dataset", description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, required=True, help="the local dataset (holds meta/info.json)")
    ap.add_argument("--repo-id", required=True, help="the Hub repo id to push to, USER/NAME")
    ap.add_argument("--card", choices=sorted(DATASET_CARDS), required=True, help="the card to upload")
    ap.add_argument("--private", action="store_true", help="push as a private dataset")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    check_push_repo_id(args.repo_id)
    if not (args.root / "meta" / "info.json").is_file():
        raise SystemExit(f"--root {args.root} holds no LeRobot dataset (no meta/info.json) to push")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from iim_lerobot.hub import push_dataset

    push_dataset(LeRobotDataset(args.repo_id, root=args.root), args.card, private=args.private)
    print(f"pushed {args.root} to the Hub as {args.repo_id} with the {args.card} card")
    return 0


if __name__ == "__main__":
    sys.exit(main())
