"""``iim-benchmark reachability``: the reachability of the workspace (the top-down image's grasp candidates)
by the two arms, printed and drawn as a PNG map, and the other poses the primitives need (the lift and
place points of pick-and-place, the insert-and-lift end pose, the 15 side-view poses the left arm visits).

The policy may pick any pixel of the top-down image over the workspace as a grasp point, so which of them the
right arm (p1), both arms (p2) or at least one arm can grasp is a property of the rig. The map is recomputed
from the committed URDF (``iim_lerobot.kinematics.reachability`` computes it), so a moved base shows up here
first.

Run: ``iim-benchmark reachability --out docs/reachability.png``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from iim_lerobot.kinematics import frames as F
from iim_lerobot.kinematics.ik import DualArmKinematics
from iim_lerobot.kinematics.reachability import (
    GRASP_Z,
    STEP,
    ReachMap,
    primitive_poses,
    side_views,
    top_down_map,
)
from iim_lerobot.task.actions import WORKSPACE_HIGH, WORKSPACE_LOW


def plot(m: ReachMap, path: Path | str) -> Path:
    """The map: for every cell, which arms reach it at every yaw."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch, Rectangle

    r, lft = m.all_yaws("right"), m.all_yaws("left")
    code = np.where(r & lft, 3, np.where(r, 2, np.where(lft, 1, 0)))
    colors = ["#d62728", "#1f77b4", "#ff7f0e", "#2ca02c"]
    fig, ax = plt.subplots(figsize=(6.4, 5.2), dpi=80)
    step_x, step_y = m.xs[1] - m.xs[0], m.ys[1] - m.ys[0]
    extent = (m.xs[0] - step_x / 2, m.xs[-1] + step_x / 2, m.ys[0] - step_y / 2, m.ys[-1] + step_y / 2)
    ax.imshow(
        code,
        origin="lower",
        extent=extent,
        cmap=ListedColormap(colors),
        vmin=0,
        vmax=3,
        interpolation="nearest",
    )
    ax.add_patch(
        Rectangle(
            tuple(WORKSPACE_LOW[:2]),
            *(WORKSPACE_HIGH[:2] - WORKSPACE_LOW[:2]),
            fill=False,
            lw=1.0,
            ec="k",
            ls="--",
        )
    )
    for arm in F.ARMS:
        b = F.BASE_XYZ[arm]
        ax.plot(b[0], b[1], marker="^", color="k", ms=10, ls="")  # both bases face +y
        ax.annotate(
            f"{arm} base", (b[0], b[1]), textcoords="offset points", xytext=(0, 8), ha="center", fontsize=8
        )
    f = m.fractions()
    ax.set_title(
        f"top-down grasps at z={GRASP_Z} m, every yaw of {list(m.yaws_deg)} deg\n"
        f"right {f['right']:.0%}  left {f['left']:.0%}  both {f['both']:.0%}  either {f['either']:.0%}",
        fontsize=9,
    )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_xlim(-0.42, 0.42)
    ax.set_ylim(F.BASE_Y - 0.05, WORKSPACE_HIGH[1] + 0.03)
    ax.set_aspect("equal")
    labels = ["neither", "left only", "right only", "both"]
    ax.legend(
        handles=[Patch(color=c, label=t) for c, t in zip(colors, labels, strict=True)],
        loc="upper center",
        bbox_to_anchor=(0.5, -0.14),
        ncol=4,
        fontsize=8,
        frameon=False,
    )
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    """Print the reachability numbers and write the PNG map."""
    ap = argparse.ArgumentParser(prog="iim-benchmark reachability", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs/reachability.png", help="PNG map to write")
    ap.add_argument("--step", type=float, default=STEP, help="grid spacing (m)")
    args = ap.parse_args(argv)
    kin = DualArmKinematics()
    t0 = time.perf_counter()
    m = top_down_map(kin, step=args.step)
    dt = time.perf_counter() - t0
    print(
        f"bases: left {F.BASE_XYZ['left'].tolist()}, right {F.BASE_XYZ['right'].tolist()} (m), facing +y; "
        f"TCP {F.TCP_OFFSET} m beyond the flange"
    )
    print(
        f"top-down grasps at z = {GRASP_Z} m over the {len(m.xs)} x {len(m.ys)} grid ({args.step} m) of the "
        f"{WORKSPACE_HIGH[0] - WORKSPACE_LOW[0]:.3f} x {WORKSPACE_HIGH[1] - WORKSPACE_LOW[1]:.3f} m "
        f"workspace ({dt:.1f} s):"
    )
    print(f"  {'yaw (deg)':>12} {'right':>7} {'left':>7} {'both':>7} {'either':>7}")
    for per in [*m.yaws_deg, "all"]:
        f = m.fractions(per if per == "all" else per)
        label = "every yaw" if per == "all" else f"{per:g}"
        print(f"  {label:>12} " + " ".join(f"{f[k]:7.1%}" for k in ("right", "left", "both", "either")))
    print("primitive poses at the bag centre:")
    for text, arm, verdict in primitive_poses(kin):
        print(f"  {arm:>5} {verdict:>15}  {text}")
    views = side_views(kin)
    print(
        f"side views (left arm, flange looking at the bag): "
        f"pose reachable {sum(v[2] for v in views)}/{len(views)}, "
        f"position reachable {sum(v[3] for v in views)}/{len(views)}"
    )
    for i, p, full, pos in views:
        print(
            f"  side_{i:02d} at {np.round(p, 3).tolist()}: pose {'yes' if full else 'no'}, "
            f"position {'yes' if pos else 'no'}"
        )
    print(f"map written to {plot(m, args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
