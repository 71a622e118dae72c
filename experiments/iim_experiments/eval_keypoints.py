"""``iim-eval-keypoints``: train and measure the keypoint detector ``iim_keypoint`` on a PBPose dataset.

Example (train RLE and the plain L1 head with the same backbone, data, batches and steps, then measure
both on the held-out splits)::

    iim-eval-keypoints --root data/pbpose --steps 2400 --output eval_keypoints.json
    iim-eval-keypoints --root data/pbpose --policy-path outputs/train/x/checkpoints/last/pretrained_model

Protocol: train on ``--train-split`` (default ``train_no_grey``: white, red and black scenes), follow the
validation PCK on ``--val-split`` during training, then measure on every ``--test-splits`` split (default
``test_no_grey``, unseen scenes of the trained bags, and ``grey``, the bag never trained on). Reported:

- PCK@0.05: a point is correct within 0.05 of its box diagonal; over all labelled points (inside the
  image), split by visible / occluded (COCO v = 2 / 1) and by the scene's placement (standing / lying /
  in the air);
- OKS AP, AP50, AP75 (``iim_lerobot.perception.coco``): one bag per image, ranked by mean confidence;
- PCK among the most and the least confident third of the points (RLE only: the L1 head has none);
- a mean-pose baseline (the training set's mean keypoint per point, in image units);
- training wall time (and the first time the validation PCK came within 90 % of its final value) and
  the inference time for 15 views at the dataset size and at the demonstrations' 240x320.

The command lives in ``iim_experiments``, the one distribution that imports the plugins: the core library
(``iim_lerobot``) never imports a plugin. Training is the experiments' shared loop
(``iim_experiments.training.fit``: lerobot-train's ``update_policy``).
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
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

from iim_experiments.training import fit, save_policy  # noqa: E402
from iim_lerobot.perception.coco import oks_ap  # noqa: E402
from iim_lerobot.perception.pbpose import PLACEMENTS, PBPoseArrays, load_arrays, read_sidecar  # noqa: E402

PCK_ALPHA = 0.05


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"size {text!r} must be HEIGHTxWIDTH, e.g. 96x128") from e
    return h, w


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="iim-eval-keypoints", description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", required=True, help="PBPose dataset folder (iim-make-pbpose --root)")
    ap.add_argument("--repo-id", default="local/pbpose")
    ap.add_argument("--train-split", default="train_no_grey")
    ap.add_argument("--val-split", default="val_no_grey")
    ap.add_argument("--test-splits", nargs="+", default=["test_no_grey", "grey"])
    ap.add_argument(
        "--losses",
        nargs="+",
        default=["rle", "l1"],
        choices=["rle", "l1"],
        help="heads to train with identical settings",
    )
    ap.add_argument("--policy-path", default=None, help="measure this checkpoint instead of training")
    ap.add_argument(
        "--curve",
        default=None,
        help="a lerobot-train output_dir: the learning curve of its checkpoints (loss on a fixed training "
        "subset and on --val-split, held-out PCK) instead of training",
    )
    ap.add_argument("--plot", default=None, help="with --curve: draw the learning curve into this PNG")
    ap.add_argument(
        "--curve-log",
        default=None,
        help="with --curve: merge its rows into these JSON lines (the curve of runs that continue one "
        "another; steps already there are not measured again) and report and plot the whole",
    )
    ap.add_argument("--baseline-path", default=None, help="with --policy-path: an L1 checkpoint to compare")
    ap.add_argument("--steps", type=int, default=2400)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--backbone", default="resnet10")
    ap.add_argument("--input-size", type=_size, default=(128, 128), help="model input HEIGHTxWIDTH")
    ap.add_argument(
        "--whole-image", action="store_true", help="the whole image resized, not the bag's box (top-down)"
    )
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--no-augment", action="store_true")
    ap.add_argument("--eval-every", type=int, default=250, help="validation PCK every N steps")
    ap.add_argument("--val-limit", type=int, default=400, help="validation images used during training")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (above the free cores: 4x slower)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save-dir", default=None, help="save each trained detector (policy + processors) here")
    ap.add_argument("--output", default=None, help="write the report as JSON here")
    return ap


# ------------------------------------------------------------------------------------------ metrics
def pck_hits(pred_xy: np.ndarray, gt: np.ndarray, bbox: np.ndarray, alpha: float = PCK_ALPHA) -> np.ndarray:
    """(N, K) bool: prediction within alpha x box diagonal of the ground truth."""
    diag = np.hypot(bbox[:, 2], bbox[:, 3])
    d = np.linalg.norm(pred_xy - gt[..., :2], axis=-1)
    return d <= alpha * np.maximum(diag, 1.0)[:, None]


def _rate(hits: np.ndarray, mask: np.ndarray) -> float | None:
    n = int(mask.sum())
    return None if n == 0 else round(float(hits[mask].mean()), 4)


def keypoint_metrics(pred_xy: np.ndarray, conf: np.ndarray, data: PBPoseArrays, has_conf: bool) -> dict:
    """Every number of the report for one detector on one split."""
    gt, vis = data.keypoints, data.keypoints[..., 2]
    hits = pck_hits(pred_xy, gt, data.bbox)
    lab = vis > 0
    place = data.labels["label.placement"][:, None].repeat(gt.shape[1], axis=1)
    out: dict[str, Any] = {
        "images": len(data),
        "points": int(lab.sum()),
        "PCK": _rate(hits, lab),
        "PCK_visible": _rate(hits, vis == 2),
        "PCK_occluded": _rate(hits, vis == 1),
    }
    for i, name in enumerate(PLACEMENTS):
        out[f"PCK_{name}"] = _rate(hits, lab & (place == i))
    err = np.linalg.norm(pred_xy - gt[..., :2], axis=-1)
    out["mean_error_px"] = round(float(err[lab].mean()), 3) if lab.any() else None
    scores = np.where(lab, conf, np.nan)
    with np.errstate(invalid="ignore"):
        img_score = np.nanmean(scores, axis=1)
    out.update(
        {
            k: round(v, 4)
            for k, v in oks_ap(pred_xy, np.nan_to_num(img_score), gt, data.labels["label.area"]).items()
        }
    )
    if has_conf and lab.any():
        c, h = conf[lab], hits[lab]
        order = np.argsort(-c, kind="mergesort")
        third = len(order) // 3
        out["PCK_most_confident_third"] = round(float(h[order[:third]].mean()), 4)
        out["PCK_least_confident_third"] = round(float(h[order[-third:]].mean()), 4)
        out["confidence_range"] = [round(float(c.min()), 4), round(float(c.max()), 4)]
    return out


def mean_pose(train: PBPoseArrays, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """(19, 2) mean keypoint of the labelled training points, in image units (x / width, y / height);
    ``image_size`` (h, w) when ``train`` was loaded without its images."""
    h, w = image_size or train.images.shape[1:3]
    norm = train.keypoints[..., :2] / np.array([w, h], dtype=np.float32)
    lab = train.keypoints[..., 2:] > 0
    return (norm * lab).sum(0) / np.maximum(lab.sum(0), 1)


# ----------------------------------------------------------------------------------------- training
def _to_tensor(images: np.ndarray):
    import torch

    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div_(255.0)


def pbpose_batch(data: PBPoseArrays, idx: Any) -> dict[str, Any]:
    """The rows ``idx`` of a split as the batch ``iim_keypoint.forward`` reads (image, keypoints, box)."""
    import torch

    return {
        "observation.image": _to_tensor(data.images[idx]),
        "observation.keypoints": torch.from_numpy(data.keypoints[idx]),
        "observation.bbox": torch.from_numpy(data.bbox[idx]),
    }


def predict(
    policy: Any, images: np.ndarray, boxes: np.ndarray | None = None, batch: int = 64
) -> tuple[np.ndarray, np.ndarray]:
    """(N, H, W, 3) uint8 -> keypoints (N, 19, 2) px and confidences (N, 19). ``boxes`` (N, 4) x, y, w, h:
    the bag's boxes for a top-down detector (PBPose's own, as RLE is measured on given boxes)."""
    import torch

    xs, cs = [], []
    for i in range(0, len(images), batch):
        box = None if boxes is None else torch.from_numpy(boxes[i : i + batch])
        xy, conf = policy.predict_keypoints(_to_tensor(images[i : i + batch]), box)
        xs.append(xy.cpu().numpy())
        cs.append(conf.cpu().numpy())
    return np.concatenate(xs), np.concatenate(cs)


def train_detector(
    config: Any,
    train: PBPoseArrays,
    steps: int,
    batch_size: int,
    seed: int,
    val: PBPoseArrays | None = None,
    eval_every: int = 250,
    log: bool = True,
) -> tuple[Any, dict]:
    """Train ``IIMKeypointPolicy(config)`` as ``lerobot-train`` does (its optimizer / scheduler presets,
    gradient clipping, ``forward`` as the loss; ``iim_experiments.training.fit``), with batches drawn from
    ``seed``: two configs trained with the same seed see the same initial trunk weights, batches and
    augmentations. With ``val`` the validation PCK is followed every ``eval_every`` steps and at the end."""
    import torch
    from lerobot_policy_iim.keypoint.modeling_iim_keypoint import IIMKeypointPolicy

    torch.manual_seed(seed)
    policy = IIMKeypointPolicy(config)
    history: list[dict] = []

    def batch(idx: np.ndarray) -> dict[str, Any]:
        return pbpose_batch(train, idx)

    def validate(step: int, loss: float, info: dict[str, Any], train_s: float) -> None:
        if val is None or not (step % eval_every == 0 or step == steps):
            return
        xy, _ = predict(policy, val.images, val.bbox)
        policy.train()
        lab = val.keypoints[..., 2] > 0
        pck = float(pck_hits(xy, val.keypoints, val.bbox)[lab].mean())
        history.append(
            {
                "step": step,
                "train_s": round(train_s, 1),
                "loss": round(loss, 3),
                "l1_px": round(info["l1_px"], 2),
                "val_PCK": round(pck, 4),
            }
        )
        if log:
            print(
                f"  [{config.loss}] step {step}/{steps} {train_s:.0f}s loss {loss:.3f} "
                f"train L1 {info['l1_px']:.1f}px val PCK {pck:.3f}",
                flush=True,
            )

    res = fit(policy, batch, len(train), steps, batch_size, seed, on_step=validate)
    useful = None
    if history:
        final = history[-1]["val_PCK"]
        useful = next((h["train_s"] for h in history if h["val_PCK"] >= 0.9 * final), None)
    return policy, {
        "train_wall_s": res["wall_s"],
        "steps": steps,
        "batch_size": batch_size,
        "wall_s_to_90pct_of_final_val_PCK": useful,
        "history": history,
    }


def inference_ms(policy: Any, size: tuple[int, int], views: int = 15, repeats: int = 7) -> float:
    """Median milliseconds of ``predict_keypoints`` on ``views`` images of ``size`` (height, width)."""
    import torch

    x = torch.rand(views, 3, *size)
    policy.predict_keypoints(x)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        policy.predict_keypoints(x)
        times.append(time.perf_counter() - t0)
    return round(1000 * float(np.median(times)), 1)


def mean_loss(policy: Any, data: PBPoseArrays, batch: int = 64) -> float:
    """The policy's training loss (``forward``, eval mode: no augmentation) averaged over ``data``."""
    import torch

    policy.eval()
    total = 0.0
    with torch.no_grad():
        for i in range(0, len(data), batch):
            idx = slice(i, i + batch)
            loss, _ = policy.forward(pbpose_batch(data, idx))
            total += float(loss) * len(data.bbox[idx])
    return total / max(len(data), 1)


