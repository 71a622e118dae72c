"""Table 1's stages 1 and 4: the keypoint detector f on PBPose, then G, φ, the knot primitives and the VBE
classifiers on the annotated demonstrations, each through the shared loop of ``iim_experiments.training``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from iim_experiments.table1.stages import (
    ROW_BASELINE,
    ROWS,
    TRAINED_BAGS,
    Size,
    cpu_seconds,
    recorded_episodes,
)
from iim_experiments.training import columns_batch, fit, save_policy


def stage_keypoint(out: Path, size: Size, seed: int) -> Path:
    """Generate the trained bags' PBPose set under ``pbpose/`` (once) and train the RLE detector f on its
    training split into ``parts/keypoint``."""
    from iim_experiments.eval_keypoints import make_config, train_detector
    from iim_lerobot.perception.pbpose import PBPoseConfig, load_arrays, read_sidecar, write_dataset

    root = out / "pbpose"
    if not (root / "meta" / "pbpose.json").exists():
        # the trained bags only: f never sees grey (the paper's unlearned bag), so its scenes would be
        # rendered for nothing (a quarter of the stage)
        cfg = PBPoseConfig(
            variants=TRAINED_BAGS,
            scenes_per_variant=size.pbpose_scenes,
            views_per_scene=size.pbpose_views,
            p_adjusted=size.pbpose_adjusted_pct / 100,
            seed=seed,
        )
        write_dataset(cfg, "local/pbpose", root)
    splits = read_sidecar(root)["splits"]
    train = load_arrays(root, episodes=splits["train_no_grey"] or None)
    args = argparse.Namespace(backbone="resnet10", input_size=(128, 128), lr=2e-3, no_augment=False)
    config = make_config(args, "rle", tuple(train.images.shape[1:3]))
    policy, _ = train_detector(config, train, size.keypoint_steps, size.batch_size, seed, log=False)
    path = out / "parts" / "keypoint"
    save_policy(policy, path)
    return path


def load_columns(
    roots: list[Path], keys: list[str], shrink: tuple[int, int] | None = None
) -> dict[str, np.ndarray]:
    """The named columns of every frame of the datasets, decoded once (images uint8 (N, 3, H, W)). With
    ``shrink`` every image is resized once to that (height, width) by VBE's own resize
    (``modeling_iim_vbe.shrink_views``), so a model that shrinks its input anyway does not resize the 15 side
    views at every training step (nor hold them at full size: 230 kB each at 240x320)."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot_policy_iim.vbe.modeling_iim_vbe import shrink_views

    def image(im: Any) -> np.ndarray:
        a = np.asarray(im.convert("RGB")).transpose(2, 0, 1)
        if shrink is None:
            return a
        x = shrink_views(torch.from_numpy(a).float().unsqueeze(0) / 255.0, shrink)[0]
        return (x * 255.0).round().clamp(0, 255).to(torch.uint8).numpy()

    cols: dict[str, list] = {k: [] for k in keys}
    for root in roots:
        hf = LeRobotDataset(f"local/{root.name}", root=root).hf_dataset.with_format(None)
        for k in keys:
            values = hf[k]
            if k.startswith("observation.images."):
                cols[k].append(np.stack([image(im) for im in values]))
            else:
                cols[k].append(np.asarray(values, dtype=np.float32))
    return {k: np.concatenate(v) for k, v in cols.items()}


def load_bag_frames(
    root: Path, bags: tuple[str, ...], keys: list[str], kinds: tuple[int, ...], command: str
) -> dict[str, np.ndarray]:
    """The frames whose action kind is one of ``kinds`` in each bag's dataset ``root/<bag>``: the named
    columns (``load_columns``) and the bag of each frame (``bag``). A folder that is not a recorded dataset
    stops ``command`` with its path."""
    from iim_lerobot.task.actions import KIND

    cols: dict[str, list] = {}
    for bag in bags:
        if not (root / bag / "meta" / "info.json").is_file():
            raise SystemExit(f"{command}: {root / bag} is not a recorded dataset (no meta/info.json)")
        c = load_columns([root / bag], keys)
        keep = np.isin(np.round(c["action"][:, KIND]).astype(int), kinds)
        for k, v in c.items():
            cols.setdefault(k, []).append(v[keep])
        cols.setdefault("bag", []).append(np.array([bag] * int(keep.sum())))
    return {k: np.concatenate(v) for k, v in cols.items()}


