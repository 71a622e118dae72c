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
    ex = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))
    try:
        yield from ex.map(_worker_scene, [(cfg.to_dict(), p) for p in plans])
    finally:
        ex.shutdown(wait=True, cancel_futures=True)  # stopped early: drop the scenes not started


SHARD_SCENES = 40  # scenes per shard: the most an interruption costs (about 10 minutes of one core)
SHARD_DONE = "shard.json"  # written into a shard once its dataset is finalized: the shard is complete


def parts_folder(root: str | Path) -> Path:
    """Where ``write_dataset`` keeps the finished shards of ``root`` while it runs: ``<root>.parts``."""
    root = Path(root)
    return root.with_name(root.name + ".parts")


def _check_same_config(parts: Path, cfg: PBPoseConfig) -> None:
    path = parts / "config.json"
    want = json.loads(json.dumps(cfg.to_dict()))  # tuples as lists, as stored
    if not path.is_file():
        path.write_text(json.dumps(want, indent=1))
        return
    have = json.loads(path.read_text())
    diff = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
    if diff:
        k = diff[0]
        raise ValueError(
            f"{parts} holds an interrupted PBPose run of another config ({k}={have.get(k)!r}, asked "
            f"{want.get(k)!r}; differing: {diff}): resume it with its own settings or remove {parts}"
        )


def _count(counts: dict[str, dict[str, int]], frames: list[dict]) -> None:
    """Scenes by the placement, knot state and filler of their last state (the one every scene shows)."""
    last = frames[-1]
    for key, names in (("placement", PLACEMENTS), ("knot_state", KNOT_STATES), ("filler", FILLER_NAMES)):
        c = counts.setdefault(key, {})
        name = names[int(last[f"label.{key}"][0])]
        c[name] = c.get(name, 0) + 1
    if last["label.adjust_steps"][0] > 0:
        c = counts.setdefault("adjusted", {})
        name = PLACEMENTS[int(last["label.placement"][0])]
        c[name] = c.get(name, 0) + 1


def _merge_counts(into: dict[str, dict[str, int]], more: dict[str, dict[str, int]]) -> None:
    for key, c in more.items():
        dst = into.setdefault(key, {})
        for name, n in c.items():
            dst[name] = dst.get(name, 0) + n


