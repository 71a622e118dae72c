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

import numpy as np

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
    ap.add_argument(
        "--loop-episodes", type=int, default=10, help="whole-task episodes per bag and row of the loop"
    )
    ap.add_argument(
        "--loop-knot-episodes", type=int, default=3, help="knot-task episodes per bag and row of the loop"
    )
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
    from lerobot_policy_iim.checkpoint import SHIPPED_ROOT, shipped_part
    from lerobot_policy_iim.iim.configuration_iim import BASELINE_PARTS

    from iim_experiments.table1 import main as table1

    iim_parts = BASELINE_PARTS["iim"]  # with all of them released, they are evaluated instead of trained
    shipped = all(shipped_part(p) is not None for p in iim_parts)
    if not shipped:  # a checkout without the released parts: the quick pipeline trains them briefly
        print(
            f"iim-quickstart: {SHIPPED_ROOT} does not release {', '.join(iim_parts)}: the whole "
            f"IIM loop at a small size next to the oracle instead, in {args.output_dir}/ (one demonstration "
            "per trained bag, G, φ and the knot primitives trained briefly)",
            flush=True,
        )
        argv = ["--quick", "--output-dir", str(args.output_dir), "--rows", "IIM", "oracle"]
        if (released_f := shipped_part("keypoint")) is not None:
            argv += ["--keypoint-path", str(released_f)]
        return table1([*argv, "--eval-bags", *args.eval_bags])
    n = args.loop_episodes
    print(
        f"iim-quickstart: the released parts of IIM ({SHIPPED_ROOT}) on {n} whole-task episodes per bag "
        f"({', '.join(args.eval_bags)}) next to the oracle, after a smoke stage that trains G from scratch "
        f"on one demonstration; in {args.output_dir}/, about 10 minutes on 2 cores, and a rerun skips what "
        "is done",
        flush=True,
    )
    t0 = time.perf_counter()
    smoke_train(args.output_dir)
    print(f"[smoke] {time.perf_counter() - t0:.0f} s", flush=True)
    argv = ["--output-dir", str(args.output_dir), "--rows", "IIM", "oracle", "--parts-from",
            str(SHIPPED_ROOT), "--episodes", str(n), "--grey-episodes", str(n), "--knot-episodes",
            str(args.loop_knot_episodes), "--eval-bags", *args.eval_bags]  # fmt: skip
    return table1(argv)


def smoke_train(out: Path, steps: int = 60, workers: int = 2) -> dict:
    """The smoke stage: one expert demonstration of each trained bag recorded into ``out/demos/<bag>`` (what
    ``configs/train_iim_*.json`` read), white's side views annotated by the released f into
    ``out/demos_kp/white``, and G trained from scratch on it for ``steps`` steps into ``out/smoke/gcn``,
    then loaded back. It checks that the training path runs on this machine; a G trained on one
    demonstration decides nothing."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot_policy_iim.annotate_keypoints import annotate
    from lerobot_policy_iim.checkpoint import shipped_part
    from lerobot_policy_iim.gcn.configuration_iim_gcn import IIMGcnConfig
    from lerobot_policy_iim.gcn.modeling_iim_gcn import IIMGcnPolicy
    from lerobot_policy_iim.keypoint.modeling_iim_keypoint import IIMKeypointPolicy

    from iim_experiments.table1 import TRAINED_BAGS, Recording, load_columns, record_all, train_part
    from iim_experiments.training import columns_batch, save_policy

    torch.set_num_threads(int(os.environ.get("IIM_THREADS", "1")))
    # table1's seeds per bag; a recorded demonstration is kept on a rerun
    record_all(
        [Recording(out / "demos" / b, b, 1, seed=1000 * i) for i, b in enumerate(TRAINED_BAGS)], workers
    )
    kp = out / "demos_kp" / "white"
    if not (kp / "meta" / "info.json").is_file():
        detector = IIMKeypointPolicy.from_pretrained(shipped_part("keypoint"))
        src = LeRobotDataset("local/iim_demos_white", root=out / "demos" / "white")
        annotate(detector, src, "local/iim_demos_white_kp", kp, progress=False)
    cols = load_columns([kp], ["observation.keypoints", "action"])
    keep = np.round(cols["action"][:, 0]).astype(int) <= 2  # G's frames: the adjusting stage's decisions
    cols = {k: v[keep] for k, v in cols.items()}
    cols["observation.keypoints"] = cols["observation.keypoints"].reshape(-1, 15, 19, 3)
    torch.manual_seed(0)
    policy = IIMGcnPolicy(IIMGcnConfig())
    report = train_part(policy, cols, steps, 8, seed=0)
    path = out / "smoke" / "gcn"
    save_policy(policy, path)
    back = IIMGcnPolicy.from_pretrained(path)
    batch = columns_batch(cols, np.arange(len(cols["action"])))
    with torch.no_grad():
        same = torch.allclose(policy.forward(batch)[0], back.forward(batch)[0], atol=1e-5)
    print(
        f"[smoke] G from scratch on {report['frames']} frames of one demonstration: loss "
        f"{report['loss_first']} -> {report['loss_last']} over {steps} steps; saved to {path} and "
        f"loaded back {'with the same loss' if same else 'with ANOTHER loss'}",
        flush=True,
    )
    if not same:
        raise RuntimeError(f"smoke stage: G saved to {path} loads back with another loss")
    return report


if __name__ == "__main__":
    raise SystemExit(main())
