"""PBPose as a LeRobot dataset: its features, the scenes rendered in worker processes, writing it with its
``meta/pbpose.json`` sidecar, and reading it back as arrays."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from iim_lerobot.perception.pbpose.config import (
    BACKGROUNDS,
    CAMERA_NAMES,
    FILLER_NAMES,
    ILLUMINATION_NAMES,
    KNOT_STATES,
    PLACEMENTS,
    SIDECAR,
    SPLITS,
    SYMMETRIES,
    TASK,
    VARIANT_NAMES,
    VIEW_NAMES,
    PBPoseConfig,
    ScenePlan,
    scene_plans,
    split_episodes,
)
from iim_lerobot.perception.pbpose.scene import SceneGenerator
from iim_lerobot.task.skeleton import EDGES, KEYPOINT_NAMES, NUM_KEYPOINTS


def dataset_features(cfg: PBPoseConfig) -> dict[str, dict]:
    """LeRobot features of PBPose (documented in ``datasets/pbpose.md``)."""
    h, w = cfg.image_size
    kp_names = {"keypoints": list(KEYPOINT_NAMES), "values": ["x", "y", "visibility"]}

    def label(names: list[str] | tuple[str, ...]) -> dict:
        return {"dtype": "int64", "shape": (1,), "names": {"categories": list(names)}}

    def floats(names: tuple[str, ...]) -> dict:
        return {"dtype": "float32", "shape": (len(names),), "names": list(names)}

    return {
        "observation.image": {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]},
        "observation.keypoints": {"dtype": "float32", "shape": (NUM_KEYPOINTS, 3), "names": kp_names},
        "observation.bbox": floats(("x", "y", "width", "height")),
        "label.keypoints_mesh": {"dtype": "float32", "shape": (NUM_KEYPOINTS, 3), "names": kp_names},
        "label.symmetry": label(SYMMETRIES),
        "label.variant": label(VARIANT_NAMES),
        "label.filler": label(FILLER_NAMES),
        "label.placement": label(PLACEMENTS),
        "label.knot_state": label(KNOT_STATES),
        "label.background": label(BACKGROUNDS),
        "label.split": label(SPLITS),
        "label.scene": {"dtype": "int64", "shape": (1,), "names": None},
        "label.adjust_steps": {"dtype": "int64", "shape": (1,), "names": None},
        "label.area": floats(("mask_pixels",)),
        "label.illumination": floats(ILLUMINATION_NAMES),
        "label.view": floats(VIEW_NAMES),
        "label.camera": floats(CAMERA_NAMES),
    }


_WORKER_GEN: SceneGenerator | None = None


def _worker_scene(args: tuple[dict, ScenePlan]) -> list[dict[str, np.ndarray]]:
    global _WORKER_GEN
    cfg_dict, plan = args
    if _WORKER_GEN is None:
        cfg = PBPoseConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg_dict.items()})
        _WORKER_GEN = SceneGenerator(cfg)
    return _WORKER_GEN.scene(plan)


def iter_scenes(cfg: PBPoseConfig, plans: list[ScenePlan], workers: int = 1) -> Iterator[list[dict]]:
    """Frames of each scene, in plan order; ``workers`` > 1 renders scenes in spawned processes (one
    thread each). The output does not depend on ``workers``."""
    if workers <= 1:
        gen = SceneGenerator(cfg)
        try:
            for p in plans:
                yield gen.scene(p)
        finally:
            gen.close()
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    env = {"OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    os.environ.update(env)  # inherited by the spawned workers
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
        yield from ex.map(_worker_scene, [(cfg.to_dict(), p) for p in plans])


def write_dataset(
    cfg: PBPoseConfig,
    repo_id: str,
    root: str | Path,
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Generate PBPose into a new LeRobot dataset at ``root`` (which must not exist yet); returns root.

    One episode per scene, one frame per view, PNG images; ``meta/pbpose.json`` records the config, the
    label vocabularies and the split episode lists (``split_episodes``)."""
    import time

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cfg.validate()
    root = Path(root)
    plans = scene_plans(cfg)
    ds = LeRobotDataset.create(
        repo_id,
        fps=1,
        features=dataset_features(cfg),
        root=root,
        robot_type=None,
        use_videos=False,
        image_writer_threads=2,
    )
    counts: dict[str, dict[str, int]] = {}
    t0 = time.perf_counter()
    try:
        for plan, frames in zip(plans, iter_scenes(cfg, plans, workers), strict=True):
            for f in frames:
                ds.add_frame({**f, "task": TASK})
            ds.save_episode()
            for key, names in (
                ("placement", PLACEMENTS),
                ("knot_state", KNOT_STATES),
                ("filler", FILLER_NAMES),
            ):
                c = counts.setdefault(key, {})
                name = names[int(frames[0][f"label.{key}"][0])]
                c[name] = c.get(name, 0) + 1
            if frames[0]["label.adjust_steps"][0] > 0:
                c = counts.setdefault("adjusted", {})
                name = PLACEMENTS[int(frames[0]["label.placement"][0])]
                c[name] = c.get(name, 0) + 1
            if progress:
                done = plan.index + 1
                el = time.perf_counter() - t0
                print(
                    f"scene {done}/{len(plans)} ({plan.variant}, {plan.split}) {el:.0f}s elapsed, "
                    f"~{el / done * (len(plans) - done):.0f}s left",
                    flush=True,
                )
    finally:
        ds.finalize()
    meta = {
        "config": cfg.to_dict(),
        "task": TASK,
        "keypoints": list(KEYPOINT_NAMES),
        "skeleton": [list(e) for e in EDGES],
        "vocabularies": {
            "variant": list(VARIANT_NAMES),
            "filler": list(FILLER_NAMES),
            "placement": list(PLACEMENTS),
            "knot_state": list(KNOT_STATES),
            "background": list(BACKGROUNDS),
            "split": list(SPLITS),
            "symmetry": list(SYMMETRIES),
        },
        "scene_counts": counts,
        "splits": split_episodes(plans),
        "generation_wall_s": round(time.perf_counter() - t0, 1),
    }
    (root / SIDECAR).write_text(json.dumps(meta, indent=1))
    return root