def learning_curve(
    run_dir: Path, train: PBPoseArrays, val: PBPoseArrays, skip_steps: frozenset[int] = frozenset()
) -> list[dict]:
    """One row per checkpoint of a lerobot-train run (``run_dir/checkpoints/NNNNNN``), in step order: the
    loss on ``train`` (a fixed subset of the training split) and on ``val``, and ``val``'s PCK@0.05 and
    mean error. Measured on the saved weights, so a resumed run's curve is one curve; steps count the
    whole schedule (a run warm-started from a release at step k numbers its checkpoints from k). Checkpoints
    at ``skip_steps`` (a curve log's rows) are not measured again."""
    from lerobot_policy_iim.keypoint.modeling_iim_keypoint import IIMKeypointPolicy

    ckpts = sorted(d for d in (Path(run_dir) / "checkpoints").glob("[0-9]*") if d.is_dir())
    if not ckpts:
        raise SystemExit(f"{run_dir}/checkpoints holds no NNNNNN checkpoint folders of lerobot-train")
    rows = []
    lab = val.keypoints[..., 2] > 0
    for d in ckpts:
        config = json.loads((d / "pretrained_model" / "config.json").read_text())
        start = config.get("schedule_start_step", 0)  # a warm-started run's steps go on from its release's
        if start + int(d.name) in skip_steps:
            continue
        policy = IIMKeypointPolicy.from_pretrained(d / "pretrained_model")
        xy, _ = predict(policy, val.images, val.bbox)
        err = np.linalg.norm(xy - val.keypoints[..., :2], axis=-1)
        rows.append(
            {
                "step": start + int(d.name),
                "train_loss": round(mean_loss(policy, train), 3),
                "val_loss": round(mean_loss(policy, val), 3),
                "val_PCK": round(float(pck_hits(xy, val.keypoints, val.bbox)[lab].mean()), 4),
                "val_mean_error_px": round(float(err[lab].mean()), 2),
            }
        )
        print(rows[-1], flush=True)
    return rows


