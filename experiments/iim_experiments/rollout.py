"""The one rollout helper of the experiments: an episode of an actor (the expert or a LeRobot policy) in the
bag env, its metrics, its log record and its picture strip.

``run_episode`` steps any ``Actor`` (``ExpertActor``: the privileged expert on the environment state;
``PolicyActor``: a policy's ``select_action`` on the batch lerobot-eval would give it) through one seeded
episode; ``Episode.log`` is the per-episode record of ``iim-benchmark table1``'s ``eval/<row>.jsonl``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import cv2
import numpy as np

from iim_lerobot.task.primitives import ARMS
from iim_lerobot.task.skeleton import EDGES


@dataclass
class Episode:
    variant: str
    seed: int
    adjusted: bool = False  # insert-and-lift succeeded (ASR)
    success: bool = False  # the env's task succeeded (FSR for full, KSR for knot, ASR for adjust)
    grasps: int = 0
    steps: list[str] = field(default_factory=list)  # primitive per step, "!" after an invalid action
    frames: list[np.ndarray] = field(default_factory=list)
    health: list[str] = field(default_factory=list)
    filler_outside: float = 0.0  # m, the farthest the filler poked out through the film (``Health``)
    progress: list[list[float]] = field(default_factory=list)  # the policy's task progress per decision
    decision_ms: list[dict[str, float]] = field(default_factory=list)  # the policy's time per part
    keypoints: list[np.ndarray | None] = field(default_factory=list)  # per decision: side_00 (19, 3) or None
    stood: bool = False  # the bag was in the standing pose at some point of the adjusting stage
    failure: str = ""  # why the episode failed, "<stage>: <detail>" (``failure_reason``); "" on success
    drop_draws: int = 1  # draws of the start's drop (``BagWorld.reset``: a drop that spills is drawn again)
    picks: list[dict[str, Any]] = field(default_factory=list)  # per pick-and-place: ``pick_record``

    def log(self) -> dict[str, Any]:
        """The episode's record in ``eval/<row>.jsonl`` (without frames)."""
        return {
            "seed": self.seed,
            "adjusted": self.adjusted,
            "steps": self.steps,
            "progress": self.progress,
            "decision_ms": self.decision_ms,
            "success": self.success,
            "grasps": self.grasps,
            "health": self.health,
            "stood": self.stood,
            "failure": self.failure,
            "drop_draws": self.drop_draws,
            "picks": self.picks,
        }


class Actor(Protocol):
    def reset(self) -> None: ...

    def act(self, obs: dict[str, Any]) -> tuple[np.ndarray, dict[str, Any]]:
        """(action vector, the decision's record: ``progress``, ``ms``, ... where the actor has them)."""
        ...


class ExpertActor:
    """The privileged simulation expert (``iim_lerobot.expert``) on the observation's environment state."""

    def reset(self) -> None:
        pass

    def act(self, obs: dict[str, Any]) -> tuple[np.ndarray, dict[str, Any]]:
        from iim_lerobot.expert import expert_action_from_state

        return expert_action_from_state(obs["environment_state"]), {}


class PolicyActor:
    """A LeRobot policy, fed each observation as lerobot-eval batches it (``obs_to_batch``)."""

    def __init__(self, policy: Any):
        self.policy = policy

    def reset(self) -> None:
        self.policy.reset()

    def act(self, obs: dict[str, Any]) -> tuple[np.ndarray, dict[str, Any]]:
        a = self.policy.select_action(obs_to_batch(obs))[0].cpu().numpy()
        return a, (getattr(self.policy, "last_decisions", None) or [{}])[0]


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


