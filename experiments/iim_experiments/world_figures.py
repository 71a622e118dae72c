"""The bag world's figures (``iim-benchmark`` without a subcommand, or ``iim-benchmark world``): wall
seconds per primitive and per episode on one core, steps per second, render ms per image, the DI rate (a
direct insert-and-lift right after the drop, with the ground-truth rings) and the expert's ASR per variant.
This module needs no plugin: only the simulated world and the expert.

``--variants`` takes what ``--env.bag`` of the ``plastic_bag`` env takes: variant names or JSON objects of
overrides (``iim-benchmark --variants white '{"variant": "red", "width": 0.4}' --seeds 0 1 2``)."""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Iterator, Sequence
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from iim_experiments.rollout import run_expert_episode  # noqa: E402
from iim_lerobot.planning.insertion import SKELETON_NORMALS  # noqa: E402
from iim_lerobot.sim.rings import layers_tilt  # noqa: E402
from iim_lerobot.sim.variants import VARIANTS, bag_from_text, bag_label, resolve_bag  # noqa: E402
from iim_lerobot.sim.world import FILLER_OUTSIDE_NOTE, BagWorld  # noqa: E402
from iim_lerobot.task.primitives import ARMS, MAX_GRASPS  # noqa: E402
from iim_lerobot.task.skeleton import RINGS  # noqa: E402

PROTOTYPE_PICK_PLACE_S = 6.0  # DESIGN.md section 6: the ~240-vertex prototype, one pick-and-place


# The world is too easy when the paper's own end step, fed the exact keypoints, lifts more dropped bags
# than this: the bound, five times the paper's DI rate (4 %).
DI_TOO_EASY = 0.2
STACKED_TILT_DEG = 45.0  # a loop's layers lie more above each other than side by side
# The world's health notes (``sim.world.Health``) that say the filler left the bag or the physics blew up.
LOST_NOTES = ("filler out", "filler left the bag", "numerical blow-up")


def di_rate(
    variant: str | dict, drops: int, seed0: int = 1000, seeds: Sequence[int] | None = None
) -> dict[str, int]:
    """A direct insert-and-lift right after each seeded drop, three ways; successes of each, and ``drops``.

    ``variant`` is a variant name or a dict of overrides (``variants.resolve_bag``); the drops use
    ``seeds`` when given, else ``seed0 .. seed0 + drops - 1``.

    - ``tls_centre``: each gripper along its ring's TLS normal through the ring's centre.
    - ``end_step``: the paper's end step as the learned loop plans it (``planning.insertion``: TLS ring
      planes, deepest point of each opening, arms by table side), from the exact 3-D keypoints. It is the
      DI baseline of Table 1 with perfect perception, so the bound ``DI_TOO_EASY`` applies to it.
    - ``end_step_stacked``: of the ``end_step`` lifts, those from a bag whose two loops both lay with one
      layer above the other (``layers_tilt`` at least ``STACKED_TILT_DEG``), where a real film falls shut.
    - ``expert``: the privileged expert's own insertion (``expert.end_action`` without the standing
      condition: deepest point of each opening, levelled, a search for a path no other film crosses).
      It reads the whole mesh, which no method from images has; no path counts as a failure.
    """
    from iim_lerobot.expert import end_action
    from iim_lerobot.planning.insertion import end_action_from_skeleton

    seeds = list(range(seed0, seed0 + drops)) if seeds is None else list(seeds)
    w = BagWorld(resolve_bag(variant))
    ok = {"tls_centre": 0, "end_step": 0, "expert": 0, "drops": len(seeds), "end_step_stacked": 0}
    for s in tqdm(seeds, desc=f"DI {bag_label(variant)}", leave=False):
        w.reset(s, pose="drop")
        kp = w.keypoints_3d()
        stacked = min(layers_tilt(kp[list(idx)]) for idx in RINGS.values()) >= STACKED_TILT_DEG
        rings = w.ring_geometry()
        ok["tls_centre"] += bool(
            w.insert_and_lift({a: (rings[a]["centre"], -rings[a]["normal"]) for a in ARMS})["success"]
        )
        for key, plan in (
            ("end_step", lambda: end_action_from_skeleton(w.keypoints_3d())),
            ("expert", lambda: end_action(w.vertices, require_standing=False)),
        ):
            w.reset(s, pose="drop")
            a, _ = plan()
            if a is not None:
                lifted = bool(w.insert_and_lift(a.rings())["success"])
                ok[key] += lifted
                ok["end_step_stacked"] += lifted and stacked and key == "end_step"
    return ok