def write_dataset(
    cfg: PBPoseConfig,
    repo_id: str,
    root: str | Path,
    workers: int = 1,
    progress: bool = True,
    shard_scenes: int = SHARD_SCENES,
) -> Path:
    """Generate PBPose into a LeRobot dataset at ``root``; returns root. Resumable.

    One episode per scene, one frame per view, PNG images; ``meta/pbpose.json`` records the config, the
    label vocabularies and the split episode lists (``split_episodes``). Scenes are written in shards of
    ``shard_scenes`` (each its own LeRobot dataset under ``parts_folder(root)``), merged into ``root`` by
    LeRobot's ``aggregate_datasets`` once all are done. Run again after an interruption with the same
    config, it keeps the finished shards, redoes the unfinished one and goes on; a finished dataset (its
    sidecar written) is refused, as is an interrupted run of another config."""
    import shutil
    import time

    from lerobot.datasets.aggregate import aggregate_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cfg.validate()
    root = Path(root)
    if (root / SIDECAR).is_file():
        raise FileExistsError(f"{root} is a finished PBPose dataset: generate into a new folder")
    parts = parts_folder(root)
    if root.exists():
        if not parts.is_dir():
            raise FileExistsError(f"{root} exists and is not an interrupted PBPose run: use a new folder")
        shutil.rmtree(root)  # an interrupted merge: its shards are all there, merge them again
    parts.mkdir(parents=True, exist_ok=True)
    _check_same_config(parts, cfg)
    plans = scene_plans(cfg)
    shards = [plans[i : i + shard_scenes] for i in range(0, len(plans), shard_scenes)]
    dirs = [parts / f"shard_{k:04d}" for k in range(len(shards))]
    todo = []
    for d, shard in zip(dirs, shards, strict=True):
        if not (d / SHARD_DONE).is_file():
            if d.exists():
                shutil.rmtree(d)  # interrupted mid-shard: its dataset was never finalized
            todo.extend(shard)
    first_of = {shard[0].index: k for k, shard in enumerate(shards)}
    t0 = time.perf_counter()
    done_before = len(plans) - len(todo)
    ds, counts, t_shard = None, {}, time.perf_counter()
    try:
        for n_done, (plan, frames) in enumerate(zip(todo, iter_scenes(cfg, todo, workers), strict=True), 1):
            k = plan.index // shard_scenes
            if plan.index in first_of:
                ds = LeRobotDataset.create(
                    repo_id,
                    fps=1,
                    features=dataset_features(cfg),
                    root=dirs[k],
                    robot_type=None,
                    use_videos=False,
                    image_writer_threads=2,
                )
                counts, t_shard = {}, time.perf_counter()
            for f in frames:
                ds.add_frame({**f, "task": TASK})
            ds.save_episode()
            _count(counts, frames)
            if plan.index == shards[k][-1].index:
                ds.finalize()
                ds = None
                done = {"scenes": len(shards[k]), "counts": counts, "wall_s": time.perf_counter() - t_shard}
                (dirs[k] / SHARD_DONE).write_text(json.dumps(done))
            if progress:
                el = time.perf_counter() - t0
                print(
                    f"scene {done_before + n_done}/{len(plans)} ({plan.variant}, {plan.split}) {el:.0f}s "
                    f"elapsed, ~{el / n_done * (len(todo) - n_done):.0f}s left",
                    flush=True,
                )
    finally:
        if ds is not None:
            ds.finalize()  # an unfinished shard: closed, but without its shard.json it is redone
    infos = [json.loads((d / SHARD_DONE).read_text()) for d in dirs]
    counts = {}
    for info in infos:
        _merge_counts(counts, info["counts"])
    # One data file per shard (size limit 0): appending to a file makes LeRobot 0.4.4 concatenate pandas
    # frames, which fails on the (19, 3) keypoint columns; a shard's file is 50-150 MB anyway.
    aggregate_datasets([repo_id] * len(dirs), repo_id, roots=dirs, aggr_root=root, data_files_size_in_mb=0)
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
        # the shards' own wall times: a resumed run counts only the work, not the interruption
        "generation_wall_s": round(sum(i["wall_s"] for i in infos), 1),
        "workers": workers,
    }
    (root / SIDECAR).write_text(json.dumps(meta, indent=1))
    shutil.rmtree(parts)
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
    root: str | Path, episodes: list[int] | None = None, repo_id: str = "local/pbpose", images: bool = True
) -> PBPoseArrays:
    """Every frame of the given episodes (all when None) as numpy arrays, images decoded once. With
    ``images=False`` the images are left out (an (N, 0, 0, 3) array): the labels of a split whose images
    would not fit in memory (the paper-size ``train_no_grey`` is 6 GB decoded)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=Path(root), episodes=episodes)
    hf = ds.hf_dataset.with_format(None)  # raw columns: PIL images, lists
    if not images:
        hf = hf.remove_columns(["observation.image"])
    n = len(hf)
    if images:
        ims = np.stack([np.asarray(im.convert("RGB"), dtype=np.uint8) for im in hf["observation.image"]])
    else:
        ims = np.zeros((n, 0, 0, 3), dtype=np.uint8)
    kp = np.asarray(hf["observation.keypoints"], dtype=np.float32).reshape(n, NUM_KEYPOINTS, 3)
    bbox = np.asarray(hf["observation.bbox"], dtype=np.float32).reshape(n, 4)
    labels = {}
    for k in hf.column_names:
        if k.startswith("label."):
            a = np.asarray(hf[k])
            labels[k] = a.reshape(n, -1) if a.ndim > 1 and a.shape[1:] != (1,) else a.reshape(-1)
    labels["label.keypoints_mesh"] = labels["label.keypoints_mesh"].reshape(n, NUM_KEYPOINTS, 3)
    ep = np.asarray(hf["episode_index"], dtype=np.int64).reshape(-1)
    return PBPoseArrays(ims, kp, bbox, labels, ep)
