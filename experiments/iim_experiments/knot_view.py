"""``iim-benchmark knot-view``: which image the knot primitive should see, judged on recorded demonstrations.

The learned knot primitive (``iim_primitive``) regresses each knot action's goal from one image: the right
wrist view for action 1, the left one for action 2. This trains it on the knot frames of the first episodes
of each trained bag's demonstrations and judges its goals on the knot frames of the last ones (held out by
episode), once per candidate pair of views, beside two goals that see nothing:

* ``mean goal``: the mean demonstrated goal of the training frames (the network's prior, its output before
  any training);
* ``HKT``: the hard-coded knot's fixed offsets from the grippers (``IIMConfig.hkt_goal_offsets``);
* ``expert``: the demonstrated goal itself (the check's ceiling: every recorded demonstration knotted).

A goal is judged as the world judges it (``sim.primitives.knot_goal_check``), on the frame's recorded
``environment_state`` (film vertices, the ring each finger is in): the goal lies within 25 mm of the wanted
layer's film and nearer to it than to the other layer. Knot action 2's frame is the state action 1 left, so
each action is judged on its own; the knot-task KSR also needs the bag to stay held after the pull.

    iim-benchmark knot-view --demos results/table1/demos_kp --views wrist top --steps 1500
    iim-benchmark knot-view --knot-demos 100    # 100 more expert knot episodes per bag to train on
    iim-benchmark knot-view --test-frac 0.1 --train-episodes 90    # fewer demonstrations, same held out

Views (action 1's image, action 2's image) are named in ``VIEW_PAIRS``; each must be recorded at the
primitive's ``image_size`` (the wrist and top views both are 120 x 160).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

WRIST_RIGHT, WRIST_LEFT, TOP = (
    "observation.images.wrist_right",
    "observation.images.wrist_left",
    "observation.images.top",
)
# name -> (the image knot action 1's network reads, the one action 2's reads)
VIEW_PAIRS: dict[str, tuple[str, str]] = {
    "wrist": (WRIST_RIGHT, WRIST_LEFT),  # iim_primitive's default
    "wrist swapped": (WRIST_LEFT, WRIST_RIGHT),
    "top": (TOP, TOP),
}


def split_episodes(episode_index: np.ndarray, test_frac: float) -> np.ndarray:
    """True for the frames of the last ``test_frac`` of the episodes (by index) of one dataset: episodes are
    recorded in seed order, so the held-out ones are later drops, never frames of a training episode."""
    if not 0.0 < test_frac < 1.0:
        raise ValueError(f"knot-view: --test-frac must lie in (0, 1), got {test_frac}")
    episodes = np.unique(episode_index)
    n_test = max(1, int(round(len(episodes) * test_frac)))
    if n_test >= len(episodes):
        raise ValueError(
            f"knot-view: {len(episodes)} episodes leave none to train on at --test-frac {test_frac}"
        )
    return np.isin(episode_index, episodes[-n_test:])


def first_episodes(episode_index: np.ndarray, train: np.ndarray, n: int) -> np.ndarray:
    """The frames of ``train`` (one dataset's) that belong to its first ``n`` training episodes (by index):
    a smaller training set drawn from the same drops, judged on the same held-out episodes."""
    episodes = np.unique(episode_index[train])
    if not 1 <= n <= len(episodes):
        raise ValueError(f"knot-view: --train-episodes {n} must lie in [1, {len(episodes)}], the training "
                         f"episodes of the dataset")  # fmt: skip
    return train & np.isin(episode_index, episodes[:n])


def judge(goals: np.ndarray, frames: dict[str, np.ndarray], meshes: dict[str, Any]) -> dict[str, Any]:
    """Each (N, 3) goal of the frames' knot actions judged by ``knot_goal_check`` on the frame's state:
    per action the goals that hold the wanted layer (with the Wilson interval), the median distance to the
    wanted film and to the demonstrated goal (mm)."""
    from iim_experiments.table1.report import wilson_interval
    from iim_lerobot.sim.primitives import knot_goal_check
    from iim_lerobot.task.actions import GOAL, KIND, Primitive
    from iim_lerobot.task.state import decode_state

    out: dict[str, Any] = {}
    kind = np.round(frames["action"][:, KIND]).astype(int)
    for action, prim in ((1, Primitive.KNOT1), (2, Primitive.KNOT2)):
        ok, d_film, d_demo = [], [], []
        for i in np.flatnonzero(kind == int(prim)):
            mesh = meshes[frames["bag"][i]]
            s = decode_state(frames["observation.environment_state"][i], len(mesh.points))
            good, d_want, _ = knot_goal_check(mesh, s.vertices, s.hooked, action, goals[i])
            ok.append(good)
            d_film.append(d_want)
            d_demo.append(np.linalg.norm(goals[i] - frames["action"][i, GOAL]))
        k, n = int(np.sum(ok)), len(ok)
        lo, hi = wilson_interval(k, n) if n else (0.0, 0.0)
        out[f"action_{action}"] = {
            "ok": k,
            "n": n,
            "interval": [round(lo, 3), round(hi, 3)],
            "median_film_mm": round(float(np.median(d_film)) * 1000, 1) if n else None,
            "median_demo_mm": round(float(np.median(d_demo)) * 1000, 1) if n else None,
        }
    return out


def load_knot_frames(demos: Path, bags: tuple[str, ...], keys: list[str]) -> dict[str, np.ndarray]:
    """The knot frames (kinds 3 and 4) of each bag's dataset ``demos/<bag>``: the named columns and the bag
    of each frame (``bag``)."""
    from iim_experiments.table1.parts import load_bag_frames
    from iim_lerobot.task.actions import Primitive

    small = ["action", "episode_index", "observation.state", "observation.environment_state"]
    kinds = (int(Primitive.KNOT1), int(Primitive.KNOT2))
    return load_bag_frames(demos, bags, [*small, *keys], kinds, "knot-view")


def train_views(
    frames: dict[str, np.ndarray], train: np.ndarray, pair: tuple[str, str], steps: int, batch: int, seed: int
) -> tuple[np.ndarray, dict]:
    """``iim_primitive`` trained on the training frames with action 1 reading ``pair[0]`` and action 2
    ``pair[1]`` (prior: their mean goals, as ``iim-benchmark table1`` sets it); its goals for every frame."""
    import torch
    from lerobot_policy_iim.primitive.configuration_iim_primitive import IIMPrimitiveConfig
    from lerobot_policy_iim.primitive.modeling_iim_primitive import IIMPrimitivePolicy, mean_knot_goals

    from iim_experiments.table1.parts import train_part
    from iim_lerobot.task.actions import KIND, Primitive

    torch.manual_seed(seed)
    keys = sorted(set(pair))
    cols = {k: frames[k][train] for k in [*keys, "action"]}
    cfg = IIMPrimitiveConfig(right_key=pair[0], left_key=pair[1], goal_prior=mean_knot_goals(cols["action"]))
    policy = IIMPrimitivePolicy(cfg)
    report = train_part(policy, cols, steps, batch, seed)
    kind = np.round(frames["action"][:, KIND]).astype(int)
    goals = np.zeros((len(kind), 3))
    for j, prim in enumerate((Primitive.KNOT1, Primitive.KNOT2)):
        idx = np.flatnonzero(kind == int(prim))
        for start in range(0, len(idx), 64):
            sel = idx[start : start + 64]
            images = torch.from_numpy(frames[pair[j]][sel])
            goals[sel] = policy.predict_goal(images, prim).double().numpy()
    return goals, report


def blind_goals(frames: dict[str, np.ndarray], train: np.ndarray) -> dict[str, np.ndarray]:
    """The goals that see no image: the training frames' mean goal per action, HKT's fixed offsets from the
    grippers (``FixedKnotGoal``'s rule on the recorded robot state), and the demonstration's own goal."""
    from lerobot_policy_iim.iim.configuration_iim import IIMConfig

    from iim_lerobot.task.actions import GOAL, KIND, Primitive

    a = frames["action"]
    kind = np.round(a[:, KIND]).astype(int)
    k1 = kind == int(Primitive.KNOT1)
    mean = np.where(k1[:, None], a[train & k1][:, GOAL].mean(0), a[train & ~k1][:, GOAL].mean(0))
    off = np.asarray(IIMConfig().hkt_goal_offsets, dtype=float)
    state = frames["observation.state"].astype(float)
    hkt = np.where(k1[:, None], state[:, 3:6] + off[:3], state[:, 0:3] + off[3:])
    return {"mean goal": mean, "HKT": hkt, "expert": a[:, GOAL].astype(float)}


def knot_task_frames(
    args: argparse.Namespace, bags: tuple[str, ...], keys: list[str]
) -> dict[str, np.ndarray]:
    """The knot frames of ``--knot-demos`` expert knot-task episodes per bag, recorded first where the folder
    lacks them (``table1.record``, the seeds ``iim-benchmark table1 --knot-demos`` uses): training frames
    only, from drops none of the whole-task demonstrations saw."""
    from iim_experiments.table1.record import Recording, first_seed, record_all
    from iim_experiments.table1.stages import TRAINED_BAGS

    root = args.knot_demos_dir or args.demos.parent / "knot_demos"
    seeds = {bag: first_seed(args.seed, TRAINED_BAGS.index(bag), "knot") for bag in bags}
    recs = [Recording(root / bag, bag, args.knot_demos, seed=seeds[bag], task="knot") for bag in bags]
    record_all(recs, args.workers)  # a recording already complete is opened and left as it is
    return load_knot_frames(root, bags, keys)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="iim-benchmark knot-view", description=__doc__.split("\n\n")[0])
    ap.add_argument("--demos", type=Path, default=Path("results/table1/demos_kp"),
                    help="folder of recorded datasets, one per bag (<demos>/<bag>)")  # fmt: skip
    ap.add_argument("--bags", nargs="+", default=["white", "red", "black"])
    ap.add_argument("--views", nargs="+", default=list(VIEW_PAIRS), choices=list(VIEW_PAIRS),
                    help="view pairs to train on (VIEW_PAIRS)")  # fmt: skip
    ap.add_argument("--test-frac", type=float, default=0.2, help="held-out share of each bag's episodes")
    ap.add_argument("--train-episodes", type=int, default=None,
                    help="train on each bag's first N training episodes (default: all)")  # fmt: skip
    ap.add_argument("--steps", type=int, default=1500, help="training steps per view pair (table1's 1500)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--knot-demos", type=int, default=0,
                    help="also train on N expert knot-task episodes per bag from the in-air start, recorded "
                    "(or resumed) under --knot-demos-dir with table1's seeds for them")  # fmt: skip
    ap.add_argument("--knot-demos-dir", type=Path, default=None,
                    help="the knot-task episodes (default: knot_demos/ beside --demos)")  # fmt: skip
    ap.add_argument("--workers", type=int, default=2, help="processes recording the knot-task episodes")
    ap.add_argument("--output", type=Path, default=None, help="write the figures as JSON here")
    return ap


def main(argv: list[str] | None = None) -> int:
    import torch

    from iim_lerobot.sim.bag import build_bag_mesh
    from iim_lerobot.sim.variants import resolve_bag

    args = build_parser().parse_args(argv)
    torch.set_num_threads(int(os.environ.get("IIM_THREADS", "1")))
    bags = tuple(args.bags)
    keys = sorted({k for v in args.views for k in VIEW_PAIRS[v]})
    frames = load_knot_frames(args.demos, bags, keys)
    n_ep = {bag: int(len(np.unique(frames["episode_index"][frames["bag"] == bag]))) for bag in bags}
    test = np.zeros(len(frames["bag"]), dtype=bool)
    for bag in bags:
        sel = frames["bag"] == bag
        test[sel] = split_episodes(frames["episode_index"][sel], args.test_frac)
    train = ~test
    if args.train_episodes is not None:
        for bag in bags:
            sel = frames["bag"] == bag
            train[sel] = first_episodes(frames["episode_index"][sel], train[sel], args.train_episodes)
    if args.knot_demos:
        extra = knot_task_frames(args, bags, keys)
        n_knot = {bag: len(np.unique(extra["episode_index"][extra["bag"] == bag])) for bag in bags}
        frames = {k: np.concatenate([v, extra[k]]) for k, v in frames.items()}
        test = np.concatenate([test, np.zeros(len(extra["bag"]), dtype=bool)])
        train = np.concatenate([train, np.ones(len(extra["bag"]), dtype=bool)])
    meshes = {bag: build_bag_mesh(resolve_bag(bag)) for bag in bags}
    held = {k: v[test] for k, v in frames.items()}

    results: dict[str, Any] = {}
    for name, goals in blind_goals(frames, train).items():
        results[name] = {"held_out": judge(goals[test], held, meshes)}
    for name in args.views:
        goals, report = train_views(frames, train, VIEW_PAIRS[name], args.steps, args.batch_size, args.seed)
        results[name] = {
            "views": list(VIEW_PAIRS[name]),
            "train": report,
            "held_out": judge(goals[test], held, meshes),
            "training_frames": judge(goals[train], {k: v[train] for k, v in frames.items()}, meshes),
        }

    more = f" and knot-task episodes {n_knot}" if args.knot_demos else ""
    if args.train_episodes is not None:
        more += f", the first {args.train_episodes} of each bag's trained on"
    print(f"knot frames of {args.demos}: {n_ep} episodes{more}; {int(train.sum())} training frames, "
          f"{int(test.sum())} held out (the last {args.test_frac:.0%} of each bag's episodes)\n")  # fmt: skip
    print("| goal from | action 1 holds its layer | action 2 | median mm to the film (1 / 2) | "
          "median mm to the demonstrated goal (1 / 2) |")  # fmt: skip
    print("|---|---|---|---|---|")
    for name, r in results.items():
        a1, a2 = r["held_out"]["action_1"], r["held_out"]["action_2"]

        def rate(a: dict) -> str:
            return f"{a['ok']}/{a['n']} [{a['interval'][0] * 100:.0f}-{a['interval'][1] * 100:.0f}]"

        print(f"| {name} | {rate(a1)} | {rate(a2)} | {a1['median_film_mm']} / {a2['median_film_mm']} | "
              f"{a1['median_demo_mm']} / {a2['median_demo_mm']} |")  # fmt: skip
    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        run = {**vars(args), "demos": str(args.demos), "output": str(args.output)}
        args.output.write_text(json.dumps({"args": run, "results": results}, indent=2))
        print(f"\nwritten: {args.output}")
    return 0
