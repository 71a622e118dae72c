"""``iim-benchmark set-down``: where the expert's pick-and-places leave the bag. The expert stands a bag by
setting it down (p1 by one handle, p2 by both); this measures, per bag and primitive, how often one
pick-and-place leaves the bag standing (``standing_pose``) or with its bottom seam on the table, and where the
bag was when the jaws opened: the grippers' height, the filler's lowest point and the film's lowest point
(``pick_and_place``'s ``released``). A bag let go with its filler in the air falls the rest of the way.

    iim-benchmark set-down [--variants BAG ...] [--drops N] [--steps N] [--p2-floor M]

Each seeded drop (seeds 1000 on) is followed by the expert's first ``--steps`` pick-and-places (fewer when it
declares the end or the world turns unhealthy); every one of them is a sample.
"""

from __future__ import annotations

import argparse
import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from iim_lerobot.sim.primitives import FILLER_RESTS  # noqa: E402
from iim_lerobot.sim.rings import BOTTOM_ON_TABLE  # noqa: E402


def set_down_samples(
    variant: str | dict, seeds: list[int], steps: int, p2_floor: float | None = None
) -> list[dict[str, Any]]:
    """One record per expert pick-and-place after each seeded drop: its primitive, the release state and
    the bag's pose after the settle; ``p2_floor`` replaces p2's lowest set-down height
    (``BagWorld.p2_floor``)."""
    from iim_lerobot import expert as E
    from iim_lerobot.sim.state import world_state
    from iim_lerobot.sim.variants import resolve_bag
    from iim_lerobot.sim.world import BagWorld
    from iim_lerobot.task.actions import Primitive, decode
    from iim_lerobot.task.state import encode_state

    small = (24, 32)  # no image is read: the smallest renders
    w = BagWorld(resolve_bag(variant), side_views=1, top_size=small, side_size=small, wrist_size=small)
    if p2_floor is not None:
        w.p2_floor = p2_floor
    out = []
    for seed in tqdm(seeds, desc="set-down", leave=False):
        w.reset(seed)
        for k in range(steps):
            if not w.health.ok:
                break
            a = decode(E.expert_action_from_state(encode_state(world_state(w, grasps=k))))
            if a.kind not in (Primitive.P1, Primitive.P2):
                break
            res = w.pick_and_place(a.grasps(), int(a.place))
            standing, _ = w.standing_pose()
            out.append({
                "seed": seed, "step": k, "primitive": a.kind.name, **res["released"],
                "standing": bool(standing), "healthy": bool(w.health.ok),
                "bottom_z": float(w.vertices[w.mesh.bottom, 2].mean()),
            })  # fmt: skip
    w.close()
    return out


def summarize(samples: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per primitive: the samples, how many left the bag standing and with its bottom seam on the table,
    how many let go of a filler still in the air, and the median heights (mm) at the release."""
    out = {}
    for prim in ("P1", "P2"):
        s = [r for r in samples if r["primitive"] == prim]
        if not s:
            continue

        def median_mm(key: str, rows: list[dict] = s) -> float:
            return round(1000 * float(np.median([r[key] for r in rows])), 0)

        out[prim] = {
            "n": len(s),
            "standing": sum(r["standing"] for r in s),
            "bottom_on_table": sum(r["bottom_z"] <= BOTTOM_ON_TABLE for r in s),
            "filler_in_the_air": sum(r["filler_bottom_z"] > FILLER_RESTS for r in s),
            "unhealthy": sum(not r["healthy"] for r in s),
            "gripper_mm": median_mm("gripper_z"),
            "filler_bottom_mm": median_mm("filler_bottom_z"),
            "film_min_mm": median_mm("film_min_z"),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    from iim_experiments.world_figures import parse_variants
    from iim_lerobot.sim.variants import VARIANTS, bag_label

    ap = argparse.ArgumentParser(prog="iim-benchmark set-down", description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), metavar="BAG",
                    help="variant names or JSON objects of overrides, as --env.bag takes them")  # fmt: skip
    ap.add_argument("--drops", type=int, default=10, help="seeded drops per bag (seeds 1000 on)")
    ap.add_argument("--steps", type=int, default=5, help="the expert's pick-and-places after each drop")
    ap.add_argument("--p2-floor", type=float, default=None, metavar="M",
                    help="p2's lowest set-down height (default: RELEASE_HEIGHT_P2, 0.25 m)")  # fmt: skip
    args = ap.parse_args(argv)
    if args.drops < 1 or args.steps < 1:
        ap.error(f"--drops {args.drops} and --steps {args.steps} must be >= 1")
    if args.p2_floor is not None and not 0.05 <= args.p2_floor <= 0.55:
        ap.error(f"--p2-floor {args.p2_floor} must lie in [0.05, 0.55] m (above the table, below the lift)")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    print("| bag | primitive | pick-and-places | bag standing after | bottom seam on the table after | "
          "filler in the air at the release | gripper mm at the release | filler's lowest mm | "
          "film's lowest mm |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for bag in parse_variants(ap, args.variants):
        seeds = list(range(1000, 1000 + args.drops))
        rows = summarize(set_down_samples(bag, seeds, args.steps, args.p2_floor))
        for prim, r in rows.items():
            print(f"| {bag_label(bag)} | {prim.lower()} | {r['n']} | {r['standing']} | "
                  f"{r['bottom_on_table']} | {r['filler_in_the_air']} | {r['gripper_mm']:.0f} | "
                  f"{r['filler_bottom_mm']:.0f} | {r['film_min_mm']:.0f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
