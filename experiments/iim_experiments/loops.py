"""``iim-benchmark loops``: how open the handle loops are, per bag, right after the drop and at the states
where the expert declares the end (the bag standing, before insert-and-lift), and how spread the dropped bag
lies. Per state and loop: the opening's area on its TLS plane and the clearance round its aim point (the
deepest point of the opening: ``sim.rings.loop_opening``) and how its layers lie (``sim.rings.layers_tilt``:
0 side by side, 90 one above the other); per drop: the top-view footprint over the laid-flat
area (``sim.rings.footprint_area``), and whether the filler left the bag so that the drop was drawn again
(``BagWorld.reset``).

    iim-benchmark loops [--variants BAG ...] [--drops N] [--episodes N] [--flat] [--pictures DIR]

``--flat`` measures each bag's drops again with ``gusset_depth=0`` (the flat pillow bag of the same size)
in the same run (the expert's env runs T-shirt bags only, so the flat bag has no standing states).
``--pictures DIR`` writes, per bag, a dropped and a standing bag seen from the side at 320x240.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from iim_lerobot.sim.rings import INSERT_MIN_CLEARANCE, footprint_area, loop_openings  # noqa: E402
from iim_lerobot.sim.variants import VARIANTS, BagParams, bag_label, resolve_bag  # noqa: E402

PICTURE_SIZE = (240, 320)  # (height, width) of the pictures
PICTURE_DISTANCE = 0.75  # m from the bag's centre
PICTURE_ELEVATION = -20.0  # degrees


def state_record(world, params: BagParams) -> dict:
    """The loops and the footprint of ``world``'s bag now."""
    v = world.vertices
    loops = loop_openings(v, world.mesh)
    return {
        "clearance_mm": [1000 * loops[h]["clearance"] for h in ("left", "right")],
        "area_cm2": [1e4 * loops[h]["area"] for h in ("left", "right")],
        "tilt_deg": [loops[h]["tilt_deg"] for h in ("left", "right")],
        "footprint": footprint_area(v, world.mesh.triangles) / (params.width * params.length),
    }


def drop_states(params: BagParams, seeds: list[int], picture: Path | None = None) -> list[dict]:
    """``state_record`` right after each seeded drop; the first drop's side view goes to ``picture``."""
    from iim_lerobot.sim.world import BagWorld

    w = BagWorld(params, side_views=1, side_size=PICTURE_SIZE)
    out = []
    for i, s in enumerate(tqdm(seeds, desc="drops", leave=False)):
        w.reset(s, pose="drop")
        out.append({"seed": s, "ok": w.health.ok, "draws": w.drop_draws, "spilled": w.drop_spilled(),
                    **state_record(w, params)})  # fmt: skip
        if picture is not None and i == 0:
            _save(picture, side_picture(w))
    w.close()
    return out


def standing_states(bag: str | dict, seeds: list[int], picture: Path | None = None) -> list[dict]:
    """``state_record`` at each state where the expert declares the end (seeds it does not stand within
    the grasp limit give none); the first one's side view goes to ``picture``."""
    from iim_experiments.world_figures import expert_end_states

    params = resolve_bag(bag)
    tiny = (24, 32)
    out = []
    states = expert_end_states(
        bag, seeds, side_views=1, top_size=tiny, side_size=PICTURE_SIZE, wrist_size=tiny
    )
    for seed, env, _ in tqdm(states, total=len(seeds), desc="standing", leave=False):
        out.append({"seed": seed, **state_record(env.world, params)})
        if picture is not None and len(out) == 1:
            _save(picture, side_picture(env.world))
    return out


def side_picture(world) -> np.ndarray:
    """The bag from its front or back at 320x240: a free camera aimed at the bag's centre, looking across its
    handles' loops (at right angles to their normals), slightly from above."""
    import mujoco

    n = loop_openings(world.vertices, world.mesh)["left"]["normal"]
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = world.vertices.mean(axis=0)
    cam.distance = PICTURE_DISTANCE
    cam.azimuth = float(np.degrees(np.arctan2(n[1], n[0]))) + 90.0
    cam.elevation = PICTURE_ELEVATION
    r = world.renderer(PICTURE_SIZE)
    r.update_scene(world.data, camera=cam)
    return r.render().copy()