def run_episode(
    env: Any,
    actor: Actor,
    seed: int,
    variant: str = "",
    snapshot: Callable[[Any, dict[str, Any]], np.ndarray] | None = None,
) -> Episode:
    """One seeded episode of ``actor`` in ``env``. With ``snapshot(env, obs)`` a frame is kept after the
    reset and after every step (``Episode.frames``)."""
    ep = Episode(variant, seed)
    obs, info = env.reset(seed=seed)
    actor.reset()
    ep.stood = bool(info["standing"]) and env.unwrapped.task != "knot"
    ep.drop_draws = int(info.get("drop_draws", 1))
    if snapshot is not None:
        ep.frames.append(snapshot(env, obs))
    done = False
    while not done:
        a, decision = actor.act(obs)
        if decision.get("progress") is not None:
            ep.progress.append([float(p) for p in decision["progress"]])
        kp = decision.get("keypoints")
        ep.keypoints.append(None if kp is None else np.asarray(kp)[0])
        if "ms" in decision:
            ep.decision_ms.append({k: round(v, 1) for k, v in decision["ms"].items()})
        obs, _, term, trunc, info = env.step(a)
        done = term or trunc
        ep.steps.append(info["primitive"] + ("!" if info.get("invalid_action") else ""))
        if info["primitive"] in ("P1", "P2") and not info.get("invalid_action"):
            ep.stood |= bool(info["standing"])
            ep.picks.append(pick_record(info))
        if "insert_and_lift" in info:
            ep.adjusted = bool(info["insert_and_lift"]["success"])
        if snapshot is not None:
            ep.frames.append(snapshot(env, obs))
    ep.grasps = int(info["grasps"])
    ep.success = bool(info["is_success"])
    if env.unwrapped.task == "adjust":
        ep.adjusted = ep.success
    ep.health = info["health_notes"]
    ep.filler_outside = float(info.get("filler_outside_m", 0.0))
    ep.failure = "" if ep.success else failure_reason(info, ep.stood)
    return ep


def pick_record(info: dict[str, Any]) -> dict[str, Any]:
    """One pick-and-place of an episode line: what each arm held (``sim.primitives.held_class``, the right
    arm's first) and what C_right's image showed of the bag when the pick was chosen
    (``cameras.top_view_coverage``): the share of the film, and how many handles wholly."""
    view = info["top_view"]
    return {
        "held": [info["held"][a] for a in ARMS if a in info["held"]],
        "film_in_view": view["film"],
        "handles_in_view": int(sum(view["handles"].values())),
    }


FAILURE_STAGES = ("invalid action", "health", "never stood", "no end", "lift", "knot 1", "knot 2")


def failure_reason(info: dict[str, Any], stood: bool) -> str:
    """Why an episode failed, from the env's info of its last step: ``"<stage>: <detail>"`` with the stage
    one of ``FAILURE_STAGES`` (the failure breakdown counts stages; the detail says what went wrong there).
    ``never stood`` and ``no end``: the grasp budget ran out with the bag never standing, or standing at
    some point but no insert-and-lift called."""
    if info.get("invalid_action"):
        return f"invalid action: {info['invalid_action']}"
    if info["unstable"] or info["filler_out"] or info["off_table"]:
        return "health: " + ("; ".join(info["health_notes"]) or "unhealthy world")
    if "insert_and_lift" in info:
        return f"lift: {info['insert_and_lift']['reason'] or 'not lifted'}"
    if "knot" in info:
        res = info["knot"]
        mm = f"{1000 * res['goal_distance']:.0f} mm"
        if info["primitive"] == "KNOT1":
            return f"knot 1: goal {mm} from the back layer of the left handle"
        if "bag_min_z" not in res:  # action 2 missed its layer; the pull never ran
            return f"knot 2: goal {mm} from the front layer of the right handle"
        return f"knot 2: the bag fell to {res['bag_min_z']:.3f} m after the pull"
    if stood:
        return f"no end: {info['grasps']} grasps used, the bag stood at some point but no lift was tried"
    return f"never stood: {info['grasps']} grasps used, last check: {info['standing_reason']}"


def run_expert_episode(env: Any, variant: str, seed: int, record: bool = False) -> Episode:
    """The expert on one seeded episode; with ``record`` the strip frames show the ground-truth keypoints."""
    return run_episode(env, ExpertActor(), seed, variant, snapshot=keypoint_snapshot if record else None)


