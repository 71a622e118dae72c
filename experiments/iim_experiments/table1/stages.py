"""Table 1's sizes, constants and resumable stages: ``stages.json`` and the recordings a rerun keeps."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

TRAINED_BAGS = ("white", "red", "black")
HELD_OUT_BAG = "grey"
ROWS = ("DI", "RP", "VBE-S", "VBE-T", "HKT", "IIM", "oracle")
ROW_BASELINE = {"DI": "di", "RP": "rp", "VBE-S": "vbe_s", "VBE-T": "vbe_t", "HKT": "hkt", "IIM": "iim"}
KNOT_ROWS = ("HKT", "IIM", "oracle")  # the other rows knot with IIM's primitives: their KSR is IIM's
EVAL_SEED = 100_000  # evaluation drops never coincide with demonstration drops
DEMO_TASK = "Knot the plastic bag (simulated IIM demonstration)"


@dataclass(frozen=True)
class Size:
    pbpose_scenes: int  # per variant
    pbpose_views: int
    keypoint_steps: int
    demos: int  # successful demonstrations per trained bag
    part_steps: int
    sam_steps: int
    batch_size: int
    episodes: int  # whole-task episodes per trained bag and row
    grey_episodes: int
    knot_episodes: int  # knot-task episodes per bag (trained and grey) for the knot rows
    # Extra expert knot episodes from the in-air start per trained bag, for iim_primitive only. The paper's
    # 100 demonstrations give 300 knot frames per action; a smaller run overfits its few (60 frames: test
    # error above the mean goal's), and a knot episode costs a fraction of a whole demonstration.
    knot_demos: int = 0
    # Percent of PBPose's dropped scenes the expert adjusts first (``PBPoseConfig.p_adjusted``). They make f
    # better at the loop's own states (see datasets/pbpose.md) and cost 1-6 expert steps each: two thirds of
    # a small set's generation time.
    pbpose_adjusted_pct: int = 50


SIZES = {
    "quick": Size(2, 3, 30, 1, 30, 3, 4, 1, 1, 1, 1, pbpose_adjusted_pct=0),
    # φ's step is the costly one (16 rotated copies of each image through the FCN, ~5 s per batch of 8 on
    # one core), so it gets fewer, smaller steps than the other parts
    "full": Size(40, 12, 2400, 100, 1500, 400, 32, 20, 20, 20, 0),
}


class Stages:
    """``stages.json``: which stages are done, what they covered and how long they took.

    A stage records what it covered (``covers``: counts such as the demonstrations per bag, or the set of
    parts trained). A rerun skips it only when that covers the rerun's own needs, so a rerun with more rows
    trains the parts they add and one with more demonstrations records them and trains the parts again. The
    stages themselves skip the bags and parts already on disk, so a redone stage costs only what is new."""

    def __init__(self, out: Path):
        self.path = out / "stages.json"
        self.data: dict[str, Any] = json.loads(self.path.read_text()) if self.path.exists() else {}

    def done(self, name: str, covers: dict[str, Any] | None = None) -> bool:
        """Whether stage ``name`` ran and covered ``covers`` (every count at least, every set a superset);
        a record without ``covers`` counts as done only when nothing is asked of it."""
        rec = self.data.get(name)
        if rec is None:
            return False
        have = rec.get("covers", {})
        for key, need in (covers or {}).items():
            if key not in have:
                return False
            if isinstance(need, list | tuple | set) and not set(need) <= set(have[key]):
                return False
            if isinstance(need, int | float) and have[key] < need:
                return False
        return True

    def mark(
        self, name: str, wall_s: float, covers: dict[str, Any] | None = None, cpu_s: float = 0.0, **extra: Any
    ) -> None:
        """Record a stage's run. When it ran before, the earlier record's entries are kept under the new
        ones and the wall and CPU times add up (the time spent in the stage over all runs; ``cpu_s`` counts
        the worker processes too, see ``cpu_seconds``)."""
        old = self.data.get(name, {})
        rec = {
            **old,
            **extra,
            "wall_s": round(old.get("wall_s", 0.0) + wall_s, 1),
            "cpu_s": round(old.get("cpu_s", 0.0) + cpu_s, 1),
        }
        if covers is not None:
            rec["covers"] = covers
        self.data[name] = rec
        self.path.write_text(json.dumps(self.data, indent=2))


# the fields of a part's training report that tell one training run from another
TRAINING_IDENTITY = ("steps", "frames", "loss_first", "loss_last", "wall_s")


def release_holds(path: str | None, report: dict[str, Any] | None) -> bool:
    """Whether the release at ``path`` holds the training ``report`` (``stages.json``'s train stage) names:
    its model card's training figures are that report's. A part trained again after its release (more
    demonstrations, more steps, other knot episodes) is not held by it."""
    from iim_experiments.release import CARD_DATA

    card = Path(path) / CARD_DATA if path else None
    if card is None or not card.is_file() or report is None:
        return False
    training = json.loads(card.read_text()).get("figures", {}).get("training", {})
    if not isinstance(training, dict):
        return False
    return all(training.get(k) == report.get(k) for k in TRAINING_IDENTITY)


def cpu_seconds() -> float:
    """CPU time of this process and of its finished child processes (user + system): a stage's difference
    of it is the stage's CPU cost, its worker pool's included once the pool has shut down."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def recorded_episodes(root: Path) -> int:
    """Episodes a finished or interrupted recording at ``root`` holds (0 where none started)."""
    info = root / "meta" / "info.json"
    return int(json.loads(info.read_text())["total_episodes"]) if info.exists() else 0


def needs_recording(root: Path, n: int) -> bool:
    """Whether ``root`` still lacks its ``n`` episodes. A run stopped mid-recording leaves a dataset
    with fewer episodes (LeRobot writes ``info.json`` as it goes); its drops are redone from the first seed,
    so that the dataset is the same one an uninterrupted run records."""
    have = recorded_episodes(root)
    if have >= n:
        return False
    if root.exists():
        print(f"[resume] {root}: {have} of {n} episodes (an interrupted run), made again")
        shutil.rmtree(root)
    return True
