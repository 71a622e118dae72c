"""``iim-benchmark table1``: the paper's experiment (Table 1, Fig. 7) in simulation, resumable stage by stage.

Stages, each skipped when its result is already in ``--output-dir`` and covers what the run asks for
(``stages.json`` records what ran, what it covered and its wall time; a rerun with more rows trains the
parts they add, one with more demonstrations records them; delete a part's or a bag's folder to redo it):

1. ``keypoint``: generate a PBPose dataset of the trained bags and train the RLE detector f (or take
   ``--keypoint-path``).
2. ``record``: expert demonstrations of the whole task for ``white``, ``red`` and ``black`` (the paper's
   human demonstrations), through the env with ``iim_oracle``; only successful episodes are kept, as a
   person would not hand in a failed demonstration. LeRobot datasets under ``demos/<bag>``; with
   ``--knot-demos N`` also N knot episodes per bag from the in-air start under ``knot_demos/<bag>``, which
   only ``iim_primitive`` trains on (more knot frames than the whole-task demonstrations of a small run).
3. ``annotate``: ``iim-annotate-keypoints``'s ``annotate`` writes ``demos_kp/<bag>`` with
   ``observation.keypoints`` from f, so G trains on what the detector sees.
4. ``train``: G (``iim_gcn``), φ (``iim_sam``), the knot primitives (``iim_primitive``) and the VBE
   classifiers (``iim_vbe`` on the side views and on the top view) on the three bags' demonstrations,
   each with its config's optimizer and scheduler presets and ``forward`` as the loss, as lerobot-train
   runs it (the columns a part reads are decoded once, so a step costs the model only).
5. ``evaluate``: every row (DI, RP, VBE-S, VBE-T, HKT, IIM, and ``iim_oracle`` as the upper bound) on
   ``--episodes`` whole-task episodes per trained bag and ``--grey-episodes`` on ``grey`` (ASR, FSR), and
   knot-task episodes from the in-air stage for the rows whose knot differs (HKT, IIM, oracle: KSR).
   Episodes go to ``eval/<row>.jsonl`` as they finish; a rerun continues where it stopped.
6. ``report``: ``table1.md`` / ``table1.json`` in Table 1's layout beside the paper's real-robot numbers,
   ``fig7_progress.png`` (G's task progress over the grasp steps of IIM episodes, mean and spread) and
   ``iim_episode.png`` (a strip of one IIM episode).

``--quick`` sizes everything down to CI time; the default size is the paper's (100 demonstrations per bag,
60 + 20 evaluated whole-task episodes per row, 60 + 20 knot-task ones for KSR) and takes hours on one core.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

TRAINED_BAGS = ("white", "red", "black")
HELD_OUT_BAG = "grey"
ROWS = ("DI", "RP", "VBE-S", "VBE-T", "HKT", "IIM", "oracle")
ROW_BASELINE = {"DI": "di", "RP": "rp", "VBE-S": "vbe_s", "VBE-T": "vbe_t", "HKT": "hkt", "IIM": "iim"}
KNOT_ROWS = ("HKT", "IIM", "oracle")  # the other rows knot with IIM's primitives: their KSR is IIM's
EVAL_SEED = 100_000  # evaluation drops never coincide with demonstration drops
DEMO_TASK = "Knot the plastic bag (simulated IIM demonstration)"

# Table 1 of the paper (real robot): (successes, attempts) on the three trained bags and on grey.
PAPER = {
    "ASR": {"DI": ((2, 60), (1, 20)), "RP": ((8, 60), (2, 20)), "VBE-S": ((42, 60), (8, 20)),
            "VBE-T": ((39, 60), (6, 20)), "IIM": ((53, 60), (16, 20))},
    "KSR": {"HKT": ((25, 60), (8, 20)), "IIM": ((59, 60), (18, 20))},
    "FSR": {"DI": ((2, 60), (0, 20)), "RP": ((8, 60), (2, 20)), "VBE-S": ((42, 60), (6, 20)),
            "VBE-T": ((38, 60), (5, 20)), "HKT": ((23, 60), (5, 20)), "IIM": ((52, 60), (16, 20))},
}  # fmt: skip


@dataclass(frozen=True)
class Size:
    pbpose_scenes: int  # per variant
    pbpose_views: int
    keypoint_steps: int
    demos: int  # successful demonstrations per trained bag
    part_steps: int
    sam_steps: int
    batch_size: int
    episodes: int  # whole-task episodes per trained bag and row
    grey_episodes: int
    knot_episodes: int  # knot-task episodes per bag (trained and grey) for the knot rows
    # Extra expert knot episodes from the in-air start per trained bag, for iim_primitive only. The paper's
    # 100 demonstrations give 300 knot frames per action; a smaller run overfits its few (60 frames: test
    # error above the mean goal's), and a knot episode costs a fraction of a whole demonstration.
    knot_demos: int = 0
    # Percent of PBPose's dropped scenes the expert adjusts first (``PBPoseConfig.p_adjusted``). They make f
    # better at the loop's own states (see datasets/pbpose.md) and cost 1-6 expert steps each: two thirds of
    # a small set's generation time.
    pbpose_adjusted_pct: int = 50


SIZES = {
    "quick": Size(2, 3, 30, 1, 30, 3, 4, 1, 1, 1, 1, pbpose_adjusted_pct=0),
    # φ's step is the costly one (16 rotated copies of each image through the FCN, ~5 s per batch of 8 on
    # one core), so it gets fewer, smaller steps than the other parts
    "full": Size(40, 12, 2400, 100, 1500, 400, 32, 20, 20, 20, 0),
}


# ----------------------------------------------------------------------------------------- helpers
def obs_to_batch(obs: dict[str, Any]) -> dict[str, Any]:
    """One env observation -> the batch lerobot-eval gives a policy (``preprocess_observation``'s keys and
    conventions: images float (1, 3, H, W) in [0, 1], states float (1, D))."""
    import torch

    batch: dict[str, Any] = {
        "observation.state": torch.from_numpy(np.asarray(obs["agent_pos"], np.float32))[None],
        "observation.environment_state": torch.from_numpy(np.asarray(obs["environment_state"], np.float32))[
            None
        ],
    }
    for cam, img in obs["pixels"].items():
        batch[f"observation.images.{cam}"] = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0
    return batch


class Stages:
    """``stages.json``: which stages are done, what they covered and how long they took.

    A stage records what it covered (``covers``: counts such as the demonstrations per bag, or the set of
    parts trained). A rerun skips it only when that covers the rerun's own needs, so a rerun with more rows
    trains the parts they add and one with more demonstrations records them. The stages themselves skip
    the bags and parts already on disk, so a redone stage costs only what is new."""

    def __init__(self, out: Path):
        self.path = out / "stages.json"
        self.data: dict[str, Any] = json.loads(self.path.read_text()) if self.path.exists() else {}

    def done(self, name: str, covers: dict[str, Any] | None = None) -> bool:
        rec = self.data.get(name)
        if rec is None:
            return False
        have = rec.get("covers", {})
        for key, need in (covers or {}).items():
            if key not in have:
                return False
            if isinstance(need, list | tuple | set) and not set(need) <= set(have[key]):
                return False
            if isinstance(need, int | float) and have[key] < need:
                return False
        return True

    def mark(self, name: str, wall_s: float, covers: dict[str, Any] | None = None, **extra: Any) -> None:
        """Record a stage's run. When it ran before, the earlier record's entries are kept under the new
        ones and the wall times add up (the time spent in the stage over all runs)."""
        old = self.data.get(name, {})
        rec = {**old, **extra, "wall_s": round(old.get("wall_s", 0.0) + wall_s, 1)}
        if covers is not None:
            rec["covers"] = covers
        self.data[name] = rec
        self.path.write_text(json.dumps(self.data, indent=2))


def _save_policy(policy: Any, path: Path) -> None:
    from lerobot.policies.factory import make_pre_post_processors

    pre, post = make_pre_post_processors(policy.config)
    policy.save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)


# ----------------------------------------------------------------------------------------- stage 1
def stage_keypoint(out: Path, size: Size, seed: int) -> Path:
    from iim_lerobot.perception.pbpose import PBPoseConfig, load_arrays, read_sidecar, write_dataset

    from .eval_keypoints import _make_config, train_detector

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
    args = argparse.Namespace(backbone="resnet10", input_size=(96, 128), lr=2e-3, no_augment=False)
    config = _make_config(args, "rle", tuple(train.images.shape[1:3]))
    policy, _ = train_detector(config, train, size.keypoint_steps, size.batch_size, seed, log=False)
    path = out / "parts" / "keypoint"
    _save_policy(policy, path)
    return path


# ----------------------------------------------------------------------------------------- stage 2
def demo_features(env: Any) -> dict[str, dict]:
    from iim_lerobot.task.actions import ACTION_DIM, ACTION_NAMES

    space = env.observation_space
    feats: dict[str, dict] = {
        f"observation.images.{cam}": {
            "dtype": "image",
            "shape": box.shape,
            "names": ["height", "width", "channels"],
        }
        for cam, box in space["pixels"].items()
    }
    feats["observation.state"] = {"dtype": "float32", "shape": space["agent_pos"].shape, "names": None}
    feats["observation.environment_state"] = {
        "dtype": "float32",
        "shape": space["environment_state"].shape,
        "names": None,
    }
    feats["action"] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": list(ACTION_NAMES)}
    return feats


def recorded_episodes(root: Path) -> int:
    """Episodes a finished or interrupted recording at ``root`` holds (0 where none started)."""
    info = root / "meta" / "info.json"
    return int(json.loads(info.read_text())["total_episodes"]) if info.exists() else 0


def record_demos(
    root: Path, bag: str, n: int, seed: int, max_attempts: int | None = None, task: str = "full"
) -> dict:
    """``n`` successful expert demonstrations of ``task`` (``full``: the whole task; ``knot``: the knot from
    the in-air start) on ``bag`` into a LeRobot dataset."""
    import gymnasium as gym
    from iim_lerobot.expert import expert_action_from_state
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    env = gym.make({"full": "iim/PlasticBag-v0", "knot": "iim/PlasticBagKnot-v0"}[task], bag=bag)
    feats = demo_features(env.unwrapped)
    name = f"local/iim_demos_{bag}" if task == "full" else f"local/iim_knot_demos_{bag}"
    ds = LeRobotDataset.create(name, fps=1, root=root, features=feats, use_videos=False)
    kept, tried = 0, 0
    max_attempts = max_attempts or 3 * n
    try:
        with tqdm(total=n, desc=f"demos {bag}", unit="ep") as bar:
            while kept < n and tried < max_attempts:
                obs, info = env.reset(seed=seed + tried)
                tried += 1
                frames, done = [], False
                while not done:
                    a = expert_action_from_state(obs["environment_state"])
                    frame = {f"observation.images.{c}": im for c, im in obs["pixels"].items()}
                    frame["observation.state"] = np.asarray(obs["agent_pos"], np.float32)
                    frame["observation.environment_state"] = np.asarray(obs["environment_state"], np.float32)
                    frame["action"] = np.asarray(a, np.float32)
                    frames.append(frame)
                    obs, _, term, trunc, info = env.step(a)
                    done = term or trunc
                if not info["is_success"]:
                    continue
                for f in frames:
                    ds.add_frame({**f, "task": DEMO_TASK})
                ds.save_episode()
                kept += 1
                bar.update(1)
    finally:
        ds.finalize()
        env.close()
    if kept < n:
        raise RuntimeError(f"record {bag}: only {kept} of {n} demonstrations succeeded in {tried} attempts")
    return {"episodes": kept, "attempts": tried}


# ----------------------------------------------------------------------------------------- stage 4
def load_columns(
    roots: list[Path], keys: list[str], shrink: tuple[int, int] | None = None
) -> dict[str, np.ndarray]:
    """The named columns of every frame of the datasets, decoded once (images uint8 (N, 3, H, W)). With
    ``shrink`` every image is resized once to that (height, width) by VBE's own resize
    (``modeling_iim_vbe.shrink_views``), so a model that shrinks its input anyway does not resize the 15 side
    views at every training step (nor hold them at full size: 230 kB each at 240x320)."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from .modeling_iim_vbe import shrink_views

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