def expert_asr(
    variant: str | dict,
    episodes: int,
    seed0: int = 0,
    seeds: Sequence[int] | None = None,
    task: str = "adjust",
) -> dict:
    """The expert on the adjust task (drop -> standing -> insert-and-lift) or, with ``task="full"``, on the
    whole task (then on to the knot): ASR, FSR (the whole task only), grasps, wall s/episode, filler
    health, on ``seeds`` when given, else ``seed0 .. seed0 + episodes - 1``."""
    from iim_lerobot.envs.plastic_bag import PlasticBagEnv

    tiny = (24, 32)  # the expert reads the ground truth; images are not needed for this figure
    env = PlasticBagEnv(task=task, bag=variant, side_views=1, top_size=tiny, side_size=tiny, wrist_size=tiny)
    seeds = list(range(seed0, seed0 + episodes)) if seeds is None else list(seeds)
    episodes = len(seeds)
    ok, knotted, grasps, walls, outside, lost = 0, 0, [], [], [], 0
    for s in tqdm(seeds, desc=f"expert {bag_label(variant)}", leave=False):
        t = time.perf_counter()
        ep = run_expert_episode(env, bag_label(variant), s)
        walls.append(time.perf_counter() - t)
        ok += ep.adjusted
        knotted += ep.success and task == "full"
        outside.append(ep.filler_outside)
        lost += any(h.startswith(LOST_NOTES) for h in ep.health)
        if ep.adjusted:
            grasps.append(ep.grasps)
    env.close()
    return {
        "asr": ok / episodes,
        "fsr": knotted / episodes if task == "full" else float("nan"),
        "lost": lost,
        "n": episodes,
        "grasps_mean": float(np.mean(grasps)) if grasps else float("nan"),
        "grasps_median": float(np.median(grasps)) if grasps else float("nan"),
        "episode_s": float(np.mean(walls)),
        "filler_poked_out": int(np.sum(np.array(outside) > FILLER_OUTSIDE_NOTE)),
        "filler_outside_max_m": float(np.max(outside)),
    }


END_NOISE_SIGMAS_MM = (0.0, 5.0, 10.0, 20.0, 30.0)


def expert_end_states(
    variant: str | dict, seeds: range, **env_kwargs: Any
) -> Iterator[tuple[int, Any, dict]]:
    """Yield (seed, env, obs) at each state where the expert declares the end of ``variant``'s adjust task,
    before it acts (seeds it does not stand within the grasp limit are skipped). ``env_kwargs`` go to
    ``PlasticBagEnv`` (image sizes, views); the env is closed when the generator is."""
    from iim_lerobot.envs.plastic_bag import PlasticBagEnv
    from iim_lerobot.expert import expert_action_from_state
    from iim_lerobot.task.actions import Primitive, decode

    env = PlasticBagEnv(task="adjust", bag=variant, **env_kwargs)
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            done = False
            while not done:
                vec = expert_action_from_state(obs["environment_state"])
                if decode(vec).kind is Primitive.END:
                    break
                obs, _, term, trunc, _ = env.step(vec)
                done = term or trunc
            if not done:
                yield seed, env, obs
    finally:
        env.close()


