"""``iim-benchmark grasps``: where φ's grasps close, judged on held-out expert states by the capture rule.

φ (``iim_sam``) chooses the grasp pixels and yaws of every p1 / p2 of the learned loop. This judges its
choices on the p1 / p2 frames of expert episodes it never trained on (drops of a seed range no Table 1
recording uses, and the held-out grey bag), with the loop's own selection rule
(``IIMSamPolicy.plan_from_values``, asked for p2 where the expert chose p2) and the loop's depth rule, the
paper's cylinder rule (``perception.sfm.grasp_depth``), on the exact film surface rather than an SfM cloud:
what is judged is the choice of pixel and yaw, not the depth. Each grasp is closed on the frame's recorded
``environment_state`` by the world's capture rule (``sim.primitives.jaw_capture``) and sorted by the film
it holds:

* ``handle``: handle film only (what the expert takes: ``expert.handle_grasp``);
* ``body``: film of the body, the bottom seal excepted;
* ``bottom``: the bottom seal among what it holds: the bag is lifted upside down and the filler falls out
  of the open mouth (the commonest health failure of the learned rows, docs/results/table1.md);
* ``nothing``: no film in the jaws: the pick moves nothing.

Beside each φ checkpoint (``--sam-path``, several to compare) it judges the expert's own grasps and RP's
random pixels of the bag mask (``strategies.RandomPick``), and gives the median table distance of the right
arm's grasp from the expert's.

    iim-benchmark grasps --record 20 --sam-path checkpoints/sam results/table1/parts/sam
"""

from __future__ import annotations

import argparse
import json
import os
from functools import lru_cache
from pathlib import Path
from types import SimpleNamespace
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

from iim_lerobot.task.primitives import HELD_CLASSES as GRASP_CLASSES  # noqa: E402

TOP = "observation.images.top"
# Held-out expert episodes: 1000 seeds apart per bag, far from table1's demonstrations (seeds below 5000)
# and its evaluation drops (from 100,000).
HELD_OUT_SEED = 300_000
HELD_OUT_BAGS = ("white", "red", "black", "grey")


@lru_cache
def bag_mesh(bag: str) -> Any:
    """The mesh of the bag variant ``bag`` (built once per process)."""
    from iim_lerobot.sim.bag import build_bag_mesh
    from iim_lerobot.sim.variants import resolve_bag

    return build_bag_mesh(resolve_bag(bag))


def frame_vertices(frames: dict[str, np.ndarray], i: int) -> tuple[Any, np.ndarray]:
    """Frame ``i``'s bag mesh and the film vertices of its recorded ``environment_state``."""
    from iim_lerobot.task.state import decode_state

    mesh = bag_mesh(str(frames["bag"][i]))
    return mesh, decode_state(frames["observation.environment_state"][i], len(mesh.points)).vertices


def grasp_class(mesh: Any, vertices: np.ndarray, point: np.ndarray, yaw: float) -> str:
    """What a top-down grasp at ``point`` with ``yaw`` holds in the state ``vertices``: one of
    ``GRASP_CLASSES`` (the capture rule's vertices against the mesh's handle and bottom-seal sets)."""
    from iim_lerobot.sim.primitives import held_class, jaw_capture

    return held_class(mesh, jaw_capture(vertices, mesh.triangles, point, yaw))


def exact_depth(mesh: Any, vertices: np.ndarray):
    """The loop's depth rule (``grasp_depth``, the paper's cylinder) on the exact film surface of the state:
    table xy (2,) -> grasp z, NaN where there is no film."""
    from iim_lerobot.perception.sfm.depth import grasp_depth
    from iim_lerobot.sim.bag import layer_surface

    cloud = layer_surface(vertices, mesh.triangles)
    return lambda xy: grasp_depth(cloud, np.asarray(xy, float)).z