def _to_batch(cols: dict[str, np.ndarray], idx: np.ndarray) -> dict[str, Any]:
    import torch

    out = {}
    for k, v in cols.items():
        t = torch.from_numpy(v[idx])
        out[k] = t.float() / 255.0 if v.dtype == np.uint8 else t.float()
    return out


def train_part(policy: Any, cols: dict[str, np.ndarray], steps: int, batch_size: int, seed: int) -> dict:
    """lerobot-train's update (presets, clipping, ``forward``) on batches drawn from the decoded columns."""
    import torch

    cfg = policy.config
    opt_cfg = cfg.get_optimizer_preset()
    optimizer = opt_cfg.build(policy.get_optim_params())
    sched_cfg = cfg.get_scheduler_preset()
    scheduler = sched_cfg.build(optimizer, steps) if sched_cfg is not None else None
    rng = np.random.default_rng(seed)
    n = len(next(iter(cols.values())))
    policy.train()
    t0, losses = time.perf_counter(), []
    for _ in range(steps):
        loss, _ = policy.forward(_to_batch(cols, rng.integers(0, n, min(batch_size, n))))
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), opt_cfg.grad_clip_norm)
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        losses.append(float(loss.detach()))
    policy.eval()
    k = max(1, len(losses) // 10)
    return {
        "frames": n,
        "steps": steps,
        "wall_s": round(time.perf_counter() - t0, 1),
        "loss_first": round(float(np.mean(losses[:k])), 4),
        "loss_last": round(float(np.mean(losses[-k:])), 4),
    }


def parts_for(rows: tuple[str, ...]) -> set[str]:
    """The trained parts (folder names under ``parts/``) the rows run."""
    from .configuration_iim import BASELINE_PARTS

    need: set[str] = set()
    for row in rows:
        if row in ROW_BASELINE:
            base = ROW_BASELINE[row]
            need |= {base if p == "vbe" else p for p in BASELINE_PARTS[base]}
    return need


def stage_train(out: Path, size: Size, seed: int, rows: tuple[str, ...] = ROWS) -> dict:
    import torch

    from .configuration_iim_gcn import IIMGcnConfig
    from .configuration_iim_primitive import IIMPrimitiveConfig
    from .configuration_iim_sam import IIMSamConfig
    from .configuration_iim_vbe import IIMVbeConfig
    from .modeling_iim_gcn import IIMGcnPolicy
    from .modeling_iim_primitive import IIMPrimitivePolicy, mean_knot_goals
    from .modeling_iim_sam import IIMSamPolicy
    from .modeling_iim_vbe import IIMVbePolicy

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
        ("gcn", IIMGcnPolicy, IIMGcnConfig(), ["observation.keypoints", "action"], kind <= 2, steps),
        ("sam", IIMSamPolicy, IIMSamConfig(), [top, "action"], kind <= 1, size.sam_steps),
        ("primitive", IIMPrimitivePolicy, IIMPrimitiveConfig(), [*wrists, "action"], kind >= 3, steps),
        ("vbe_t", IIMVbePolicy, IIMVbeConfig(view="top"), [top, "action"], kind <= 2, steps),
        ("vbe_s", IIMVbePolicy, IIMVbeConfig(view="side"), [*side, "action"], kind <= 2, steps),
    ]
    need = parts_for(rows)
    for name, cls, cfg, keys, keep, n_steps in jobs:
        path = out / "parts" / name
        if name not in need or (path / "model.safetensors").exists():
            continue
        torch.manual_seed(seed)
        shrink = cfg.resolved_resize if name == "vbe_s" else None  # VBE-S shrinks its 15 views to 60x80
        cols = {k: v[keep] for k, v in load_columns(roots, keys, shrink).items()}
        knot_roots = [out / "knot_demos" / bag for bag in TRAINED_BAGS]
        if name == "primitive" and all((r / "meta" / "info.json").exists() for r in knot_roots):
            extra = load_columns(knot_roots, keys)
            cols = {k: np.concatenate([v, extra[k]]) for k, v in cols.items()}
        if name == "gcn":
            cols["observation.keypoints"] = cols["observation.keypoints"].reshape(-1, 15, 19, 3)
        if name == "primitive":
            cfg.goal_prior = mean_knot_goals(cols["action"])  # the regression starts at the mean goals
        policy = cls(cfg)
        batch = max(2, size.batch_size // 4) if name == "sam" else size.batch_size  # 16 copies per image
        report[name] = train_part(policy, cols, n_steps, batch, seed)
        _save_policy(policy, path)
        del cols
    return report


# ----------------------------------------------------------------------------------------- stage 5
def make_row_policy(row: str, out: Path) -> Any:
    if row == "oracle":
        from .configuration_iim_oracle import IIMOracleConfig
        from .modeling_iim_oracle import IIMOraclePolicy

        return IIMOraclePolicy(IIMOracleConfig())
    from .configuration_iim import IIMConfig
    from .modeling_iim import IIMPolicy

    parts = out / "parts"
    baseline = ROW_BASELINE[row]
    vbe = {"vbe_s": parts / "vbe_s", "vbe_t": parts / "vbe_t"}.get(baseline)
    cfg = IIMConfig(
        baseline=baseline,
        keypoint_path=str(parts / "keypoint"),
        gcn_path=str(parts / "gcn"),
        sam_path=str(parts / "sam"),
        primitive_path=str(parts / "primitive"),
        vbe_path=None if vbe is None else str(vbe),
    )
    return IIMPolicy(cfg)


def run_episode(env: Any, policy: Any, seed: int, record: bool = False) -> dict:
    obs, info = env.reset(seed=seed)
    policy.reset()
    ep: dict[str, Any] = {"seed": seed, "adjusted": False, "steps": [], "progress": [], "decision_ms": []}
    frames = [_snapshot(obs)] if record else []
    done = False
    while not done:
        a = policy.select_action(obs_to_batch(obs))[0].cpu().numpy()
        decision = (getattr(policy, "last_decisions", None) or [{}])[0]
        if decision.get("progress") is not None:
            ep["progress"].append([float(p) for p in decision["progress"]])
        if "ms" in decision:
            ep["decision_ms"].append({k: round(v, 1) for k, v in decision["ms"].items()})
        obs, _, term, trunc, info = env.step(a)
        done = term or trunc
        ep["steps"].append(info["primitive"] + ("!" if info.get("invalid_action") else ""))
        if "insert_and_lift" in info:
            ep["adjusted"] = bool(info["insert_and_lift"]["success"])
        if record:
            frames.append(_snapshot(obs, decision))
    ep.update(success=bool(info["is_success"]), grasps=int(info["grasps"]), health=info["health_notes"])
    if record:
        ep["frames"] = frames
    return ep


def _snapshot(obs: dict, decision: dict | None = None) -> np.ndarray:
    top = obs["pixels"]["top"]
    side = obs["pixels"]["side_00"].copy()
    top = cv2.resize(top, (side.shape[0] * top.shape[1] // top.shape[0], side.shape[0]))
    return np.concatenate([top, side], axis=1)


def stage_evaluate(out: Path, size: Size, rows: tuple[str, ...], bags: tuple[str, ...]) -> None:
    import gymnasium as gym

    (out / "eval").mkdir(parents=True, exist_ok=True)
    # Interleaved (episode index outermost), so a run stopped early still has every row on every bag.
    n_full = {bag: size.grey_episodes if bag == HELD_OUT_BAG else size.episodes for bag in bags}
    jobs = []
    for i in range(max([*n_full.values(), size.knot_episodes, 0])):
        for row in rows:
            for bag in bags:
                if i < n_full[bag]:
                    jobs.append((row, "full", bag, EVAL_SEED + i))
                if row in KNOT_ROWS and i < size.knot_episodes:
                    jobs.append((row, "knot", bag, EVAL_SEED + i))
    done = set()
    for row in rows:
        path = out / "eval" / f"{row}.jsonl"
        if path.exists():
            for line in path.read_text().splitlines():
                e = json.loads(line)
                done.add((row, e["task"], e["bag"], e["seed"]))
    todo = [j for j in jobs if j not in done]
    policies: dict[str, Any] = {}
    envs: dict[tuple[str, str], Any] = {}
    strip_path = out / "iim_episode.png"
    for row, task, bag, seed in tqdm(todo, desc="evaluate", unit="ep"):
        if row not in policies:
            policies[row] = make_row_policy(row, out)
        key = (task, bag)
        if key not in envs:
            envs[key] = gym.make("iim/PlasticBag-v0" if task == "full" else "iim/PlasticBagKnot-v0", bag=bag)
        record = row == "IIM" and task == "full" and not strip_path.exists()
        ep = run_episode(envs[key], policies[row], seed, record=record)
        if record:
            _write_strip(strip_path, ep.pop("frames"), ep["steps"])
        ep.update(row=row, task=task, bag=bag)
        with open(out / "eval" / f"{row}.jsonl", "a") as f:
            f.write(json.dumps(ep) + "\n")
    for e in envs.values():
        e.close()


def _write_strip(path: Path, frames: list[np.ndarray], steps: list[str]) -> None:
    from iim_lerobot.cli.rollout import strip

    labels = ["drop"] + [f"{k + 1}: {s}" for k, s in enumerate(steps)]
    cv2.imwrite(str(path), cv2.cvtColor(strip(frames, labels), cv2.COLOR_RGB2BGR))


# ----------------------------------------------------------------------------------------- stage 6
def _pct(k: int, n: int) -> str:
    return "-" if n == 0 else f"{100 * k / n:.1f}% ({k}/{n})"


def summarize(out: Path, rows: tuple[str, ...]) -> dict:
    table: dict[str, dict] = {}
    for row in rows:
        path = out / "eval" / f"{row}.jsonl"
        eps = [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []
        cell: dict[str, Any] = {}
        for group, bags in (("trained", TRAINED_BAGS), ("grey", (HELD_OUT_BAG,))):
            full = [e for e in eps if e["task"] == "full" and e["bag"] in bags]
            knot = [e for e in eps if e["task"] == "knot" and e["bag"] in bags]
            cell[group] = {
                "ASR": (sum(e["adjusted"] for e in full), len(full)),
                "KSR": (sum(e["success"] for e in knot), len(knot)),
                "FSR": (sum(e["success"] for e in full), len(full)),
                "grasps": float(np.mean([e["grasps"] for e in full])) if full else None,
            }
        table[row] = cell
    return table


def write_report(out: Path, rows: tuple[str, ...], stages: Stages) -> str:
    table = summarize(out, rows)
    lines = ["| metric | bags | " + " | ".join(rows) + " |", "|---|---|" + "---|" * len(rows)]
    for metric in ("ASR", "KSR", "FSR"):
        for group, label in (("trained", "red, black, white"), ("grey", "grey (unlearned)")):
            cells = [_pct(*table[r][group][metric]) for r in rows]
            lines.append(f"| {metric} (sim) | {label} | " + " | ".join(cells) + " |")
            j = 0 if group == "trained" else 1
            paper = [_pct(*PAPER[metric][r][j]) if r in PAPER[metric] else "-" for r in rows]
            lines.append(f"| {metric} (paper, real) | {label} | " + " | ".join(paper) + " |")
    text = "\n".join(lines)
    (out / "table1.md").write_text(text + "\n")
    (out / "table1.json").write_text(
        json.dumps({"sim": table, "paper": PAPER, "stages": stages.data}, indent=2)
    )
    _fig7(out)
    return text


def _fig7(out: Path) -> None:
    """G's task progress per grasp step of the IIM episodes: progress = P(p2) / 2 + P(end), 0 at an
    ordinary pick, 1 at the end."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = out / "eval" / "IIM.jsonl"
    if not path.exists():
        return
    series = []
    for line in path.read_text().splitlines():
        e = json.loads(line)
        if e["task"] == "full" and e["progress"]:
            series.append([p[1] / 2 + p[2] for p in e["progress"]])
    if not series:
        return
    n = max(len(s) for s in series)
    m = np.full((len(series), n), np.nan)
    for i, s in enumerate(series):
        m[i, : len(s)] = s
    mean, std = np.nanmean(m, axis=0), np.nanstd(m, axis=0)
    x = np.arange(1, n + 1)
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(x, mean, "o-", label=f"mean of {len(series)} episodes")
    ax.fill_between(x, mean - std, mean + std, alpha=0.25, label="± 1 std")
    ax.set_xlabel("decision step")
    ax.set_ylabel("task progress P(p2)/2 + P(end)")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "fig7_progress.png", dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="iim-benchmark table1", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--output-dir", type=Path, default=Path("outputs/table1"))
    ap.add_argument("--quick", action="store_true", help="CI size: a few demonstrations, steps and episodes")
    ap.add_argument("--keypoint-path", type=Path, default=None, help="a trained iim_keypoint: skip stage 1")
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    ap.add_argument(
        "--eval-bags",
        nargs="+",
        default=[*TRAINED_BAGS, HELD_OUT_BAG],
        choices=[*TRAINED_BAGS, HELD_OUT_BAG],
        help="bags the rows are evaluated on",
    )
    ap.add_argument("--seed", type=int, default=0)
    for f in Size.__dataclass_fields__:
        ap.add_argument(f"--{f.replace('_', '-')}", type=int, default=None, help=f"override the size's {f}")
    return ap


def _needs_recording(root: Path, n: int) -> bool:
    """Whether ``root`` still lacks its ``n`` episodes. A run stopped mid-recording leaves a dataset
    with fewer episodes (LeRobot writes ``info.json`` as it goes); its drops are redone from the first seed,
    so that the dataset is the same one an uninterrupted run records."""
    have = recorded_episodes(root)
    if have >= n:
        return False
    if root.exists():
        print(f"[resume] {root}: {have} of {n} episodes (an interrupted run), made again")
        shutil.rmtree(root)
    return True


def main(argv: list[str] | None = None) -> int:
    import torch

    args = build_parser().parse_args(argv)
    torch.set_num_threads(int(os.environ.get("IIM_THREADS", "1")))
    size = SIZES["quick" if args.quick else "full"]
    size = Size(
        **{k: (getattr(args, k) if getattr(args, k) is not None else v) for k, v in asdict(size).items()}
    )
    out = args.output_dir
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages(out)
    rows = tuple(args.rows)

    def run(name: str, fn: Any, covers: dict[str, Any] | None = None) -> None:
        if stages.done(name, covers):
            print(f"[{name}] done before ({stages.data[name]['wall_s']} s), skipped")
            return
        t0 = time.perf_counter()
        result = fn()
        stages.mark(name, time.perf_counter() - t0, covers, **(result if isinstance(result, dict) else {}))
        print(f"[{name}] {stages.data[name]['wall_s']} s")

    kp_path = out / "parts" / "keypoint"
    if args.keypoint_path is not None:
        if not stages.done("keypoint"):
            from .modeling_iim_keypoint import IIMKeypointPolicy

            _save_policy(IIMKeypointPolicy.from_pretrained(args.keypoint_path), kp_path)
            stages.mark("keypoint", 0.0, source=str(args.keypoint_path))
    run("keypoint", lambda: {"path": str(stage_keypoint(out, size, args.seed))})

    def record() -> dict:
        res = {}
        for i, bag in enumerate(TRAINED_BAGS):
            root = out / "demos" / bag
            if _needs_recording(root, size.demos):
                res[bag] = record_demos(root, bag, size.demos, seed=args.seed + 1000 * i)
            knot_root = out / "knot_demos" / bag
            if size.knot_demos and _needs_recording(knot_root, size.knot_demos):
                res[f"{bag}_knot"] = record_demos(
                    knot_root, bag, size.knot_demos, seed=args.seed + 1000 * i + 500, task="knot"
                )
        return res

    run("record", record, {"demos": size.demos, "knot_demos": size.knot_demos})

    def annotate() -> dict:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from .annotate_keypoints import annotate as annotate_dataset
        from .modeling_iim_keypoint import IIMKeypointPolicy

        detector = IIMKeypointPolicy.from_pretrained(kp_path)
        res = {}
        for bag in TRAINED_BAGS:
            dst = out / "demos_kp" / bag
            if _needs_recording(dst, recorded_episodes(out / "demos" / bag)):
                src = LeRobotDataset(f"local/iim_demos_{bag}", root=out / "demos" / bag)
                res[bag] = annotate_dataset(detector, src, f"local/iim_demos_{bag}_kp", dst, progress=False)
        return res

    run("annotate", annotate, {"demos": size.demos})
    run("train", lambda: stage_train(out, size, args.seed, rows), {"parts": sorted(parts_for(rows))})
    t0 = time.perf_counter()
    stage_evaluate(out, size, rows, tuple(args.eval_bags))
    stages.mark("evaluate", time.perf_counter() - t0)
    text = write_report(out, rows, stages)
    print(
        "\nTable 1 in simulation (rows as in the paper; 'paper, real' are the paper's real-robot numbers)\n"
    )
    print(text)
    print("\nstage wall times (s): " + ", ".join(f"{k} {v['wall_s']}" for k, v in stages.data.items()))
    print(f"written: {out / 'table1.md'}, {out / 'fig7_progress.png'}, {out / 'iim_episode.png'}")
    return 0