def read_sidecar(root: str | Path) -> dict:
    p = Path(root) / SIDECAR
    if not p.is_file():
        raise FileNotFoundError(f"{p} not found: {root} is not a PBPose dataset made by iim-make-pbpose")
    return json.loads(p.read_text())


@dataclass
class PBPoseArrays:
    """A PBPose split in memory: what evaluation and the in-process training loop read."""

    images: np.ndarray  # (N, H, W, 3) uint8
    keypoints: np.ndarray  # (N, 19, 3) float32, x y visibility
    bbox: np.ndarray  # (N, 4) float32 xywh
    labels: dict[str, np.ndarray] = field(default_factory=dict)  # label.* -> (N,) or (N, k)
    episodes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.images)

    def subset(self, idx: np.ndarray) -> PBPoseArrays:
        return PBPoseArrays(
            self.images[idx],
            self.keypoints[idx],
            self.bbox[idx],
            {k: v[idx] for k, v in self.labels.items()},
            self.episodes[idx],
        )


def load_arrays(
    root: str | Path, episodes: list[int] | None = None, repo_id: str = "local/pbpose"
) -> PBPoseArrays:
    """Every frame of the given episodes (all when None) as numpy arrays, images decoded once."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=Path(root), episodes=episodes)
    hf = ds.hf_dataset.with_format(None)  # raw columns: PIL images, lists
    images = np.stack([np.asarray(im.convert("RGB"), dtype=np.uint8) for im in hf["observation.image"]])
    kp = np.asarray(hf["observation.keypoints"], dtype=np.float32).reshape(len(images), NUM_KEYPOINTS, 3)
    bbox = np.asarray(hf["observation.bbox"], dtype=np.float32).reshape(len(images), 4)
    labels = {}
    for k in hf.column_names:
        if k.startswith("label."):
            a = np.asarray(hf[k])
            labels[k] = a.reshape(len(images), -1) if a.ndim > 1 and a.shape[1:] != (1,) else a.reshape(-1)
    labels["label.keypoints_mesh"] = labels["label.keypoints_mesh"].reshape(len(images), NUM_KEYPOINTS, 3)
    ep = np.asarray(hf["episode_index"], dtype=np.int64).reshape(-1)
    return PBPoseArrays(images, kp, bbox, labels, ep)