def train_part(policy: Any, cols: dict[str, np.ndarray], steps: int, batch_size: int, seed: int) -> dict:
    """lerobot-train's update (presets, clipping, ``forward``) on batches drawn from the decoded columns."""
    n = len(next(iter(cols.values())))
    return fit(policy, lambda idx: columns_batch(cols, idx), n, steps, min(batch_size, n), seed)


def parts_for(rows: tuple[str, ...]) -> set[str]:
    """The trained parts (folder names under ``parts/``) the rows run."""
    from lerobot_policy_iim.iim.configuration_iim import BASELINE_PARTS

    need: set[str] = set()
    for row in rows:
        if row in ROW_BASELINE:
            base = ROW_BASELINE[row]
            need |= {base if p == "vbe" else p for p in BASELINE_PARTS[base]}
    return need


# the action kinds (``action[0]``) each part decides and trains on
PART_KINDS: dict[str, tuple[int, ...]] = {
    "gcn": (0, 1, 2),
    "sam": (0, 1),
    "primitive": (3, 4),
    "vbe_t": (0, 1, 2),
    "vbe_s": (0, 1, 2),
}


def with_demo_frames(reports: dict[str, Any]) -> dict[str, dict]:
    """The part reports among ``reports`` (``stages.json``'s train stage) that name no ``demo_frames``,
    each given those of the stage's ``frames_by_kind``: a report written before parts named their own
    frames was trained on the stage's, and a later training run replaces the stage's with its own, so the
    pipeline writes these back before anything trains."""
    stage = reports.get("frames_by_kind")
    if stage is None:
        return {}
    return {name: {**rep, "demo_frames": {str(k): stage[str(k)] for k in PART_KINDS[name]}}
            for name, rep in reports.items()
            if name in PART_KINDS and isinstance(rep, dict) and "demo_frames" not in rep}  # fmt: skip


