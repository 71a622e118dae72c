"""iim-quickstart: the expert on a few seeded episodes of every bag variant, an ASR / KSR / FSR table and a
PNG strip of one episode (top view and one side view per step, ground-truth keypoints drawn)."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import gymnasium as gym  # noqa: E402
from tqdm import tqdm  # noqa: E402

import iim_lerobot.envs  # noqa: E402,F401  (registers the gym ids)
from iim_lerobot.cli.rollout import run_expert_episode, strip  # noqa: E402
from iim_lerobot.sim.variants import VARIANTS  # noqa: E402


def pct(k: int, n: int) -> str:
    return f"{100.0 * k / n:5.1f}% ({k}/{n})" if n else "   -"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=2, help="whole-task episodes per variant")
    ap.add_argument("--knot-episodes", type=int, default=1, help="knot-task episodes per variant")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--output-dir", type=Path, default=Path("outputs/quickstart"))
    args = ap.parse_args(argv)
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
            labels = ["drop"] + [f"{k + 1}: {s}" for k, s in enumerate(ep.steps)]
            path = args.output_dir / f"episode_{variant}_{seed}.png"
            cv2.imwrite(str(path), cv2.cvtColor(strip(ep.frames, labels), cv2.COLOR_RGB2BGR))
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


if __name__ == "__main__":
    main()
