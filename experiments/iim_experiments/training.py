"""The one training loop of the experiments: lerobot-train's own update step on batches drawn in memory.

Every part of Table 1 and the keypoint detector of ``iim-eval-keypoints`` train here. Each step is
``lerobot.scripts.lerobot_train.update_policy`` (``forward`` as the loss, backward through an
``accelerate.Accelerator``, gradient clipping at the config's ``grad_clip_norm``, the optimizer and
scheduler built from the config's presets), so a part trains as ``lerobot-train`` would train it. Only the
data path differs: the columns a part reads are decoded once from its ``LeRobotDataset`` into arrays, and
each batch is drawn from them with a seeded generator, so a step costs the model only (decoding the PNG
frames of a dataset at every step costs more than the small models' update).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

_ACCELERATOR: Any = None


def accelerator() -> Any:
    """The process's CPU ``Accelerator`` (made once: creating one costs about a second)."""
    global _ACCELERATOR
    if _ACCELERATOR is None:
        from accelerate import Accelerator

        _ACCELERATOR = Accelerator(cpu=True, step_scheduler_with_optimizer=False)
    return _ACCELERATOR


def columns_batch(cols: dict[str, np.ndarray], idx: np.ndarray) -> dict[str, Any]:
    """The rows ``idx`` of decoded columns as a float batch (uint8 images scaled to [0, 1])."""
    import torch

    out = {}
    for k, v in cols.items():
        t = torch.from_numpy(v[idx])
        out[k] = t.float() / 255.0 if v.dtype == np.uint8 else t.float()
    return out


def fit(
    policy: Any,
    make_batch: Callable[[np.ndarray], dict[str, Any]],
    n: int,
    steps: int,
    batch_size: int,
    seed: int,
    on_step: Callable[[int, float, dict[str, Any], float], None] | None = None,
) -> dict[str, Any]:
    """Train ``policy`` for ``steps`` of lerobot-train's ``update_policy``, each on ``make_batch(idx)`` with
    ``batch_size`` indices into ``range(n)`` drawn with replacement from ``numpy.random.default_rng(seed)``.

    ``on_step(step, loss, output_dict, train_s)`` runs after every step (1-based; ``train_s`` is the wall
    time of the updates so far, without the callback's own). The policy is left in eval mode. Returns the
    frames, steps, training wall seconds and the mean loss of the first and of the last tenth of the steps.
    """
    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    cfg = policy.config
    opt_cfg = cfg.get_optimizer_preset()
    optimizer = opt_cfg.build(policy.get_optim_params())
    sched_cfg = cfg.get_scheduler_preset()
    scheduler = sched_cfg.build(optimizer, steps) if sched_cfg is not None else None
    meters = {k: AverageMeter(k, ":.3f") for k in ("loss", "grad_norm", "lr", "update_s")}
    tracker = MetricsTracker(batch_size, max(n, 1), 1, meters)
    acc = accelerator()
    rng = np.random.default_rng(seed)
    losses: list[float] = []
    train_s = 0.0
    for step in range(1, steps + 1):
        t0 = time.perf_counter()
        batch = make_batch(rng.integers(0, n, batch_size))
        clip = opt_cfg.grad_clip_norm
        tracker, output = update_policy(tracker, policy, batch, optimizer, clip, acc, lr_scheduler=scheduler)
        tracker.step()
        train_s += time.perf_counter() - t0
        losses.append(float(tracker.loss.val))
        if on_step is not None:
            on_step(step, losses[-1], output, train_s)
    policy.eval()
    k = max(1, len(losses) // 10)
    return {
        "frames": n,
        "steps": steps,
        "wall_s": round(train_s, 1),
        "loss_first": round(float(np.mean(losses[:k])), 4) if losses else None,
        "loss_last": round(float(np.mean(losses[-k:])), 4) if losses else None,
    }


def save_policy(policy: Any, path: Path) -> None:
    """The policy and its pre- and post-processors, as lerobot-train saves a checkpoint's model."""
    from lerobot.policies.factory import make_pre_post_processors

    pre, post = make_pre_post_processors(policy.config)
    policy.save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)