def _save(path: Path, rgb: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def summary(states: list[dict]) -> dict:
    """Median and quartiles of the loops' clearance (mm) and area (cm^2) over ``states``, the share of loops
    a finger enters (clearance at least ``INSERT_MIN_CLEARANCE``) and the median footprint fraction."""
    if not states:
        return {"states": 0}
    c = np.concatenate([s["clearance_mm"] for s in states])
    a = np.concatenate([s["area_cm2"] for s in states])
    return {
        "states": len(states),
        "clearance_mm": np.percentile(c, [25, 50, 75]).round(1).tolist(),
        "area_cm2": np.percentile(a, [25, 50, 75]).round(1).tolist(),
        "tilt_deg": np.percentile(np.concatenate([s["tilt_deg"] for s in states]), [25, 50, 75])
        .round(0)
        .tolist(),
        "open": float(np.mean(c >= 1000 * INSERT_MIN_CLEARANCE)),
        "footprint": float(np.median([s["footprint"] for s in states])),
        # drops only: how many were drawn again because the filler left the bag (``BagWorld.reset``), and
        # how many still had it out after the last draw
        "redrawn": sum(s.get("draws", 1) > 1 for s in states),
        "spilled": sum(bool(s.get("spilled", False)) for s in states),
    }


def _row(label: str, kind: str, s: dict) -> str:
    if not s["states"]:
        return f"| {label} | {kind} | 0 | - | - | - | - | - | - |"
    c, a, t = s["clearance_mm"], s["area_cm2"], s["tilt_deg"]
    redrawn = f"{s['redrawn']} ({s['spilled']} still out)" if kind == "dropped" else "-"
    return (
        f"| {label} | {kind} | {s['states']} | {c[1]:.0f} ({c[0]:.0f}-{c[2]:.0f}) "
        f"| {a[1]:.0f} ({a[0]:.0f}-{a[2]:.0f}) | {t[1]:.0f} ({t[0]:.0f}-{t[2]:.0f}) "
        f"| {100 * s['open']:.0f} % | {s['footprint']:.2f} | {redrawn} |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="iim-benchmark loops", description=__doc__)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), metavar="BAG",
                    help="variant names or JSON objects of overrides, as --env.bag takes them")  # fmt: skip
    ap.add_argument("--drops", type=int, default=20, help="seeded drops per bag (seeds 1000 on)")
    ap.add_argument("--episodes", type=int, default=10, help="expert adjust episodes per bag (seeds 0 on)")
    ap.add_argument("--flat", action="store_true", help="also each bag with gusset_depth=0, the flat bag")
    ap.add_argument(
        "--pictures", type=Path, default=None, metavar="DIR", help="write <DIR>/<bag>_{dropped,standing}.png"
    )
    args = ap.parse_args(argv)
    if args.drops < 0 or args.episodes < 0:
        ap.error(f"--drops {args.drops} and --episodes {args.episodes} must be >= 0")
    from iim_experiments.world_figures import parse_variants

    bags: list[str | dict] = []
    for bag in parse_variants(ap, args.variants):
        bags.append(bag)
        if args.flat:
            bags.append({**({"variant": bag} if isinstance(bag, str) else bag), "gusset_depth": 0.0})
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    print("| bag | state | states | clearance mm, median (quartiles) | area cm^2 | layers' tilt deg "
          "| loops a finger enters | footprint / laid flat "
          "| drops drawn again (filler out of the bag) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for bag in bags:
        label, params = bag_label(bag), resolve_bag(bag)
        name = label if isinstance(bag, str) and args.pictures else None
        pic = {k: args.pictures / f"{name}_{k}.png" if name else None for k in ("dropped", "standing")}
        seeds = list(range(1000, 1000 + args.drops))
        drops = drop_states(params, seeds, pic["dropped"]) if args.drops else []
        # the expert's env runs T-shirt bags only (the flat bag's mesh has another state layout)
        episodes = args.episodes if params.gusset_depth > 0 else 0
        stand = standing_states(bag, list(range(episodes)), pic["standing"]) if episodes else []
        print(_row(label, "dropped", summary(drops)))
        print(_row(label, "standing", summary(stand)), flush=True)
    return 0
