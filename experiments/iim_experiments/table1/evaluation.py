"""Table 1's stage 5: every row on seeded whole-task and knot-task episodes, run on worker processes and
logged to ``eval/<row>.jsonl`` as they finish (a rerun continues where a run stopped)."""

from __future__ import annotations

import json
import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from tqdm import tqdm

from iim_experiments.rollout import (
    PolicyActor,
    observation_snapshot,
    outcome,
    outcome_text,
    run_episode,
    write_strip,
)
from iim_experiments.table1.parts import parts_for
from iim_experiments.table1.stages import (
    EVAL_SEED,
    HELD_OUT_BAG,
    KNOT_ROWS,
    ROW_BASELINE,
    ROWS,
    Size,
    Stages,
    release_holds,
)


def part_paths(out: Path) -> dict[str, str]:
    """Where the run's parts are, by part folder name (``keypoint``, ``gcn``, ``sam``, ``primitive``,
    ``vbe_s``, ``vbe_t``): the released checkpoints ``stages.json`` records (``--release``, or f taken from
    ``--keypoint-path``) where there are any, so a fresh clone evaluates the shipped parts, else
    ``out/parts/<part>``; but a part trained again since its release (``release_holds`` says the release
    holds another training than the train stage's report) runs from ``out/parts/<part>``."""
    stages = Stages(out).data
    local = {p.name: str(p) for p in sorted((out / "parts").glob("*")) if p.is_dir()}
    paths = dict(local)
    if "source" in stages.get("keypoint", {}):
        paths["keypoint"] = stages["keypoint"]["source"]
    reports = stages.get("train", {})
    for part, path in stages.get("release", {}).get("paths", {}).items():
        if part in local and part in reports and not release_holds(path, reports[part]):
            continue  # released before its last training: the trained weights are the run's
        paths[part] = path
    return paths


def make_row_policy(row: str, out: Path) -> Any:
    """The policy of a Table 1 row: ``iim_oracle`` for ``oracle``, else ``iim`` with the row's baseline
    switch on the run's parts (``part_paths``)."""
    if row == "oracle":
        from lerobot_policy_iim.oracle.configuration_iim_oracle import IIMOracleConfig
        from lerobot_policy_iim.oracle.modeling_iim_oracle import IIMOraclePolicy

        return IIMOraclePolicy(IIMOracleConfig())
    from lerobot_policy_iim.iim.configuration_iim import BASELINE_PARTS, IIMConfig, release_folder
    from lerobot_policy_iim.iim.modeling_iim import IIMPolicy

    paths = part_paths(out)
    baseline = ROW_BASELINE[row]

    def path(part: str) -> str:
        if part not in paths:
            raise FileNotFoundError(f"table1 row {row}: no {part} part under {out / 'parts'} nor released "
                                    f"in {out / 'stages.json'}: rerun the train stage")  # fmt: skip
        return paths[part]

    # only the parts the row runs: a path left None would take checkpoints/ instead of this run's part
    given = {f"{p}_path": path(release_folder(p, baseline)) for p in BASELINE_PARTS[baseline]}
    # the run's policy settings (``--p2-min-value``), recorded in stages.json so every worker reads them
    policy = Stages(out).data.get("policy", {})
    if policy.get("p2_min_value") is not None:
        given["p2_min_value"] = policy["p2_min_value"]
    cfg = IIMConfig(baseline=baseline, **given)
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


def drop_stale_episodes(out: Path, changed: set[str], rows: tuple[str, ...] = ROWS) -> dict[str, int]:
    """Remove from ``out/eval/<row>.jsonl`` the episode lines that ran a part in ``changed`` (folder names
    under ``parts/``): every whole-task line of a row that runs one, and the knot-task lines of a row whose
    knot goal it gives (``primitive``; HKT and the oracle knot without it). The evaluation then runs those
    episodes again with the parts as they are now. Returns the lines dropped per row."""
    dropped = {}
    for row in rows:
        path = out / "eval" / f"{row}.jsonl"
        hit = parts_for((row,)) & changed
        if not hit or not path.is_file():
            continue
        lines = path.read_text().splitlines()
        keep = [ln for ln in lines if json.loads(ln)["task"] == "knot" and "primitive" not in hit]
        if len(keep) < len(lines):
            path.write_text("".join(f"{ln}\n" for ln in keep))
            dropped[row] = len(lines) - len(keep)
    return dropped


_WORLDS: dict[str, Any] = {}


def drop_draws_now(bag: str, seed: int) -> int:
    """The draws ``BagWorld.reset`` takes now for ``bag``'s drop of ``seed`` (a world per bag is kept for the
    calls that follow in this process)."""
    from iim_lerobot.sim.variants import resolve_bag
    from iim_lerobot.sim.world import BagWorld

    if bag not in _WORLDS:
        _WORLDS[bag] = BagWorld(resolve_bag(bag), side_views=1, side_size=(24, 32))
    world = _WORLDS[bag]
    world.reset(seed, pose="drop")
    return int(world.drop_draws)


def _pooled_draws(drops: list[tuple[str, int]], workers: int) -> list[int]:
    if workers == 1 or len(drops) <= 1:
        draws = [drop_draws_now(*d) for d in drops]
        while _WORLDS:  # this process goes on to the episodes: no world kept for nothing
            _WORLDS.popitem()[1].close()
        return draws
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        return list(pool.map(drop_draws_now, *zip(*drops, strict=True)))


