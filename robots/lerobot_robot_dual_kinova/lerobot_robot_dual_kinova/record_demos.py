"""``iim-record-demos``: record expert demonstrations of the simulated dual-Kinova cell as a LeRobotDataset.

Example::

    iim-record-demos --bag white --episodes 100 --repo-id USER/iim_demos_white [--root DIR] [--push-to-hub]

Each episode drops a new bag (seed ``--seed + attempt``), then repeats: the ``dual_kinova`` sim robot observes
(the left arm visits the side views), the expert picks the macro action for the ground truth (with the
reachability fallbacks of ``lerobot_robot_dual_kinova.teleop_iim_expert``), the robot plans it through IK,
checks it against the safety limits and executes it, and one frame is added. Frame features are listed in
``datasets/iim_demos.md`` (and :func:`dataset_features`).

Episodes end where the simulated episode ends (success or failure), or where the robot refuses every
alternative of the expert's action (nothing moves; outcome ``refused``), or after ``--max-steps`` frames
(``truncated``). All are kept unless ``--success-only``; every attempt, kept or dropped, is listed with its
seed, outcome, steps, wall seconds, refusal reason and, per step, whether the expert's own action or which
reachability fallback was executed, in ``meta/iim_record_demos.json``.

Resume: when the dataset already exists under ``--root``, its finished episodes are counted and recording
continues up to ``--episodes`` (same features required). An exception, Ctrl-C included, loses only the
episode being recorded: the finished ones are on disk (``finalize`` runs on the way out). A hard kill
(SIGKILL, power loss) may leave the last data file without its footer.

Wall seconds per demonstration are printed for every episode and summarised at the end.

It lives in the robot plugin (console script of the ``lerobot_robot_dual_kinova`` distribution), since it
drives the robot: the core library never imports a plugin.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from iim_lerobot.task.actions import ACTION_DIM, ACTION_NAMES  # noqa: E402

TASK = "Knot the plastic bag: adjust it to a standing pose, insert both grippers into its handles, lift, tie"
SIDECAR = "meta/iim_record_demos.json"


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"size {text!r} must be HEIGHTxWIDTH, e.g. 120x160") from e
    if h <= 0 or w <= 0:
        raise argparse.ArgumentTypeError(f"size {text!r} must be positive")
    return h, w


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="iim-record-demos", description=__doc__.split("\n\n")[0])
    ap.add_argument("--bag", default="white", help="bag variant (white, red, black, grey)")
    ap.add_argument("--episodes", type=int, default=100, help="episodes the dataset should hold in the end")
    ap.add_argument("--repo-id", default=None, help="dataset repo id (default local/iim_demos_<bag>)")
    ap.add_argument("--root", default=None, help="dataset folder (default $HF_LEROBOT_HOME/<repo-id>)")
    ap.add_argument(
        "--push-to-hub",
        action="store_true",
        help="push to the Hub at the end (LeRobot's push_to_hub, then the card datasets/iim_demos.md)",
    )
    ap.add_argument("--private", action="store_true", help="push as a private dataset")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first attempt; attempt k uses seed + k")
    ap.add_argument("--side-views", type=int, default=15, help="number of side views (0-15)")
    ap.add_argument("--top-size", type=_size, default=(120, 160), help="top image HEIGHTxWIDTH")
    ap.add_argument("--side-size", type=_size, default=(240, 320), help="side images HEIGHTxWIDTH")
    ap.add_argument("--wrist-size", type=_size, default=(120, 160), help="wrist images HEIGHTxWIDTH")
    ap.add_argument("--no-wrist", action="store_true", help="do not record the two wrist images")
    ap.add_argument("--video", action="store_true", help="store images as videos (default: PNG images)")
    ap.add_argument("--vcodec", default="libsvtav1", help="video codec with --video (LeRobot's default)")
    ap.add_argument("--success-only", action="store_true", help="keep only episodes the task succeeded in")
    ap.add_argument(
        "--max-attempts", type=int, default=None, help="stop after this many attempts (3x episodes)"
    )
    ap.add_argument("--max-steps", type=int, default=None, help="truncate episodes after this many frames")
    ap.add_argument("--no-fallbacks", action="store_true", help="no reachability fallbacks for the expert")
    ap.add_argument("--fps", type=int, default=1, help="nominal frame rate (one frame per macro action)")
    return ap


# --------------------------------------------------------------------------------------------- features
def environment_state_names() -> list[str]:
    """Names of the ``observation.environment_state`` entries (layout of ``iim_lerobot.task.state``)."""
    from iim_lerobot.sim.state import NUM_VERTICES, STATE_DIM
    from iim_lerobot.task.skeleton import KEYPOINT_NAMES

    xyz = ("x", "y", "z")
    names = ["stage", "grasps"]
    names += [f"gripper_right_{c}" for c in xyz] + [f"gripper_left_{c}" for c in xyz]
    names += [f"filler_{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    names += ["hooked_right", "hooked_left"]
    names += [f"{k}_{c}" for k in KEYPOINT_NAMES for c in xyz]
    names += [f"vertex_{i:03d}_{c}" for i in range(NUM_VERTICES) for c in xyz]
    assert len(names) == STATE_DIM, (len(names), STATE_DIM)
    return names


def dataset_features(cameras: dict[str, tuple[int, int]], video: bool) -> dict[str, dict]:
    """LeRobot feature dict of the demonstrations (documented in ``datasets/iim_demos.md``)."""
    from lerobot_robot_dual_kinova.dual_kinova import STATE_NAMES

    kind = "video" if video else "image"
    feats: dict[str, dict] = {
        f"observation.images.{name}": {
            "dtype": kind,
            "shape": (h, w, 3),
            "names": ["height", "width", "channels"],
        }
        for name, (h, w) in cameras.items()
    }
    names = environment_state_names()
    feats["observation.state"] = {
        "dtype": "float32",
        "shape": (len(STATE_NAMES),),
        "names": list(STATE_NAMES),
    }
    feats["observation.environment_state"] = {"dtype": "float32", "shape": (len(names),), "names": names}
    feats["action"] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": list(ACTION_NAMES)}
    feats["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
    feats["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
    feats["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    return feats


def _same_features(a: dict, b: dict) -> list[str]:
    """Keys whose dtype or shape differ (or that only one side has)."""
    out = []
    for k in sorted(set(a) | set(b)):
        if k not in a or k not in b:
            out.append(k)
        elif a[k]["dtype"] != b[k]["dtype"] or tuple(a[k]["shape"]) != tuple(b[k]["shape"]):
            out.append(k)
    return out


# ---------------------------------------------------------------------------------------------- sidecar
def _load_sidecar(root: Path) -> dict:
    p = root / SIDECAR
    if p.is_file():
        return json.loads(p.read_text())
    return {"episodes": [], "dropped": [], "next_attempt": 0}


def _save_sidecar(root: Path, data: dict) -> None:
    p = root / SIDECAR
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, p)


# -------------------------------------------------------------------------------------------- recording
def record_episode(robot: Any, seed: int, cameras: list[str], fallbacks: bool, max_steps: int | None) -> dict:
    """One demonstration: {"frames": [...], "outcome": success|failure|refused|truncated, "steps", ...}."""
    from lerobot_robot_dual_kinova.dual_kinova import STATE_NAMES
    from lerobot_robot_dual_kinova.teleop_iim_expert import expert_action_for

    robot.reset_episode(seed)
    frames: list[dict] = []
    choices: list[str] = []
    outcome, reason = "failure", ""
    while True:
        obs = robot.get_observation()
        state = robot.environment_state()
        vec, choice = expert_action_for(robot, fallbacks)
        why = robot.refusal(vec)
        if why is not None:
            # Nothing moved; the frames so far were all executed. The episode ends here, unfinished.
            outcome, reason = "refused", why
            if frames:
                frames[-1]["next.done"] = np.array([True])
            break
        res = robot.send_action({k: float(vec[i]) for i, k in enumerate(ACTION_NAMES)})
        info = res["result"]
        done = bool(robot.episode_over)
        success = bool(info.get("is_success", False))
        frames.append(
            {
                **{f"observation.images.{c}": obs[c] for c in cameras},
                "observation.state": np.array([obs[k] for k in STATE_NAMES], dtype=np.float32),
                "observation.environment_state": state.astype(np.float32),
                "action": np.asarray(vec, dtype=np.float32),
                "next.reward": np.array([info.get("reward", 0.0)], dtype=np.float32),
                "next.done": np.array([done], dtype=bool),
                "next.success": np.array([success], dtype=bool),
            }
        )
        choices.append(choice)
        if done:
            outcome = "success" if success else "failure"
            break
        if max_steps is not None and len(frames) >= max_steps:
            outcome = "truncated"
            frames[-1]["next.done"] = np.array([True])
            break
    return {"frames": frames, "outcome": outcome, "reason": reason, "steps": len(frames), "choices": choices}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import HF_LEROBOT_HOME

    from lerobot_robot_dual_kinova import DualKinova, DualKinovaConfig
    from lerobot_robot_dual_kinova.config_dual_kinova import SimBackendConfig

    repo_id = args.repo_id or f"local/iim_demos_{args.bag}"
    if args.push_to_hub:
        from iim_lerobot.hub import check_push_repo_id

        check_push_repo_id(repo_id)  # before hours of recording
    root = Path(args.root) if args.root else HF_LEROBOT_HOME / repo_id
    cfg = DualKinovaConfig(
        id="iim_record_demos",
        backend=SimBackendConfig(bag=args.bag, seed=args.seed, auto_reset=False),
        side_views=args.side_views,
        top_height=args.top_size[0],
        top_width=args.top_size[1],
        side_height=args.side_size[0],
        side_width=args.side_size[1],
        wrist_height=args.wrist_size[0],
        wrist_width=args.wrist_size[1],
    )
    cams = {k: v for k, v in cfg.camera_sizes().items() if not (args.no_wrist and k.startswith("wrist"))}
    features = dataset_features(cams, args.video)
    if (root / "meta" / "info.json").is_file():
        ds = LeRobotDataset(repo_id, root=root, vcodec=args.vcodec)
        own = {k: v for k, v in ds.features.items() if k not in ("timestamp", "frame_index", "episode_index",
                                                                  "index", "task_index")}  # fmt: skip
        diff = _same_features(own, features)
        if diff:
            raise SystemExit(
                f"{root} holds a dataset with other features ({diff}); use the same flags or a new root"
            )
        print(f"resuming {root}: {ds.meta.total_episodes} finished episodes", flush=True)
    else:
        ds = LeRobotDataset.create(
            repo_id, args.fps, features, root=root, robot_type="dual_kinova", use_videos=args.video,
            image_writer_threads=2, vcodec=args.vcodec,
        )  # fmt: skip
    if ds.image_writer is None:
        ds.start_image_writer(num_processes=0, num_threads=2)
    side = _load_sidecar(root)
    # Episodes saved after the last sidecar write (a crash in between) get an entry without details.
    while len(side["episodes"]) < ds.meta.total_episodes:
        side["episodes"].append({"episode_index": len(side["episodes"]), "seed": None})
    attempt = int(side.get("next_attempt", ds.meta.total_episodes))
    max_attempts = args.max_attempts if args.max_attempts is not None else 3 * args.episodes
    robot = DualKinova(cfg)
    walls: list[float] = []
    try:
        robot.connect()
        while ds.meta.total_episodes < args.episodes and attempt < max_attempts:
            seed = args.seed + attempt
            t0 = time.perf_counter()
            ep = record_episode(robot, seed, list(cams), not args.no_fallbacks, args.max_steps)
            attempt += 1
            keep = ep["outcome"] == "success" or not args.success_only
            if keep and ep["frames"]:
                for f in ep["frames"]:
                    ds.add_frame({**f, "task": TASK})
                ds.save_episode()
            wall = time.perf_counter() - t0
            entry = {"seed": seed, "outcome": ep["outcome"], "steps": ep["steps"], "wall_s": round(wall, 2)}
            if ep["reason"]:
                entry["reason"] = ep["reason"]
            entry["choices"] = ep["choices"]  # "expert" or the reachability fallback taken, per step
            if keep and ep["frames"]:
                walls.append(wall)
                side["episodes"].append({"episode_index": ds.meta.total_episodes - 1, **entry})
                status = f"episode {ds.meta.total_episodes}/{args.episodes}"
            else:
                side["dropped"].append(entry)
                status = "dropped"
            side["next_attempt"] = attempt
            _save_sidecar(root, side)
            print(
                f"{status} seed {seed}: {ep['outcome']}, {ep['steps']} steps, {wall:.1f} s wall", flush=True
            )
    finally:
        if ds.episode_buffer is not None and ds.episode_buffer.get("size", 0) > 0:
            ds.clear_episode_buffer()  # a half-added episode (an error inside add_frame) is not kept
        ds.stop_image_writer()
        ds.finalize()
        if robot.is_connected:
            robot.disconnect()
    if walls:
        mean, lo, hi = float(np.mean(walls)), min(walls), max(walls)
        print(f"wall seconds per demonstration: mean {mean:.1f}, min {lo:.1f}, max {hi:.1f}")
    print(f"{root}: {ds.meta.total_episodes} episodes, {ds.meta.total_frames} frames", flush=True)
    if ds.meta.total_episodes < args.episodes:
        print(f"stopped after {attempt} attempts (--max-attempts {max_attempts})", file=sys.stderr)
    if args.push_to_hub:
        from iim_lerobot.hub import push_dataset

        push_dataset(ds, "iim_demos", private=args.private)  # LeRobot's push, then our card (iim_demos.md)
        print(f"pushed {repo_id} with the card of datasets/iim_demos.md", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
