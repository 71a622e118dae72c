"""Table 1's stage 2: expert demonstrations recorded as LeRobot datasets (successful episodes only).

The expert's episodes run on a process pool (``--workers``); this process writes them, in seed order, into one
dataset per bag, so a dataset is the same whichever episode finishes first: the first ``n`` successful drops
from its first seed. Each dataset's ``meta/iim_table1_record.json`` records the attempts made, so a stopped
recording continues from the next seed and keeps the episodes it finished."""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
from collections import deque
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from iim_experiments.table1.stages import DEMO_TASK

PROGRESS = "meta/iim_table1_record.json"
ENV_IDS = {"full": "iim/PlasticBag-v0", "knot": "iim/PlasticBagKnot-v0"}


def demo_features(env: Any) -> dict[str, dict]:
    """The LeRobot features of a demonstration frame: every camera, the two states and the action."""
    from iim_lerobot.task.actions import ACTION_DIM, ACTION_NAMES

    space = env.observation_space
    feats: dict[str, dict] = {
        f"observation.images.{cam}": {
            "dtype": "image",
            "shape": box.shape,
            "names": ["height", "width", "channels"],
        }
        for cam, box in space["pixels"].items()
    }
    feats["observation.state"] = {"dtype": "float32", "shape": space["agent_pos"].shape, "names": None}
    feats["observation.environment_state"] = {
        "dtype": "float32",
        "shape": space["environment_state"].shape,
        "names": None,
    }
    feats["action"] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": list(ACTION_NAMES)}
    return feats


# ------------------------------------------------------------------------------- one expert episode
_ENVS: dict[tuple[str, str], Any] = {}


def expert_episode(task: str, bag: str, seed: int) -> tuple[bool, list[dict]]:
    """One expert episode of ``task`` on ``bag`` from drop ``seed``: whether it succeeded, and its frames
    (every camera, both states, the action). The env is made once per process and kept."""
    import gymnasium as gym

    import iim_lerobot.envs  # noqa: F401  (registers the gym ids)
    from iim_lerobot.expert import expert_action_from_state

    if (task, bag) not in _ENVS:
        _ENVS[task, bag] = gym.make(ENV_IDS[task], bag=bag)
    env = _ENVS[task, bag]
    obs, info = env.reset(seed=seed)
    frames, done = [], False
    while not done:
        a = expert_action_from_state(obs["environment_state"])
        frame = {f"observation.images.{c}": im for c, im in obs["pixels"].items()}
        frame["observation.state"] = np.asarray(obs["agent_pos"], np.float32)
        frame["observation.environment_state"] = np.asarray(obs["environment_state"], np.float32)
        frame["action"] = np.asarray(a, np.float32)
        frames.append(frame)
        obs, _, term, trunc, info = env.step(a)
        done = term or trunc
    return bool(info["is_success"]), frames


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def first_seed(seed: int, bag_index: int, task: str = "full") -> int:
    """The first seed of the ``bag_index``-th trained bag's recording: 1000 seeds apart per bag, the knot
    task's 500 after the whole task's, so no two recordings of a run share a drop in their first 500."""
    return seed + 1000 * bag_index + (500 if task == "knot" else 0)