def load_pick_frames(root: Path, bags: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The p1 / p2 frames of each bag's dataset ``root/<bag>``: top image, action, environment state and the
    bag of each frame (``bag``)."""
    from iim_experiments.table1.parts import load_bag_frames
    from iim_lerobot.task.actions import Primitive

    keys = [TOP, "action", "observation.environment_state"]
    return load_bag_frames(root, bags, keys, (int(Primitive.P1), int(Primitive.P2)), "grasps")


def grasps_of(action: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """The (point, yaw) of each arm's grasp in a p1 / p2 action vector, the right arm's first."""
    from iim_lerobot.task.actions import KIND, THETA_L, THETA_R, L, Primitive, R

    out = [(np.asarray(action[R], float), float(action[THETA_R]))]
    if int(round(action[KIND])) == int(Primitive.P2):
        out.append((np.asarray(action[L], float), float(action[THETA_L])))
    return out


def choose(frames: dict[str, np.ndarray], picker: str, sam: Any = None, seed: int = 0) -> np.ndarray:
    """The action (N, 19) ``picker`` takes on each frame: ``expert`` (the recorded one), ``random`` (RP) or
    ``sam`` (φ ``sam``), asked for p2 where the expert took p2, with the exact-surface depth."""
    import torch
    from lerobot_policy_iim.iim.strategies import RandomPick
    from torch import nn

    from iim_lerobot.task.actions import KIND, Primitive

    actions = frames["action"].astype(float)
    if picker == "expert":
        return actions
    rp = RandomPick(SimpleNamespace(fixed_grasp_height=0.03), nn.ModuleDict())
    mem = SimpleNamespace(rng=np.random.default_rng(seed), refused_px=[])
    out = np.zeros_like(actions)
    for i in range(len(actions)):
        depth = exact_depth(*frame_vertices(frames, i))
        want_p2 = int(round(actions[i, KIND])) == int(Primitive.P2)
        top = torch.from_numpy(frames[TOP][i : i + 1]).float() / 255.0
        if picker == "random":
            out[i] = rp.pick(top, want_p2, mem, depth, [])[0]
        else:
            values, masks = sam.predict_heatmaps(top)
            out[i] = sam.plan_from_values(values[0].numpy(), masks[0].numpy(), want_p2, depth)[0]
    return out


def frame_classes(actions: np.ndarray, frames: dict[str, np.ndarray]) -> list[list[str]]:
    """Per frame, the ``grasp_class`` of each arm's grasp of ``actions`` (N, 19) on the frame's state."""
    out = []
    for i, a in enumerate(actions):
        mesh, vertices = frame_vertices(frames, i)
        out.append([grasp_class(mesh, vertices, point, yaw) for point, yaw in grasps_of(a)])
    return out


def handles_in_view(frames: dict[str, np.ndarray]) -> np.ndarray:
    """(N,) bool: both handles of frame i's state wholly inside C_right's image (``top_view_coverage``).
    Where one is not, φ cannot see the grasp the expert takes; the expert, reading the state, still can."""
    from iim_lerobot.task.cameras import top_view_coverage

    out = np.zeros(len(frames["action"]), bool)
    for i in range(len(out)):
        mesh, vertices = frame_vertices(frames, i)
        out[i] = all(top_view_coverage(vertices, mesh.handle_vertices)["handles"].values())
    return out


def judge(
    actions: np.ndarray, frames: dict[str, np.ndarray], classes: list[list[str]] | None = None
) -> dict[str, Any]:
    """Every grasp of ``actions`` (N, 19) classed by ``grasp_class`` on its frame's state (``classes``, where
    ``frame_classes`` gave them already): counts per class with Wilson intervals, the median table distance
    (mm) of the right arm's grasp from the expert's, and p2 made where the expert took p2."""
    from iim_experiments.table1.report import wilson_interval
    from iim_lerobot.task.actions import KIND, Primitive, R
    from iim_lerobot.task.cameras import in_top_view

    classes = frame_classes(actions, frames) if classes is None else classes
    counts = dict.fromkeys(GRASP_CLASSES, 0)
    for c in (c for per_frame in classes for c in per_frame):
        counts[c] += 1
    # a grasp point outside the image is one φ cannot choose, and its frame trains φ on nothing there
    points = [point for a in actions for point, _ in grasps_of(a)]
    points_in_view = int(in_top_view(np.array(points)).sum()) if points else 0
    in_view = frames["handles_in_view"] if "handles_in_view" in frames else handles_in_view(frames)
    by_view = {k: dict.fromkeys(GRASP_CLASSES, 0) for k in ("in view", "out of view")}
    for seen, per_frame in zip(in_view, classes, strict=True):
        for c in per_frame:
            by_view["in view" if seen else "out of view"][c] += 1
    n = sum(counts.values())
    dist = np.linalg.norm(actions[:, R][:, :2] - frames["action"][:, R][:, :2], axis=1)
    asked = np.round(frames["action"][:, KIND]).astype(int) == int(Primitive.P2)
    made = np.round(actions[:, KIND]).astype(int) == int(Primitive.P2)
    return {
        "grasps": n,
        "p2_asked": int(asked.sum()),  # frames where the expert took p2 (the picker was asked for p2)
        "p2_made": int((asked & made).sum()),
        "classes": {
            c: {"k": k, "interval": [round(v, 3) for v in wilson_interval(k, n)]} for c, k in counts.items()
        },
        "median_mm_from_expert": round(float(np.median(dist)) * 1000, 1),
        # the grasps of frames with both handles wholly in C_right's image, and of those with one out of it
        "frames_handles_in_view": int(np.sum(in_view)),
        "by_view": by_view,
        "points_in_view": points_in_view,  # grasp points (one per arm) inside C_right's image
    }


def record_held_out(root: Path, bags: tuple[str, ...], n: int, workers: int) -> None:
    """``n`` successful expert episodes per bag under ``root/<bag>`` (``table1.record``; a complete folder
    is left as it is), seeds from ``HELD_OUT_SEED`` + 1000 x the bag's place in ``HELD_OUT_BAGS``."""
    from iim_experiments.table1.record import Recording, record_all

    for bag in bags:
        if bag not in HELD_OUT_BAGS:
            raise SystemExit(f"grasps: --bags takes {list(HELD_OUT_BAGS)}, got {bag!r}")
    recs = [Recording(root / b, b, n, seed=HELD_OUT_SEED + 1000 * HELD_OUT_BAGS.index(b)) for b in bags]
    record_all(recs, workers)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="iim-benchmark grasps", description=__doc__.split("\n\n")[0])
    ap.add_argument("--sam-path", nargs="+", default=["checkpoints/sam"], help="φ checkpoints to judge")
    ap.add_argument("--demos", type=Path, default=Path("results/grasps/demos"),
                    help="held-out expert episodes, one dataset per bag (<demos>/<bag>)")  # fmt: skip
    ap.add_argument("--bags", nargs="+", default=list(HELD_OUT_BAGS))
    ap.add_argument("--record", type=int, default=0,
                    help="first record (or complete) N successful expert episodes per bag "
                    "under --demos")  # fmt: skip
    ap.add_argument("--workers", type=int, default=2, help="processes recording the episodes")
    ap.add_argument("--p2-min-value", type=float, nargs="+", default=None,
                    help="judge each φ with these selection-rule thresholds for L (default: its config's, "
                    "the paper's 0.8)")  # fmt: skip
    ap.add_argument("--seed", type=int, default=0, help="RP's random generator")
    ap.add_argument("--output", type=Path, default=None, help="write the figures as JSON here")
    return ap


