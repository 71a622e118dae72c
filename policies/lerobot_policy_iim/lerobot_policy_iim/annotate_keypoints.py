"""``iim-annotate-keypoints``: run the keypoint detector over a recorded demonstration dataset and write a
new dataset with ``observation.keypoints`` (V, 19, 3) beside every original feature.

Example::

    iim-annotate-keypoints --policy-path outputs/kp/rle --src-root data/iim_demos_white \\
        --dst-root data/iim_demos_white_kp [--src-repo-id USER/iim_demos_white --dst-repo-id USER/...]

For every frame, the V side views (``observation.images.side_*``, sorted by name: 15 in the demos) go
through ``iim_keypoint`` as one batch; ``observation.keypoints[v, k]`` is (x, y, confidence) of keypoint
k in view v, in pixels of the stored side image. That is the node input (x, c) of the task-progress GCN,
so the GCN trains on what the detector sees rather than on ground truth. Episodes, tasks and every other
feature are copied unchanged (images re-encoded losslessly as PNG, or as video if the source stores video;
timestamps rewritten as frame_index / fps, since LeRobot 0.4.4's add_frame takes none, which is what the
recorders wrote); extra sidecar files in the source's ``meta/`` (e.g. ``iim_record_demos.json``) are copied
and ``meta/iim_annotate_keypoints.json`` records the detector and the timing.

The command lives in the plugin because it runs the policy; the core library never imports a plugin.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
from iim_lerobot.task.skeleton import KEYPOINT_NAMES, NUM_KEYPOINTS  # noqa: E402

KEY = "observation.keypoints"
SIDE_PREFIX = "observation.images.side_"
SIDECAR = "meta/iim_annotate_keypoints.json"
_LEROBOT_META = {"info.json", "stats.json", "tasks.parquet", "episodes", "tasks.jsonl", "episodes.jsonl"}
_DEFAULT = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="iim-annotate-keypoints", description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy-path", required=True, help="iim_keypoint checkpoint (pretrained_model folder)")
    ap.add_argument("--src-root", required=True, help="recorded dataset folder")
    ap.add_argument("--src-repo-id", default="local/iim_demos")
    ap.add_argument("--dst-root", required=True, help="new dataset folder (must not exist)")
    ap.add_argument("--dst-repo-id", default=None, help="default: <src-repo-id>_keypoints")
    ap.add_argument("--camera-prefix", default=SIDE_PREFIX, help="image features to detect on")
    ap.add_argument("--video-backend", default="pyav", help="decoder for video datasets")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quiet", action="store_true")
    return ap


def keypoint_feature(cams: list[str]) -> dict:
    return {
        "dtype": "float32",
        "shape": (len(cams), NUM_KEYPOINTS, 3),
        "names": {"views": cams, "keypoints": list(KEYPOINT_NAMES), "values": ["x", "y", "confidence"]},
    }


def _as_frame_value(value: Any, ft: dict) -> Any:
    """A dataset item's value (torch, LeRobot's CHW float images) back into what ``add_frame`` takes."""
    import torch

    if ft["dtype"] == "string":
        return str(value)
    if isinstance(value, torch.Tensor):
        value = value.cpu()
    if ft["dtype"] in ("image", "video"):
        x = value.numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
        if x.ndim == 3 and x.shape[0] == 3 and tuple(ft["shape"])[-1] == 3:
            x = x.transpose(1, 2, 0)
        if x.dtype != np.uint8:
            x = np.clip(np.round(x * 255.0), 0, 255).astype(np.uint8)
        return x
    arr = value.numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
    return arr.astype(np.dtype(ft["dtype"])).reshape(tuple(ft["shape"]))


def annotate(
    policy: Any,
    src: Any,
    dst_repo_id: str,
    dst_root: Path,
    camera_prefix: str = SIDE_PREFIX,
    progress: bool = True,
) -> dict:
    """Write the annotated copy of ``src`` (a ``LeRobotDataset``); returns timing and counts."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = {k: v for k, v in src.features.items() if k not in _DEFAULT}
    cams = sorted(
        k for k, v in feats.items() if k.startswith(camera_prefix) and v["dtype"] in ("image", "video")
    )
    if not cams:
        raise ValueError(f"no image features starting with {camera_prefix!r} in {sorted(feats)}")
    if KEY in feats:
        raise ValueError(f"the source dataset already has '{KEY}'; annotate the original recording")
    out_feats = {**feats, KEY: keypoint_feature(cams)}
    dst = LeRobotDataset.create(
        dst_repo_id,
        fps=src.fps,
        features=out_feats,
        root=dst_root,
        robot_type=src.meta.robot_type,
        use_videos=len(src.meta.video_keys) > 0,
        image_writer_threads=2,
    )
    eps = src.meta.episodes
    det_s, frames = 0.0, 0
    try:
        for ep in range(src.meta.total_episodes):
            lo, hi = int(eps["dataset_from_index"][ep]), int(eps["dataset_to_index"][ep])
            for i in range(lo, hi):
                item = src[i]
                views = torch.stack([item[c] for c in cams])  # (V, 3, H, W) float [0, 1]
                t0 = time.perf_counter()
                xy, conf = policy.predict_keypoints(views)
                det_s += time.perf_counter() - t0
                frame = {k: _as_frame_value(item[k], ft) for k, ft in feats.items()}
                frame[KEY] = torch.cat([xy, conf[..., None]], dim=-1).cpu().numpy().astype(np.float32)
                frame["task"] = item["task"]
                dst.add_frame(frame)
                frames += 1
            dst.save_episode()
            if progress:
                print(f"episode {ep + 1}/{src.meta.total_episodes}: {hi - lo} frames", flush=True)
    finally:
        dst.finalize()
    return {
        "cameras": cams,
        "frames": frames,
        "episodes": src.meta.total_episodes,
        "detector_ms_per_frame": round(1000 * det_s / max(frames, 1), 1),
    }


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import datasets
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_policy_iim.keypoint.modeling_iim_keypoint import IIMKeypointPolicy

    torch.set_num_threads(args.threads)
    datasets.disable_progress_bars()
    src_root, dst_root = Path(args.src_root), Path(args.dst_root)
    if dst_root.exists():
        raise SystemExit(f"{dst_root} exists: the annotated dataset is written to a new folder")
    policy = IIMKeypointPolicy.from_pretrained(args.policy_path)
    policy.eval()
    src = LeRobotDataset(args.src_repo_id, root=src_root, video_backend=args.video_backend)
    t0 = time.perf_counter()
    info = annotate(
        policy,
        src,
        args.dst_repo_id or f"{args.src_repo_id}_keypoints",
        dst_root,
        args.camera_prefix,
        progress=not args.quiet,
    )
    for p in (src_root / "meta").iterdir():  # the recorder's own sidecars travel with the data
        if p.name not in _LEROBOT_META and not (dst_root / "meta" / p.name).exists():
            (shutil.copytree if p.is_dir() else shutil.copy2)(p, dst_root / "meta" / p.name)
    info.update(
        policy_path=str(args.policy_path), source=str(src_root), wall_s=round(time.perf_counter() - t0, 1)
    )
    (dst_root / SIDECAR).write_text(json.dumps(info, indent=1))
    print(
        f"wrote {info['frames']} frames ({len(info['cameras'])} views each) to {dst_root}: detector "
        f"{info['detector_ms_per_frame']} ms per frame, {info['wall_s']} s in all"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