def stage_train(
    out: Path,
    size: Size,
    seed: int,
    rows: tuple[str, ...] = ROWS,
    reports: dict[str, dict] | None = None,
    released: dict[str, str] | None = None,
) -> dict:
    """Train every part the rows run on the annotated demonstrations of the trained bags (each part on the
    frames of the action kinds it decides); returns the training report of each part it trained.

    A part is there when ``parts/<part>`` holds it or ``released`` names its release. One that is there
    with the steps its size asks for (its earlier report in ``reports``, ``stages.json``'s) is skipped; one
    that is there with fewer steps goes on from those weights for the steps it lacks, along the same
    schedule (``schedule_start_step``), and its report counts the steps and CPU time of both runs; any
    other part is trained from scratch. ``iim_primitive`` also trains on the knot-task episodes under
    ``knot_demos/<bag>`` when every trained bag has them; its report names their count per bag
    (``knot_episodes``), and a primitive trained on other knot episodes than the folders hold now is trained
    again from scratch. A part is trained again from scratch when the demonstrations differ from those of
    its earlier training (the frames of each action kind it trains on, its report's ``demo_frames``; the
    pipeline gives a report without them those of ``with_demo_frames``): a rerun with more demonstrations
    trains on them."""
    import torch
    from lerobot_policy_iim.gcn.configuration_iim_gcn import IIMGcnConfig
    from lerobot_policy_iim.gcn.modeling_iim_gcn import IIMGcnPolicy
    from lerobot_policy_iim.primitive.configuration_iim_primitive import IIMPrimitiveConfig
    from lerobot_policy_iim.primitive.modeling_iim_primitive import IIMPrimitivePolicy, mean_knot_goals
    from lerobot_policy_iim.sam.configuration_iim_sam import IIMSamConfig
    from lerobot_policy_iim.sam.modeling_iim_sam import IIMSamPolicy
    from lerobot_policy_iim.vbe.configuration_iim_vbe import IIMVbeConfig
    from lerobot_policy_iim.vbe.modeling_iim_vbe import IIMVbePolicy

    roots = [out / "demos_kp" / bag for bag in TRAINED_BAGS]
    base = load_columns(roots, ["action"])
    kind = np.round(base["action"][:, 0]).astype(int)
    report: dict[str, Any] = {"frames_by_kind": {str(k): int((kind == k).sum()) for k in range(5)}}
    side = [f"observation.images.side_{i:02d}" for i in range(15)]
    top, wrists = (
        "observation.images.top",
        ["observation.images.wrist_right", "observation.images.wrist_left"],
    )
    steps = size.part_steps
    jobs = [
        ("gcn", IIMGcnPolicy, IIMGcnConfig(), ["observation.keypoints", "action"], steps),
        ("sam", IIMSamPolicy, IIMSamConfig(), [top, "action"], size.sam_steps),
        ("primitive", IIMPrimitivePolicy, IIMPrimitiveConfig(), [*wrists, "action"], steps),
        ("vbe_t", IIMVbePolicy, IIMVbeConfig(view="top"), [top, "action"], steps),
        ("vbe_s", IIMVbePolicy, IIMVbeConfig(view="side"), [*side, "action"], steps),
    ]
    need = parts_for(rows)
    reports, released = reports or {}, released or {}
    knot_roots = [out / "knot_demos" / bag for bag in TRAINED_BAGS]
    knot_episodes = (
        {bag: recorded_episodes(r) for bag, r in zip(TRAINED_BAGS, knot_roots, strict=True)}
        if all((r / "meta" / "info.json").exists() for r in knot_roots)
        else {}
    )
    for name, cls, cfg, keys, n_steps in jobs:
        path = out / "parts" / name
        if name not in need:
            continue
        kinds = PART_KINDS[name]
        demo_frames = {str(k): report["frames_by_kind"][str(k)] for k in kinds}
        earlier = reports.get(name, {}).get("demo_frames")
        source = path if (path / "model.safetensors").exists() else None
        if source is None and name in released and (Path(released[name]) / "model.safetensors").exists():
            source = Path(released[name])
        done = int(reports.get(name, {}).get("steps", n_steps)) if source is not None else 0
        if name == "primitive" and reports.get(name, {}).get("knot_episodes", {}) != knot_episodes:
            done = 0  # its knot frames are not the ones there now
        if earlier is not None and earlier != demo_frames:
            done = 0  # trained on other demonstrations than demos_kp holds now
        if source is not None and done >= n_steps:  # (a part there without a report counts as done)
            continue
        torch.manual_seed(seed)
        shrink = cfg.resolved_resize if name == "vbe_s" else None  # VBE-S shrinks its 15 views to 60x80
        keep = np.isin(kind, kinds)
        cols = {k: v[keep] for k, v in load_columns(roots, keys, shrink).items()}
        if name == "primitive" and knot_episodes:
            extra = load_columns(knot_roots, keys)
            cols = {k: np.concatenate([v, extra[k]]) for k, v in cols.items()}
        if name == "gcn":
            cols["observation.keypoints"] = cols["observation.keypoints"].reshape(-1, 15, 19, 3)
        if name == "primitive":
            cfg.goal_prior = mean_knot_goals(cols["action"])  # the regression starts at the mean goals
        if done:
            policy = cls.from_pretrained(source)
            policy.config.schedule_start_step = done  # the schedule goes on where the first run left it
            policy.train()
        else:
            policy = cls(cfg)
        batch = max(2, size.batch_size // 4) if name == "sam" else size.batch_size  # 16 copies per image
        c0 = cpu_seconds()
        # a continued part draws other batches than its first run did (seed + the steps done)
        report[name] = train_part(policy, cols, n_steps - done, batch, seed + done)
        report[name]["cpu_s"] = round(cpu_seconds() - c0, 1)
        report[name]["demo_frames"] = demo_frames
        if name == "primitive":
            report[name]["knot_episodes"] = knot_episodes
        if done:  # one report of both runs: loss_first is the first run's, loss_last this run's
            first, now = reports[name], report[name]
            report[name] = {**now, "steps": n_steps, "continued_from": done,
                            "cpu_s": round(now["cpu_s"] + first.get("cpu_s", 0.0), 1),
                            "wall_s": round(now["wall_s"] + first.get("wall_s", 0.0), 1),
                            "loss_first": first.get("loss_first"),
                            "loss_at_continuation": first.get("loss_last"),
                            "loss_first_continued": now["loss_first"]}  # fmt: skip
        save_policy(policy, path)
        del cols
    return report
