"""``iim-benchmark decision-time``: the wall time of one IIM pick decision on one core, by part, beside the
exhaustive-matching SfM measured on the same views in the same run.

A pick decision is the paper's per-step loop without the robot: f (``iim_keypoint``) on the h = 15 side
views, G (``iim_gcn``), the SfM cloud of the side views and the cylinder rule at the grasp point, φ
(``iim_sam``: 16 rotations of the segmented top view) with the selection rule, and the placement rule.
G's answer is overridden to p2 so every timed decision runs the whole pick path. The times do not depend
on the weights, so without ``--parts`` the parts are built untrained at their default sizes.

The target (the paper's figure, DESIGN.md section 6): one decision <= 1.5 s on one core.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

TARGET_S = 1.5


def build_policy(parts: Path | None, sfm_preset: str):
    from lerobot_policy_iim.gcn.configuration_iim_gcn import IIMGcnConfig
    from lerobot_policy_iim.iim.configuration_iim import IIMConfig
    from lerobot_policy_iim.iim.modeling_iim import IIMPolicy, encode_part_config
    from lerobot_policy_iim.keypoint.configuration_iim_keypoint import IIMKeypointConfig
    from lerobot_policy_iim.primitive.configuration_iim_primitive import IIMPrimitiveConfig
    from lerobot_policy_iim.sam.configuration_iim_sam import IIMSamConfig

    if parts is not None:
        paths = {f"{p}_path": str(parts / p) for p in ("keypoint", "gcn", "sam", "primitive")}
        return IIMPolicy(IIMConfig(sfm_preset=sfm_preset, **paths))
    defaults = {
        "keypoint": IIMKeypointConfig(),
        "gcn": IIMGcnConfig(),
        "sam": IIMSamConfig(),
        "primitive": IIMPrimitiveConfig(),
    }
    return IIMPolicy(
        IIMConfig(sfm_preset=sfm_preset, parts={k: encode_part_config(v) for k, v in defaults.items()})
    )


def main(argv: list[str] | None = None) -> int:
    import gymnasium as gym
    import torch
    from lerobot_policy_iim.iim.configuration_iim import SFM_PRESET_NAMES
    from lerobot_policy_iim.iim.modeling_iim import EpisodeMemory, sfm_settings

    import iim_lerobot.envs  # noqa: F401  (registers the gym ids)
    from iim_experiments.rollout import obs_to_batch
    from iim_lerobot.perception.sfm import sparse_cloud

    ap = argparse.ArgumentParser(prog="iim-benchmark decision-time", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--parts", type=Path, default=None, help="a table1 run's parts/ folder (trained parts)")
    ap.add_argument("--decisions", type=int, default=5, help="timed decisions (one dropped bag each)")
    ap.add_argument("--bag", default="white")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sfm-preset", default="fast", choices=SFM_PRESET_NAMES)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    policy = build_policy(args.parts, args.sfm_preset)
    env = gym.make("iim/PlasticBag-v0", bag=args.bag)
    rows: list[dict[str, float]] = []
    baseline_ms: list[float] = []
    for i in range(args.decisions + 1):  # the first decision warms caches and is not counted
        obs, _ = env.reset(seed=args.seed + i)
        batch = {k: v[0] for k, v in obs_to_batch(obs).items()}
        t0 = time.perf_counter()
        _, info = policy.decide(batch, EpisodeMemory(), category=1)
        total = (time.perf_counter() - t0) * 1000
        views = policy.side_views(batch)
        images = [(v.permute(1, 2, 0) * 255).round().byte().numpy() for v in views]
        t1 = time.perf_counter()
        sparse_cloud(images, policy.calibrations(tuple(views.shape[-2:])), **sfm_settings("exhaustive"))
        if i > 0:
            rows.append({**info["ms"], "total": total})
            baseline_ms.append((time.perf_counter() - t1) * 1000)
    env.close()

    parts = [k for k in rows[0] if k != "total"]
    med = {k: float(np.median([r[k] for r in rows])) for k in [*parts, "total"]}
    base = float(np.median(baseline_ms))
    print(
        f"\nOne IIM pick decision on one core, median of {len(rows)} (bag {args.bag}, SfM {args.sfm_preset})"
    )
    for k in parts:
        print(f"  {k:14s} {med[k]:8.0f} ms  ({100 * med[k] / med['total']:4.1f} %)")
    print(
        f"  {'total':14s} {med['total']:8.0f} ms  "
        f"(target {TARGET_S * 1000:.0f} ms: ratio {med['total'] / 1000 / TARGET_S:.2f})"
    )
    with_exhaustive = med["total"] - med.get("sfm", 0.0) + base
    print(
        f"  exhaustive SfM on the same views: {base:.0f} ms "
        f"(ratio fast / exhaustive {med.get('sfm', 0.0) / base:.2f});"
    )
    print(f"  the decision with it would take {with_exhaustive:.0f} ms")
    return 0
