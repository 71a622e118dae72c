"""``iim-quickstart``: the README's main job, the whole IIM loop at a small size next to the oracle.

It runs ``iim-benchmark table1 --quick`` with the rows ``IIM`` and ``oracle`` in ``--output-dir``
(default ``outputs/quickstart``): the keypoint detector f released in ``checkpoints/keypoint`` (trained on
the paper-size PBPose; where a checkout has no release, a small PBPose set and a briefly trained f), one
expert demonstration per trained bag (white, red, black), keypoint annotation, brief training from scratch
of G, φ and the knot primitives (the parts these rows run), then whole-task episodes on a trained and the
held-out bag and knot-task episodes for both rows, the Table 1 layout, Fig. 7 and a strip of one IIM
episode. At this size the learned rows are a smoke run of the pipeline, not a result: ``iim-benchmark
table1`` is the experiment.

``iim-quickstart --expert``: the expert alone on a few seeded episodes of every bag variant (``--episodes``
whole-task and ``--knot-episodes`` knot-task ones per variant), an ASR / KSR / FSR table and a PNG strip of
one episode (top view and one side view per step, ground-truth keypoints drawn) in ``--output-dir``.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def pct(k: int, n: int) -> str:
    """``k`` of ``n`` as a right-aligned percentage with the counts (``-`` when ``n`` is 0)."""
    return f"{100.0 * k / n:5.1f}% ({k}/{n})" if n else "   -"


def build_parser() -> argparse.ArgumentParser:
    from iim_lerobot.sim.variants import VARIANTS

    ap = argparse.ArgumentParser(prog="iim-quickstart", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--output-dir", type=Path, default=Path("outputs/quickstart"))
    bags_help = "bags the rows are evaluated on"
    ap.add_argument("--eval-bags", nargs="+", default=["white", "grey"], help=bags_help)
    expert = ap.add_argument_group("--expert: the expert alone on every variant")
    expert.add_argument("--expert", action="store_true", help="run the expert alone instead of the IIM loop")
    expert.add_argument("--episodes", type=int, default=2, help="whole-task episodes per variant")
    expert.add_argument("--knot-episodes", type=int, default=1, help="knot-task episodes per variant")
    expert.add_argument("--variants", nargs="+", default=list(VARIANTS))
    expert.add_argument("--seed", type=int, default=0)
    return ap


def expert_quickstart(args: argparse.Namespace) -> int:
    """The expert on every variant: the ASR / KSR / FSR table and one episode's strip."""
    import gymnasium as gym
    from tqdm import tqdm

    import iim_lerobot.envs  # noqa: F401  (registers the gym ids)
    from iim_experiments.rollout import run_expert_episode, write_strip

    args.output_dir.mkdir(parents=True, exist_ok=True)
    strip_done = False
    t0 = time.time()
    jobs = [(v, "full", i) for v in args.variants for i in range(args.episodes)]
    jobs += [(v, "knot", i) for v in args.variants for i in range(args.knot_episodes)]
    envs: dict = {}
    results: dict = {v: {"asr": 0, "fsr": 0, "n": 0, "ksr": 0, "nk": 0, "grasps": []} for v in args.variants}
    for variant, task, i in tqdm(jobs, desc="expert episodes", unit="ep"):
        key = (variant, task)
        if key not in envs:
            gid = "iim/PlasticBag-v0" if task == "full" else "iim/PlasticBagKnot-v0"
            envs[key] = gym.make(gid, bag=variant)
        seed = args.seed + i
        record = task == "full" and not strip_done
        ep = run_expert_episode(envs[key], variant, seed, record=record)
        r = results[variant]
        if task == "full":
            r["n"] += 1
            r["asr"] += ep.adjusted
            r["fsr"] += ep.success
            r["grasps"].append(ep.grasps)
        else:
            r["nk"] += 1
            r["ksr"] += ep.success
        if record:
            path = args.output_dir / f"episode_{variant}_{seed}.png"
            write_strip(path, ep)
            strip_done = True
            tqdm.write(f"episode strip: {path}")
    for e in envs.values():
        e.close()
    print(f"\nExpert (iim_oracle) in simulation, {time.time() - t0:.0f} s")
    print(f"{'bag':8s} {'ASR':>16s} {'KSR':>16s} {'FSR':>16s} {'grasps/ep':>10s}")
    for v, r in results.items():
        g = sum(r["grasps"]) / max(len(r["grasps"]), 1)
        print(
            f"{v:8s} {pct(r['asr'], r['n']):>16s} {pct(r['ksr'], r['nk']):>16s} "
            f"{pct(r['fsr'], r['n']):>16s} {g:10.1f}"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    """The IIM loop at the quick size next to the oracle, or with ``--expert`` the expert alone."""
    args = build_parser().parse_args(argv)
    if args.expert:
        n = len(args.variants) * (args.episodes + args.knot_episodes)
        print(
            f"iim-quickstart --expert: the expert alone on {n} episodes of {', '.join(args.variants)}, "
            f"an ASR / KSR / FSR table and one episode's strip in {args.output_dir}/ "
            "(about 1-2 min per episode on 2 cores)",
            flush=True,
        )
        return expert_quickstart(args)
    print(
        f"iim-quickstart: the whole IIM loop at a small size next to the oracle, in {args.output_dir}/ "
        "(f, one demonstration per trained bag, G, φ and the knot primitives trained briefly, then "
        f"episodes on {', '.join(args.eval_bags)}); about 8 minutes on 2 cores, and a rerun skips what "
        "is done",
        flush=True,
    )
    from lerobot_policy_iim.checkpoint import shipped_part

    from iim_experiments.table1 import main as table1

    argv = ["--quick", "--output-dir", str(args.output_dir), "--rows", "IIM", "oracle"]
    released_f = shipped_part("keypoint")
    if released_f is not None:  # the shipped f, trained at the paper's size, instead of a brief one
        print(f"f: the released {released_f}", flush=True)
        argv += ["--keypoint-path", str(released_f)]
    return table1([*argv, "--eval-bags", *args.eval_bags])


if __name__ == "__main__":
    raise SystemExit(main())