# ------------------------------------------------------------------------------------------- pictures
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


def keypoint_snapshot(env: Any, obs: dict[str, Any] | None = None, side: str = "side_00") -> np.ndarray:
    """Top view (scaled to the side view's height) beside one side view, rendered from the world with the
    ground-truth keypoints drawn."""
    w = env.unwrapped.world
    s = draw_keypoints(w.render(side), w.keypoints_2d(side))
    t = draw_keypoints(w.render("top"), w.keypoints_2d("top"))
    t = cv2.resize(
        t, (int(t.shape[1] * s.shape[0] / t.shape[0]), s.shape[0]), interpolation=cv2.INTER_NEAREST
    )
    return np.concatenate([t, s], axis=1)


def observation_snapshot(env: Any, obs: dict[str, Any]) -> np.ndarray:
    """Top view (scaled to the side view's height) beside ``side_00``, both as the policy observed them
    (``side_00`` last: ``write_strip`` draws the policy's keypoints on its right-most part)."""
    top = obs["pixels"]["top"]
    side = obs["pixels"]["side_00"].copy()
    top = cv2.resize(top, (side.shape[0] * top.shape[1] // top.shape[0], side.shape[0]))
    return np.concatenate([top, side], axis=1)


def strip(frames: list[np.ndarray], labels: list[str], title: str = "") -> np.ndarray:
    """The frames stacked top to bottom, each with its label, under a ``title`` bar when one is given."""
    tiles = []
    for f, lab in zip(frames, labels, strict=True):
        f = f.copy()
        cv2.putText(f, lab, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(f)
    if title:
        lines = wrap_text(title, tiles[0].shape[1] - 8)
        bar = np.zeros((8 + 16 * len(lines), tiles[0].shape[1], 3), np.uint8)
        for k, line in enumerate(lines):
            org = (4, 15 + 16 * k)
            cv2.putText(bar, line, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.insert(0, bar)
    return np.concatenate(tiles, axis=0)


def wrap_text(text: str, width_px: int) -> list[str]:
    """``text`` broken at spaces into lines no wider than ``width_px`` in the strip's font."""
    lines: list[str] = []
    for word in text.split(" "):
        line = f"{lines[-1]} {word}" if lines else word
        fits = cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0] <= width_px
        if lines and fits:
            lines[-1] = line
        else:
            lines.append(word)
    return lines


def outcome(success: bool, failure: str) -> str:
    """An episode's outcome in words: knotted, or the stage it failed in (its ``failure``)."""
    return "knotted" if success else f"failed at {failure}"


def outcome_text(ep: Episode, row: str = "") -> str:
    """The episode strip's title: row, bag, seed, ``outcome`` and the grasps used."""
    what = outcome(ep.success, ep.failure)
    return f"{row + ', ' if row else ''}{ep.variant}, seed {ep.seed}: {what} ({ep.grasps} grasps)"


def write_strip(path: Any, ep: Episode, title: str = "", side_width: int | None = None) -> None:
    """``ep``'s frames as one PNG strip labelled ``drop``, ``1: <primitive>``, ... under ``title``. With
    ``side_width`` (the width of the frames' right-most side view, as ``observation_snapshot`` puts it) the
    keypoints the policy detected in that view for each decision are drawn on the frame it decided on."""
    frames = [f.copy() for f in ep.frames]
    if side_width is not None:
        for k, kp in enumerate(ep.keypoints[: len(frames)]):
            if kp is not None:
                frames[k][:, -side_width:] = draw_keypoints(frames[k][:, -side_width:], kp)
    labels = ["drop"] + [f"{k + 1}: {s}" for k, s in enumerate(ep.steps)]
    cv2.imwrite(str(path), cv2.cvtColor(strip(frames, labels, title), cv2.COLOR_RGB2BGR))