def read_curve_log(path: Path) -> list[dict]:
    """The rows of a curve log (JSON lines; none where the file is not there yet)."""
    return [json.loads(line) for line in path.read_text().splitlines() if line] if path.is_file() else []


def merge_curve_log(path: Path, rows: list[dict]) -> list[dict]:
    """The learning curve over runs that continue one another (one per sitting, each warm-started from the
    last release): ``rows`` merged into the JSON lines at ``path`` (a row of the same step replaced), written
    back in step order and returned whole."""
    by_step = {r["step"]: r for r in read_curve_log(path)}
    by_step.update({r["step"]: r for r in rows})
    merged = [by_step[k] for k in sorted(by_step)]
    path.write_text("".join(json.dumps(r) + "\n" for r in merged))
    return merged


def plot_curve(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
    a.plot(steps, [r["train_loss"] for r in rows], "o-", label="training subset")
    a.plot(steps, [r["val_loss"] for r in rows], "s-", label="held out (val)")
    a.set_xlabel("step")
    a.set_ylabel("RLE loss per image")
    a.legend()
    b.plot(steps, [r["val_PCK"] for r in rows], "o-")
    b.set_xlabel("step")
    b.set_ylabel("held-out PCK@0.05")
    b.set_ylim(0, 1)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def make_config(args: argparse.Namespace, loss: str, image_size: tuple[int, int]) -> Any:
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot_policy_iim.keypoint.configuration_iim_keypoint import IIMKeypointConfig

    h, w = image_size
    return IIMKeypointConfig(
        device="cpu",
        backbone=args.backbone,
        input_size=tuple(args.input_size),
        top_down=not getattr(args, "whole_image", False),
        loss=loss,
        lr=args.lr,
        augment=not args.no_augment,
        input_features={
            "observation.image": PolicyFeature(FeatureType.VISUAL, (3, h, w)),
            "observation.keypoints": PolicyFeature(FeatureType.STATE, (19, 3)),
        },
        output_features={},
        push_to_hub=False,
    )


# -------------------------------------------------------------------------------------------- main
def _print_table(report: dict) -> None:
    rows = [
        "PCK",
        "PCK_visible",
        "PCK_occluded",
        "PCK_standing",
        "PCK_lying",
        "PCK_in_air",
        "AP",
        "AP50",
        "AP75",
        "mean_error_px",
        "PCK_most_confident_third",
        "PCK_least_confident_third",
    ]
    for split, res in report["results"].items():
        models = list(res)
        print(f"\n== {split} ({res[models[0]]['images']} images, {res[models[0]]['points']} labelled points)")
        print(f"{'metric':<28}" + "".join(f"{m:>12}" for m in models))
        for r in rows:
            vals = [res[m].get(r) for m in models]
            print(f"{r:<28}" + "".join(f"{'-' if v is None else v:>12}" for v in vals))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch

    torch.set_num_threads(args.threads)
    from lerobot_policy_iim.keypoint.modeling_iim_keypoint import IIMKeypointPolicy

    side = read_sidecar(args.root)
    splits = side["splits"]
    if args.curve is not None:
        wanted = [args.train_split, args.val_split]
    elif args.policy_path is not None:
        wanted = list(args.test_splits)
    else:
        wanted = [args.train_split, args.val_split, *args.test_splits]
    for s in wanted:
        if s not in splits:
            raise SystemExit(f"unknown split {s!r}; {args.root} has {sorted(splits)}")
        if not splits[s]:
            raise SystemExit(f"split {s!r} of {args.root} is empty: generate more scenes per variant")
    if args.curve is not None:
        rng = np.random.default_rng(args.seed)
        train = load_arrays(args.root, sorted(rng.permutation(splits[args.train_split])[:14]), args.repo_id)
        val = load_arrays(args.root, splits[args.val_split], args.repo_id)
        val = val.subset(rng.permutation(len(val))[: args.val_limit])
        logged = read_curve_log(Path(args.curve_log)) if args.curve_log else []
        rows = learning_curve(Path(args.curve), train, val, frozenset(r["step"] for r in logged))
        if args.curve_log:
            rows = merge_curve_log(Path(args.curve_log), rows)
        if args.output:
            report = {"run": str(args.curve), "dataset": str(args.root), "val_split": args.val_split}
            Path(args.output).write_text(json.dumps({**report, "curve": rows}, indent=1))
        if args.plot:
            name = Path(args.curve_log).stem if args.curve_log else Path(args.curve).name
            plot_curve(rows, Path(args.plot), f"f learning curve ({name}, held out: val)")
        return 0
    t0 = time.perf_counter()
    # measuring a checkpoint needs only the training split's labels (the mean pose), not its images
    train = load_arrays(args.root, splits[args.train_split], args.repo_id, images=args.policy_path is None)
    tests = {s: load_arrays(args.root, splits[s], args.repo_id) for s in args.test_splits}
    print(
        f"loaded {len(train)} training and {sum(map(len, tests.values()))} test images "
        f"in {time.perf_counter() - t0:.0f}s",
        flush=True,
    )
    image_size = tuple(side["config"]["image_size"])
    report: dict[str, Any] = {
        "dataset": str(args.root),
        "train_split": args.train_split,
        "train_images": len(train),
        "threads": args.threads,
        "training": {},
        "inference_ms_15_views": {},
        "results": {},
    }
    policies: dict[str, Any] = {}
    if args.policy_path is not None:
        policies["model"] = IIMKeypointPolicy.from_pretrained(args.policy_path)
        if args.baseline_path is not None:
            policies["baseline"] = IIMKeypointPolicy.from_pretrained(args.baseline_path)
    else:
        val = load_arrays(args.root, splits[args.val_split], args.repo_id)
        val = val.subset(np.random.default_rng(args.seed).permutation(len(val))[: args.val_limit])
        for loss in args.losses:
            cfg = make_config(args, loss, image_size)
            print(
                f"training {loss} ({args.backbone}, input {cfg.input_size}, {args.steps} steps x "
                f"{args.batch_size}, {args.threads} threads)",
                flush=True,
            )
            pol, info = train_detector(
                cfg, train, args.steps, args.batch_size, args.seed, val, args.eval_every
            )
            policies[loss] = pol
            report["training"][loss] = info
            if args.save_dir:
                save_policy(pol, Path(args.save_dir) / loss)
    for name, pol in policies.items():
        pol.eval()
        report["inference_ms_15_views"][name] = {
            f"{image_size[0]}x{image_size[1]}": inference_ms(pol, tuple(image_size)),
            "240x320": inference_ms(pol, (240, 320)),
        }
    mp = mean_pose(train, image_size)
    for split, data in tests.items():
        res = {}
        for name, pol in policies.items():
            xy, conf = predict(pol, data.images, data.bbox)
            res[name] = keypoint_metrics(xy, conf, data, has_conf=pol.config.loss == "rle")
        h, w = data.images.shape[1:3]
        xy = np.broadcast_to(mp * np.array([w, h]), data.keypoints[..., :2].shape)
        res["mean_pose"] = keypoint_metrics(xy, np.ones(data.keypoints.shape[:2]), data, has_conf=False)
        report["results"][split] = res
    _print_table(report)
    for name, info in report["training"].items():
        print(
            f"\n{name}: trained {info['steps']} steps in {info['train_wall_s']} s "
            f"(90% of final val PCK after {info['wall_s_to_90pct_of_final_val_PCK']} s)"
        )
    print(f"inference, 15 views ({args.threads} threads): {report['inference_ms_15_views']} ms")
    if args.output:
        Path(args.output).write_text(json.dumps(report, indent=1))
        print(f"report written to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
