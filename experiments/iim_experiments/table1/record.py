"""Table 1's stage 2: expert demonstrations recorded as LeRobot datasets (successful episodes only)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from iim_experiments.table1.stages import DEMO_TASK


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


def record_demos(
    root: Path, bag: str, n: int, seed: int, max_attempts: int | None = None, task: str = "full"
) -> dict:
    """``n`` successful expert demonstrations of ``task`` (``full``: the whole task; ``knot``: the knot from
    the in-air start) on ``bag`` into a LeRobot dataset. A failed episode is not kept, as a person would not
    hand in a failed demonstration."""
    import gymnasium as gym
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    import iim_lerobot.envs  # noqa: F401  (registers the gym ids)
    from iim_lerobot.expert import expert_action_from_state

    env = gym.make({"full": "iim/PlasticBag-v0", "knot": "iim/PlasticBagKnot-v0"}[task], bag=bag)
    feats = demo_features(env.unwrapped)
    name = f"local/iim_demos_{bag}" if task == "full" else f"local/iim_knot_demos_{bag}"
    ds = LeRobotDataset.create(name, fps=1, root=root, features=feats, use_videos=False)
    kept, tried = 0, 0
    max_attempts = max_attempts or 3 * n
    try:
        with tqdm(total=n, desc=f"demos {bag}", unit="ep") as bar:
            while kept < n and tried < max_attempts:
                obs, info = env.reset(seed=seed + tried)
                tried += 1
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
                if not info["is_success"]:
                    continue
                for f in frames:
                    ds.add_frame({**f, "task": DEMO_TASK})
                ds.save_episode()
                kept += 1
                bar.update(1)
    finally:
        ds.finalize()
        env.close()
    if kept < n:
        raise RuntimeError(f"record {bag}: only {kept} of {n} demonstrations succeeded in {tried} attempts")
    return {"episodes": kept, "attempts": tried}
