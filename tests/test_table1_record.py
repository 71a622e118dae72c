"""Table 1's demonstration recorder: seed order, resume after a stop, and what it says when a bag runs out of
attempts. The expert episode is replaced by a stand-in whose outcome is a function of the seed, so the
datasets' contents are known exactly (the real episode runs in ``test_table1.py``'s quick run)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from iim_experiments.table1 import record

FEATS = {"action": {"dtype": "float32", "shape": (2,), "names": None}}


def _fake_episode(fail_at: set[int] | None = None, crash_at: set[int] | None = None):
    """Seed s succeeds unless s % 3 == 1; each frame's action holds (seed, frame index)."""

    def run(task: str, bag: str, seed: int) -> tuple[bool, list[dict]]:
        if crash_at and seed in crash_at:
            raise RuntimeError(f"stopped at seed {seed}")
        frames = [{"action": np.array([seed, i], np.float32)} for i in range(2)]
        return seed % 3 != 1 and seed not in (fail_at or set()), frames

    return run


def _episode_seeds(root: Path) -> list[int]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/t", root=root)
    actions = np.asarray(ds.hf_dataset.with_format(None)["action"])
    episodes = np.asarray(ds.hf_dataset.with_format(None)["episode_index"])
    return [int(actions[episodes == e][0, 0]) for e in range(ds.meta.total_episodes)]


def test_the_first_successful_seeds_are_kept_in_seed_order(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(record, "expert_episode", _fake_episode())
    rec = record.Recording(tmp_path / "white", "white", 4, seed=10)
    res = record.record_all([rec], 1, features=FEATS)
    # seeds 10 (10 % 3 = 1: failed), 11, 12, 13 (1: failed), 14 -> kept 11, 12, 14 and ... 15
    assert res == {"white": {"episodes": 4, "attempts": 6}}
    assert _episode_seeds(tmp_path / "white") == [11, 12, 14, 15]
    progress = json.loads((tmp_path / "white" / record.PROGRESS).read_text())
    assert progress["dropped"] == [10, 13] and progress["attempts"] == 6


def test_a_stopped_recording_keeps_its_episodes_and_goes_on_from_the_next_seed(
    tmp_path: Path, monkeypatch
) -> None:
    root = tmp_path / "red"
    monkeypatch.setattr(record, "expert_episode", _fake_episode(crash_at={3}))
    with pytest.raises(RuntimeError, match="stopped at seed 3"):
        record.record_all([record.Recording(root, "red", 4, seed=0)], 1, features=FEATS)
    assert _episode_seeds(root) == [0, 2]  # finished before the stop, readable (finalized)
    calls: list[int] = []
    fake = _fake_episode()

    def counting(task: str, bag: str, seed: int):
        calls.append(seed)
        return fake(task, bag, seed)

    monkeypatch.setattr(record, "expert_episode", counting)
    record.record_all([record.Recording(root, "red", 4, seed=0)], 1, features=FEATS)
    assert calls == [3, 4, 5]  # nothing before the stop is run again
    assert _episode_seeds(root) == [0, 2, 3, 5]  # the same dataset an unbroken run records
    record.record_all([record.Recording(root, "red", 4, seed=0)], 1, features=FEATS)
    assert calls == [3, 4, 5]  # complete: nothing runs


def test_a_resume_from_another_seed_and_a_bag_out_of_attempts_are_errors(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(record, "expert_episode", _fake_episode(fail_at=set(range(100))))
    with pytest.raises(RuntimeError, match=r"record black \(full\): only 0 of 2 .* in 10 attempts"):
        record.record_all([record.Recording(tmp_path / "black", "black", 2, seed=0)], 1, features=FEATS)
    with pytest.raises(SystemExit, match="recorded from seed 0"):
        record.record_all([record.Recording(tmp_path / "black", "black", 2, seed=7)], 1, features=FEATS)
    with pytest.raises(ValueError, match="workers=0"):
        record.record_all([], 0)
