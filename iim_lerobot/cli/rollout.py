"""Expert rollouts shared by the commands: one episode, its metrics and its picture strip."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from iim_lerobot.task.skeleton import EDGES


@dataclass
class Episode:
    variant: str
    seed: int
    adjusted: bool = False  # insert-and-lift succeeded (ASR)
    success: bool = False  # the env's task succeeded (FSR for full, KSR for knot, ASR for adjust)
    grasps: int = 0
    steps: list[str] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    health: list[str] = field(default_factory=list)
    filler_outside: float = 0.0  # m, the farthest the filler poked out through the film (``Health``)


def draw_keypoints(img: np.ndarray, kp: np.ndarray) -> np.ndarray:
    """Skeleton over an image: visible points filled, occluded ones hollow."""
    out = img.copy()
    for i, j in EDGES:
        if kp[i, 2] > 0 or kp[j, 2] > 0:
            p, q = tuple(int(v) for v in kp[i, :2]), tuple(int(v) for v in kp[j, :2])
            cv2.line(out, p, q, (255, 200, 0), 1, cv2.LINE_AA)
    for i, (u, v, vis) in enumerate(kp):
        colour = (255, 60, 60) if i < 6 else (60, 140, 255) if i < 12 else (60, 220, 60)
        cv2.circle(out, (int(u), int(v)), 3, colour, -1 if vis > 0 else 1, cv2.LINE_AA)
    return out


def snapshot(env, side: str = "side_00") -> np.ndarray:
    """Top view (scaled to the side view's height) beside one side view with ground-truth keypoints."""
    w = env.unwrapped.world
    s = draw_keypoints(w.render(side), w.keypoints_2d(side))
    t = draw_keypoints(w.render("top"), w.keypoints_2d("top"))
    t = cv2.resize(
        t, (int(t.shape[1] * s.shape[0] / t.shape[0]), s.shape[0]), interpolation=cv2.INTER_NEAREST
    )
    return np.concatenate([t, s], axis=1)


def run_expert_episode(env, variant: str, seed: int, record: bool = False) -> Episode:
    from iim_lerobot.expert import expert_action_from_state

    ep = Episode(variant, seed)
    obs, info = env.reset(seed=seed)
    if record:
        ep.frames.append(snapshot(env))
    done = False
    while not done:
        a = expert_action_from_state(obs["environment_state"])
        obs, _, term, trunc, info = env.step(a)
        done = term or trunc
        ep.steps.append(info["primitive"])
        if "insert_and_lift" in info:
            ep.adjusted = bool(info["insert_and_lift"]["success"])
        if record:
            ep.frames.append(snapshot(env))
    ep.grasps = info["grasps"]
    ep.success = bool(info["is_success"])
    if env.unwrapped.task == "adjust":
        ep.adjusted = bool(info["is_success"])
    ep.health = info["health_notes"]
    ep.filler_outside = float(info["filler_outside_m"])
    return ep


def strip(frames: list[np.ndarray], labels: list[str]) -> np.ndarray:
    tiles = []
    for f, lab in zip(frames, labels, strict=True):
        f = f.copy()
        cv2.putText(f, lab, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(f)
    return np.concatenate(tiles, axis=0)