# ------------------------------------------------------------------------------- one bag's dataset
@dataclass
class Recording:
    """One bag's dataset being filled in seed order: seed ``seed + k`` is attempt ``k``."""

    root: Path
    bag: str
    n: int
    seed: int
    task: str = "full"
    max_attempts: int | None = None
    ds: Any = None
    attempts: int = 0  # attempts written out (kept or dropped), in seed order
    submitted: int = 0
    dropped: list[int] = field(default_factory=list)
    inflight: deque = field(default_factory=deque)  # (seed, Future) in seed order

    def __post_init__(self) -> None:
        # the expert knots 70-90 % of drops (docs/results/world.md), fewer on some bags' seed ranges
        self.max_attempts = self.max_attempts or 5 * self.n

    @property
    def name(self) -> str:
        return f"local/iim_demos_{self.bag}" if self.task == "full" else f"local/iim_knot_demos_{self.bag}"

    @property
    def key(self) -> str:
        """The recording's name in a stage report: the bag, ``<bag>_knot`` for knot-task ones."""
        return self.bag if self.task == "full" else f"{self.bag}_knot"

    @property
    def kept(self) -> int:
        return 0 if self.ds is None else self.ds.meta.total_episodes

    def open(self, features: dict[str, dict]) -> None:
        """Create the dataset, or reopen a stopped one and continue after its last written attempt."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        progress = self.root / PROGRESS
        if progress.is_file() and (self.root / "meta" / "info.json").is_file():
            saved = json.loads(progress.read_text())
            if saved["seed"] != self.seed or saved["task"] != self.task:
                raise SystemExit(f"{self.root} was recorded from seed {saved['seed']} ({saved['task']}), "
                                 f"not {self.seed} ({self.task}): delete it or pass its seed")  # fmt: skip
            self.ds = LeRobotDataset(self.name, root=self.root)
            if self.ds.meta.total_episodes != saved["kept"]:
                raise SystemExit(
                    f"{self.root}: {self.ds.meta.total_episodes} episodes but {PROGRESS} counts "
                    f"{saved['kept']} (stopped while saving): delete the folder"
                )
            self.attempts = self.submitted = int(saved["attempts"])
            self.dropped = list(saved["dropped"])
            print(f"[resume] {self.root}: {self.kept} of {self.n} episodes, from attempt {self.attempts}")
        else:
            if self.root.exists():
                shutil.rmtree(self.root)  # a folder without its progress record: nothing in it is known
            self.ds = LeRobotDataset.create(self.name, fps=1, root=self.root, features=features,
                                            use_videos=False)  # fmt: skip

    @property
    def finished(self) -> bool:
        return self.kept >= self.n or self.attempts >= self.max_attempts

    def wants_more(self) -> bool:
        """Whether another attempt may be needed: fewer successes kept or on the way than asked for."""
        return self.submitted < self.max_attempts and self.kept + len(self.inflight) < self.n

    def write(self, seed: int, success: bool, frames: list[dict]) -> None:
        """Write attempt ``seed`` (the next one in seed order): kept when it succeeded and more are needed."""
        if success and self.kept < self.n:
            for f in frames:
                self.ds.add_frame({**f, "task": DEMO_TASK})
            self.ds.save_episode()
        else:
            self.dropped.append(seed)
        self.attempts = seed - self.seed + 1
        record = {"seed": self.seed, "task": self.task, "attempts": self.attempts, "kept": self.kept,
                  "dropped": self.dropped}  # fmt: skip
        tmp = self.root / (PROGRESS + ".tmp")
        tmp.write_text(json.dumps(record))
        os.replace(tmp, self.root / PROGRESS)


def record_all(
    recordings: list[Recording], workers: int = 1, features: dict[str, dict] | None = None
) -> dict[str, dict]:
    """Fill every recording's dataset with its ``n`` successful expert episodes, the episodes running on
    ``workers`` processes (a spawn ``ProcessPoolExecutor``; 1 runs them here). ``features``: the datasets'
    LeRobot features (default: the env's, ``demo_features``). Returns, per recording (``Recording.key``),
    the episodes kept and the attempts made; raises when a bag ran out of attempts."""
    if workers < 1:
        raise ValueError(f"record_all needs workers >= 1, got workers={workers}")
    import gymnasium as gym

    import iim_lerobot.envs  # noqa: F401

    feats: dict[str, dict] = {rec.task: features for rec in recordings} if features is not None else {}
    for rec in recordings:
        if rec.task not in feats:
            env = gym.make(ENV_IDS[rec.task], bag=rec.bag)
            feats[rec.task] = demo_features(env.unwrapped)
            env.close()
    pool = None
    if workers > 1:
        ctx = multiprocessing.get_context("spawn")  # a forked child would share the parent's GL context
        pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker)
    bar = tqdm(total=sum(r.n for r in recordings), desc="demos", unit="ep")
    try:
        for rec in recordings:
            rec.open(feats[rec.task])
            bar.update(min(rec.kept, rec.n))
        while True:
            active = [r for r in recordings if not r.finished]
            if not active:
                break
            # keep every worker busy plus one queued episode each, spread over the bags
            while pool is not None and sum(len(r.inflight) for r in active) < 2 * workers:
                want = [r for r in active if r.wants_more()]
                if not want:
                    break
                rec = min(want, key=lambda r: len(r.inflight))
                seed = rec.seed + rec.submitted
                rec.inflight.append((seed, pool.submit(expert_episode, rec.task, rec.bag, seed)))
                rec.submitted += 1
            if pool is None:
                rec = active[0]
                seed = rec.seed + rec.submitted
                rec.submitted += 1
                before = rec.kept
                rec.write(seed, *expert_episode(rec.task, rec.bag, seed))
                bar.update(rec.kept - before)
                continue
            pending: list[Future] = [f for r in active for _, f in r.inflight]
            # an unfinished recording has attempts left, so the loop above keeps one in flight
            assert pending, "record_all: unfinished recordings with no episode in flight"
            wait(pending, return_when=FIRST_COMPLETED)
            for rec in active:
                while rec.inflight and rec.inflight[0][1].done():
                    seed, fut = rec.inflight.popleft()
                    before = rec.kept
                    rec.write(seed, *fut.result())
                    bar.update(rec.kept - before)
                if rec.kept >= rec.n:
                    for _, fut in rec.inflight:
                        fut.cancel()
                    rec.inflight.clear()
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        for rec in recordings:
            if rec.ds is not None:
                rec.ds.finalize()  # the finished episodes stay readable whatever stopped the run
        for env in _ENVS.values():
            env.close()
        _ENVS.clear()
    short = [r for r in recordings if r.kept < r.n]
    if short:
        r = short[0]
        raise RuntimeError(f"record {r.bag} ({r.task}): only {r.kept} of {r.n} demonstrations succeeded "
                           f"in {r.attempts} attempts")  # fmt: skip
    return {r.key: {"episodes": r.kept, "attempts": r.attempts} for r in recordings}


def record_demos(
    root: Path, bag: str, n: int, seed: int, max_attempts: int | None = None, task: str = "full",
    workers: int = 1,
) -> dict:  # fmt: skip
    """``n`` successful expert demonstrations of ``task`` (``full``: the whole task; ``knot``: the knot from
    the in-air start) on ``bag`` into a LeRobot dataset at ``root``. A failed episode is not kept, as a
    person would not hand in a failed demonstration."""
    rec = Recording(root, bag, n, seed, task, max_attempts)
    return record_all([rec], workers)[rec.key]