def end_step_noise(
    variant: str | dict,
    episodes: int,
    sigmas_mm: tuple[float, ...] = END_NOISE_SIGMAS_MM,
    draws: int = 4,
    normals: tuple[str, ...] = ("tls",),
) -> dict[tuple[str, float], tuple[int, int]]:
    """How good the learned end step's skeleton must be. At each state where the expert declares the end
    (adjust task, seeds 0..episodes-1), the paper's end step (``planning.insertion``: TLS ring planes,
    deepest point) is planned from the ground-truth 3-D keypoints plus Gaussian noise of sigma per
    coordinate and executed, ``draws`` times per sigma from one snapshot, once per insertion ``normals``
    (``planning.insertion.SKELETON_NORMALS``) on the same noisy skeleton. Returns (normal, sigma) -> (lifted,
    tried)."""
    from iim_lerobot.planning.insertion import end_action_from_skeleton

    tiny = (24, 32)
    rng = np.random.default_rng(0)
    tally = {(h, s): [0, 0] for h in normals for s in sigmas_mm}
    states = expert_end_states(
        variant, range(episodes), side_views=1, top_size=tiny, side_size=tiny, wrist_size=tiny
    )
    for _, env, _ in tqdm(states, total=episodes, desc=f"end noise {bag_label(variant)}", leave=False):
        w = env.world
        snap, kp = w.snapshot(), w.keypoints_3d()
        for s in sigmas_mm:
            for _ in range(draws if s > 0 else 1):
                noisy = kp + rng.normal(0.0, s / 1000.0, kp.shape)
                for h in normals:
                    w.restore(snap)
                    act, _ = end_action_from_skeleton(noisy, normal=h)
                    tally[h, s][0] += bool(act is not None and w.insert_and_lift(act.rings())["success"])
                    tally[h, s][1] += 1
    return {key: (k, n) for key, (k, n) in tally.items()}


def speed(variant: str | dict = "white", n: int = 3) -> dict:
    """Wall seconds of one p1 pick-and-place with settling and physics steps per second, on ``n`` seeded
    drops (seeds 0 on) of ``variant``, each grasped at its highest film point and placed in situ (one rule
    for every bag, so a bag and its flat reference are timed on the same motion); render ms per image."""
    w = BagWorld(resolve_bag(variant))
    out = {"pick_place_s": [], "steps_per_s": [], "render_top_ms": [], "render_side_ms": []}
    for s in range(n):
        w.reset(s, pose="drop")
        v = w.vertices
        top = v[np.argmax(v[:, 2])]
        grasp = np.array([top[0], top[1], max(top[2] - 0.01, 0.004)])
        t, t_sim = time.perf_counter(), w.data.time
        w.pick_and_place({"right": (grasp, 0.0)}, 0)
        dt = time.perf_counter() - t
        out["pick_place_s"].append(dt)
        out["steps_per_s"].append((w.data.time - t_sim) / w.model.opt.timestep / dt)
        for cam, key in (("top", "render_top_ms"), ("side_00", "render_side_ms")):
            t = time.perf_counter()
            for _ in range(10):
                w.render(cam)
            out[key].append((time.perf_counter() - t) * 100)
    w.close()
    return {k: float(np.mean(v)) for k, v in out.items()}


def parse_variants(ap: argparse.ArgumentParser, texts: Sequence[str]) -> list[str | dict]:
    """``--variants``: each a variant name or a JSON object of overrides (``variants.bag_from_text``),
    checked by ``resolve_bag``; a bad one ends the command with ``ap.error`` naming it."""
    bags: list[str | dict] = []
    for text in texts:
        try:
            bag = bag_from_text(text)
            resolve_bag(bag)
        except (ValueError, TypeError) as e:
            ap.error(f"--variants {text!r}: {e}")
        bags.append(bag)
    return bags