def main(argv: list[str] | None = None) -> int:
    import torch
    from lerobot_policy_iim.sam.modeling_iim_sam import IIMSamPolicy

    args = build_parser().parse_args(argv)
    torch.set_num_threads(int(os.environ.get("IIM_THREADS", "1")))
    bags = tuple(args.bags)
    if args.record:
        record_held_out(args.demos, bags, args.record, args.workers)
    frames = load_pick_frames(args.demos, bags)
    frames["handles_in_view"] = handles_in_view(frames)
    results: dict[str, Any] = {bag: {} for bag in (*bags, "all")}
    pickers: list[tuple[str, str, Any]] = [("expert", "expert", None), ("RP", "random", None)]
    for path in args.sam_path:
        for value in args.p2_min_value or [None]:
            sam = IIMSamPolicy.from_pretrained(path).eval()
            if value is not None:
                sam.config.p2_min_value = value
            label = f"φ {path}" + (f", L above {value:g}" if value is not None else "")
            pickers.append((label, "sam", sam))
    for name, picker, sam in pickers:
        actions = choose(frames, picker, sam, args.seed)
        classes = frame_classes(actions, frames)  # once per picker; each bag's rows and "all" count them
        for bag in results:
            sel = np.ones(len(actions), bool) if bag == "all" else frames["bag"] == bag
            sub = {k: v[sel] for k, v in frames.items()}
            results[bag][name] = judge(actions[sel], sub, [classes[i] for i in np.flatnonzero(sel)])

    n_frames = {b: int((frames["bag"] == b).sum()) for b in bags}
    print(f"p1 / p2 frames of {args.demos}: {n_frames}\n")
    print("| bags | grasps from | grasps | handle | body | bottom (tips the filler out) | nothing | "
          "median mm from the expert's | p2 made where the expert took p2 |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for bag, rows in results.items():
        for name, r in rows.items():
            cells = []
            for c in GRASP_CLASSES:
                k, (lo, hi) = r["classes"][c]["k"], r["classes"][c]["interval"]
                cells.append(f"{k} [{lo * 100:.0f}-{hi * 100:.0f}]")
            print(f"| {bag} | {name} | {r['grasps']} | {' | '.join(cells)} | {r['median_mm_from_expert']} "
                  f"| {r['p2_made']}/{r['p2_asked']} |")  # fmt: skip
    print(f"\nAll bags, by what C_right's image showed ({int(frames['handles_in_view'].sum())} of "
          f"{len(frames['action'])} frames with both handles wholly in view):\n")  # fmt: skip
    classes = ", ".join(GRASP_CLASSES)
    print(f"| grasps from | both handles in view: {classes} | a handle out of view: {classes} "
          "| grasp points in the image |")  # fmt: skip
    print("|---|---|---|---|")
    for name, r in results["all"].items():
        views = ("in view", "out of view")
        cells = [" / ".join(str(r["by_view"][v][c]) for c in GRASP_CLASSES) for v in views]
        print(f"| {name} | {cells[0]} | {cells[1]} | {r['points_in_view']}/{r['grasps']} |")
    if args.output is not None:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        run = {**vars(args), "demos": str(args.demos), "output": str(args.output)}
        args.output.write_text(json.dumps({"args": run, "frames": n_frames, "results": results}, indent=2))
        print(f"\nwritten: {args.output}")
    return 0