def check_drops(
    out: Path,
    rows: tuple[str, ...] = ROWS,
    workers: int = 1,
    draws_of: Callable[[list[tuple[str, int]]], list[int]] | None = None,
) -> dict[str, int]:
    """Whole-task lines of ``eval/<row>.jsonl`` logged without ``drop_draws`` may have run a drop the world
    no longer gives: since a drop that spills the filler is drawn again (``BagWorld.reset``), such a seed
    starts from another drop. Each of their drops is reset once here (``draws_of(drops)`` -> the draws of
    each, by default on ``workers`` processes); the lines whose drop is drawn again now are removed, so the
    evaluation runs them again, and the others are kept with ``drop_draws`` 1. Knot-task lines are kept:
    their start is whatever in-air stage the expert reaches from its sub-seeds, drawn again or not.
    Returns the lines removed per row."""
    lines = {}
    for row in rows:
        path = out / "eval" / f"{row}.jsonl"
        if path.is_file():
            lines[row] = [json.loads(ln) for ln in path.read_text().splitlines()]
    drops = sorted({(e["bag"], e["seed"]) for ls in lines.values() for e in ls
                    if e["task"] == "full" and "drop_draws" not in e})  # fmt: skip
    if not drops:
        return {}
    draws = dict(zip(drops, (draws_of or (lambda d: _pooled_draws(d, workers)))(drops), strict=True))
    removed = {}
    for row, ls in lines.items():
        keep = []
        for e in ls:
            if e["task"] == "full" and "drop_draws" not in e:
                if draws[e["bag"], e["seed"]] > 1:
                    continue
                e = {**e, "drop_draws": 1}
            keep.append(e)
        if len(keep) < len(ls):
            removed[row] = len(ls) - len(keep)
        (out / "eval" / f"{row}.jsonl").write_text("".join(json.dumps(e) + "\n" for e in keep))
    return removed


def episode_line(e: dict) -> str:
    """One finished episode as the run prints it: row, task, bag, seed, and its outcome or failure."""
    what = outcome(e["success"], e["failure"]) + (f", {e['grasps']} grasps" if e["task"] == "full" else "")
    return f"{e['row']:>7s} {e['task']:4s} {e['bag']:5s} seed {e['seed']}: {what}"


class _EpisodeRunner:
    """One process's policies and envs, made on first use and kept for the episodes that follow."""

    def __init__(self, out: Path) -> None:
        import iim_lerobot.envs  # noqa: F401  (registers the gym ids)

        self.out = out
        self.actors: dict[str, PolicyActor] = {}
        self.envs: dict[tuple[str, str], Any] = {}

    def __call__(self, row: str, task: str, bag: str, seed: int, strip: Path | None) -> dict:
        import gymnasium as gym

        if row not in self.actors:
            self.actors[row] = PolicyActor(make_row_policy(row, self.out))
        if (task, bag) not in self.envs:
            env_id = "iim/PlasticBag-v0" if task == "full" else "iim/PlasticBagKnot-v0"
            self.envs[task, bag] = gym.make(env_id, bag=bag)
        env, actor = self.envs[task, bag], self.actors[row]
        ep = run_episode(env, actor, seed, bag, snapshot=observation_snapshot if strip is not None else None)
        if strip is not None:
            side_width = env.unwrapped.world.camera_size("side_00")[1]
            write_strip(strip, ep, outcome_text(ep, row), side_width)
        return {**ep.log(), "row": row, "task": task, "bag": bag}

    def close(self) -> None:
        for e in self.envs.values():
            e.close()


_RUNNER: _EpisodeRunner | None = None


def _init_worker(out: Path) -> None:
    import torch

    global _RUNNER
    torch.set_num_threads(1)  # one core per worker: more threads than cores made torch several times slower
    _RUNNER = _EpisodeRunner(out)


def _run_in_worker(job: tuple[str, str, str, int], strip: Path | None) -> dict:
    assert _RUNNER is not None, "_init_worker did not run in this process"
    return _RUNNER(*job, strip)


def stage_evaluate(
    out: Path, size: Size, rows: tuple[str, ...], bags: tuple[str, ...], workers: int = 1
) -> None:
    """Run the episodes ``eval/`` lacks, on ``workers`` processes (a ``ProcessPoolExecutor``; 1 runs them
    here). Each episode's line is appended as it finishes, in whatever order they finish; the first
    whole-task IIM episode also writes ``iim_episode.png``."""
    if workers < 1:
        raise ValueError(f"stage_evaluate needs workers >= 1, got workers={workers}")
    (out / "eval").mkdir(parents=True, exist_ok=True)
    for row, n in check_drops(out, rows, workers).items():
        print(f"[evaluate] {row}: {n} whole-task lines ran a drop the world now draws again: dropped")
    done = set()
    for row in rows:
        path = out / "eval" / f"{row}.jsonl"
        if path.exists():
            for line in path.read_text().splitlines():
                e = json.loads(line)
                done.add((row, e["task"], e["bag"], e["seed"]))
    todo = [j for j in eval_jobs(size, rows, bags) if j not in done]
    strip_path = out / "iim_episode.png"
    first_iim = next((j for j in todo if j[0] == "IIM" and j[1] == "full"), None)

    def strip_for(job: tuple[str, str, str, int]) -> Path | None:
        return strip_path if job == first_iim and not strip_path.exists() else None

    def log(e: dict) -> None:
        with open(out / "eval" / f"{e['row']}.jsonl", "a") as f:
            f.write(json.dumps(e) + "\n")
        progress.write(episode_line(e))

    progress = tqdm(total=len(todo), desc="evaluate", unit="ep")
    if workers == 1 or len(todo) <= 1:
        runner = _EpisodeRunner(out)
        for job in todo:
            log(runner(*job, strip_for(job)))
            progress.update()
        runner.close()
    else:
        # spawn, not fork: a forked child would share the parent's MuJoCo GL context and torch threads
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(out,)) as pool:
            futures = [pool.submit(_run_in_worker, job, strip_for(job)) for job in todo]
            for fut in as_completed(futures):
                log(fut.result())
                progress.update()
    progress.close()