def main(argv: list[str] | None = None) -> int:
    """Print the world's figures."""
    ap = argparse.ArgumentParser(prog="iim-benchmark", description=__doc__)
    ap.add_argument("--drops", type=int, default=100, help="seeded drops per variant for the DI rate")
    ap.add_argument(
        "--variants",
        nargs="+",
        default=list(VARIANTS),
        metavar="BAG",
        help="variant names or JSON objects of overrides, as --env.bag takes them (default: every variant)",
    )
    ap.add_argument(
        "--seeds",
        nargs="+",
        type=int,
        default=None,
        help="seeds of the DI drops (instead of 1000 .. 1000 + drops - 1) and, with --episodes N > 0, of the "
        "expert's episodes (instead of 0 .. N - 1)",
    )
    ap.add_argument("--skip-di", action="store_true")
    ap.add_argument("--speed-drops", type=int, default=5, help="drops the p1 wall time is averaged over")
    ap.add_argument("--episodes", type=int, default=0, help="expert adjust-task episodes per variant (ASR)")
    ap.add_argument(
        "--task",
        choices=("adjust", "full"),
        default="adjust",
        help="the expert's episodes: the adjust task (ASR) or the whole task (ASR and FSR)",
    )
    ap.add_argument(
        "--end-noise",
        type=int,
        default=0,
        metavar="N",
        help="N expert end states per variant: lift rate of the paper's end step from noisy true keypoints",
    )
    args = ap.parse_args(argv)
    bags = parse_variants(ap, args.variants)
    if args.drops < 1 and not args.skip_di and args.seeds is None:
        ap.error(f"--drops {args.drops} must be >= 1 (or pass --skip-di)")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    print(f"mujoco {mujoco.__version__}, one thread")
    sp = speed("white", n=args.speed_drops)
    flat = speed({"variant": "white", "gusset_depth": 0.0}, n=args.speed_drops)
    print(
        f"pick-and-place (p1, with settling, white, {args.speed_drops} drops): {sp['pick_place_s']:.2f} s "
        "wall; "
        f"the flat bag of the same size in the same run {flat['pick_place_s']:.2f} s: ratio "
        f"{sp['pick_place_s'] / flat['pick_place_s']:.2f} (prototype {PROTOTYPE_PICK_PLACE_S:.0f} s: ratio "
        f"{sp['pick_place_s'] / PROTOTYPE_PICK_PLACE_S:.2f})"
    )
    print(
        f"physics: {sp['steps_per_s']:.0f} steps/s (flat bag {flat['steps_per_s']:.0f}); render top 160x120: "
        f"{sp['render_top_ms']:.1f} ms, side 320x240: {sp['render_side_ms']:.1f} ms"
    )
    if not args.skip_di:
        for bag in bags:
            v = bag_label(bag)
            r = di_rate(bag, args.drops, seeds=args.seeds)
            n = r["drops"]
            flag = f"  <- world too easy (> {DI_TOO_EASY:.0%})" if r["end_step"] / n > DI_TOO_EASY else ""
            print(
                f"DI rate {v:6s} (paper 4%): the paper's end step from the exact keypoints "
                f"{100 * r['end_step'] / n:5.1f}% ({r['end_step']}/{n}), along the TLS normals through the "
                f"ring centres {100 * r['tls_centre'] / n:5.1f}% ({r['tls_centre']}/{n}), the privileged "
                f"expert's insertion {100 * r['expert'] / n:5.1f}% ({r['expert']}/{n}){flag}; of the end "
                f"step's lifts, {r['end_step_stacked']} from a bag whose loops both lay layer above layer "
                f"(tilt >= {STACKED_TILT_DEG:.0f} deg)"
            )
    if args.episodes:
        for bag in bags:
            v = bag_label(bag)
            r = expert_asr(bag, args.episodes, seeds=args.seeds, task=args.task)
            flag = (
                "  <- below the 90% target"
                if min(r["asr"], r["fsr"] if args.task == "full" else 1) < 0.9
                else ""
            )
            fsr = f"FSR {100 * r['fsr']:5.1f}%, " if args.task == "full" else ""
            print(
                f"expert {v:6s}: ASR {100 * r['asr']:5.1f}% of {r['n']} within {MAX_GRASPS} grasps, {fsr}"
                f"grasps mean {r['grasps_mean']:.1f} median {r['grasps_median']:.0f} (paper ~4), "
                f"{r['episode_s']:.1f} s/episode{flag}; the filler poked more than "
                f"{FILLER_OUTSIDE_NOTE * 100:.0f} cm out through the film in "
                f"{r['filler_poked_out']}/{r['n']} (at most {r['filler_outside_max_m'] * 1000:.0f} mm); the "
                f"filler lost or the physics blown up in {r['lost']}/{r['n']}"
            )
    if args.end_noise:
        for bag in bags:
            v = bag_label(bag)
            res = end_step_noise(bag, args.end_noise, normals=SKELETON_NORMALS)
            for h in SKELETON_NORMALS:
                rates = {s: kn for (g, s), kn in res.items() if g == h}
                cells = [f"{s:g} mm {100 * k / max(n, 1):.0f}% ({k}/{n})" for s, (k, n) in rates.items()]
                print(f"end step from true keypoints + noise (sigma per coord.), {v}, {h} normal:", end=" ")
                print(", ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
