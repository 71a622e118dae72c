"""Table 1's stage 5: every row on seeded whole-task and knot-task episodes, logged to ``eval/<row>.jsonl``
as they finish (a rerun continues where a run stopped)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tqdm import tqdm

from iim_experiments.rollout import PolicyActor, observation_snapshot, run_episode, write_strip
from iim_experiments.table1.stages import EVAL_SEED, HELD_OUT_BAG, KNOT_ROWS, ROW_BASELINE, Size


def make_row_policy(row: str, out: Path) -> Any:
    """The policy of a Table 1 row: ``iim_oracle`` for ``oracle``, else ``iim`` with the row's baseline
    switch on the parts trained under ``out/parts``."""
    if row == "oracle":
        from lerobot_policy_iim.oracle.configuration_iim_oracle import IIMOracleConfig
        from lerobot_policy_iim.oracle.modeling_iim_oracle import IIMOraclePolicy

        return IIMOraclePolicy(IIMOracleConfig())
    from lerobot_policy_iim.iim.configuration_iim import IIMConfig
    from lerobot_policy_iim.iim.modeling_iim import IIMPolicy

    parts = out / "parts"
    baseline = ROW_BASELINE[row]
    vbe = {"vbe_s": parts / "vbe_s", "vbe_t": parts / "vbe_t"}.get(baseline)
    cfg = IIMConfig(
        baseline=baseline,
        keypoint_path=str(parts / "keypoint"),
        gcn_path=str(parts / "gcn"),
        sam_path=str(parts / "sam"),
        primitive_path=str(parts / "primitive"),
        vbe_path=None if vbe is None else str(vbe),
    )
    return IIMPolicy(cfg)


def eval_jobs(size: Size, rows: tuple[str, ...], bags: tuple[str, ...]) -> list[tuple[str, str, str, int]]:
    """(row, task, bag, seed) of every episode the size asks for, interleaved with the episode index
    outermost, so a run stopped early still has every row on every bag."""
    n_full = {bag: size.grey_episodes if bag == HELD_OUT_BAG else size.episodes for bag in bags}
    jobs = []
    for i in range(max([*n_full.values(), size.knot_episodes, 0])):
        for row in rows:
            for bag in bags:
                if i < n_full[bag]:
                    jobs.append((row, "full", bag, EVAL_SEED + i))
                if row in KNOT_ROWS and i < size.knot_episodes:
                    jobs.append((row, "knot", bag, EVAL_SEED + i))
    return jobs


def stage_evaluate(out: Path, size: Size, rows: tuple[str, ...], bags: tuple[str, ...]) -> None:
    """Run the episodes ``eval/`` lacks; the first whole-task IIM episode also writes ``iim_episode.png``."""
    import gymnasium as gym

    import iim_lerobot.envs  # noqa: F401  (registers the gym ids)

    (out / "eval").mkdir(parents=True, exist_ok=True)
    done = set()
    for row in rows:
        path = out / "eval" / f"{row}.jsonl"
        if path.exists():
            for line in path.read_text().splitlines():
                e = json.loads(line)
                done.add((row, e["task"], e["bag"], e["seed"]))
    todo = [j for j in eval_jobs(size, rows, bags) if j not in done]
    actors: dict[str, PolicyActor] = {}
    envs: dict[tuple[str, str], Any] = {}
    strip_path = out / "iim_episode.png"
    for row, task, bag, seed in tqdm(todo, desc="evaluate", unit="ep"):
        if row not in actors:
            actors[row] = PolicyActor(make_row_policy(row, out))
        key = (task, bag)
        if key not in envs:
            envs[key] = gym.make("iim/PlasticBag-v0" if task == "full" else "iim/PlasticBagKnot-v0", bag=bag)
        record = row == "IIM" and task == "full" and not strip_path.exists()
        ep = run_episode(envs[key], actors[row], seed, bag, snapshot=observation_snapshot if record else None)
        if record:
            write_strip(strip_path, ep)
        with open(out / "eval" / f"{row}.jsonl", "a") as f:
            f.write(json.dumps({**ep.log(), "row": row, "task": task, "bag": bag}) + "\n")
    for e in envs.values():
        e.close()
