"""``iim``: the paper's Iterative Interactive Modeling loop from the observations alone (sections 3.2-3.4).

One call of ``select_action`` is one decision of Fig. 2, per batch row:

1. Stage. Both grippers holding (``observation.state[6:8]``, the env's ``agent_pos``) means the bag hangs
   after insert-and-lift: the next action is knot action 1, then knot action 2 (the loop counts them).
   Otherwise the bag is being adjusted.
2. Knot: the row's knot-goal strategy gives the goal: ``iim_primitive`` regresses it from the right
   (action 1) or left (action 2) wrist image; HKT puts it at fixed offsets from the grippers.
3. Adjust: f (``iim_keypoint``) detects the 19 keypoints in each of the h side views; the row's progress
   strategy says ordinary pick (p1), final pick (p2) or end: G (``iim_gcn``) on their mean state, the image
   classifier ``iim_vbe`` for VBE-S / VBE-T, the end at once for DI; at ``max_grasps`` the loop ends too.
4. p1 / p2: the row's pick strategy gives the grasp points: φ (``iim_sam``) scores every (pixel, yaw) of
   the segmented top view and the selection rule picks R (and L for p2, when it is worth at least 0.8 of
   R); RP takes random pixels of the bag mask. The grasp height is the paper's SfM cylinder rule on a
   COLMAP cloud of the side views (``perception.sfm``), the place side the mask-area rule. A pick the robot
   refused (the top view unchanged at the next decision) is left out of φ's maps for the next one.
5. End: the detections are put in one labelling across views and triangulated
   (``geometry.correspondence``), each ring's TLS plane gives the insertion direction and its opening the
   aim point (``planning.insertion.end_action_from_skeleton``). An end step after which the grippers hold
   nothing lifted nothing (a robot with ``on_refusal=skip`` refused it; the env ends the episode on a miss):
   the next decision adjusts instead of sending the same end step again.

Nothing here reads ``observation.environment_state``: the privileged state is for ``iim_oracle`` only.
The strategies (``strategies.py``) and the rows that compose them (``configuration_iim.ROWS``) hold
everything in which Table 1's rows differ; this module is the loop they share.
The parts are submodules, so one ``model.safetensors`` holds every weight and ``config.parts`` every
part's config: ``save_bundle`` writes a folder that ``--policy.path`` reloads without the part checkpoints.
What each decision did and how long each part took is kept in ``last_decisions`` (the decision-time
benchmark reads it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import draccus
import numpy as np
import torch
from iim_lerobot.geometry.camera import CameraCalibration, load_calibrations
from iim_lerobot.kinematics.robot_state import AGENT_POS_DIM, ROBOT_STATE_DIM
from iim_lerobot.planning import grasp_selection as gs
from iim_lerobot.planning.insertion import end_action_from_skeleton
from iim_lerobot.task.actions import WORKSPACE_HIGH, WORKSPACE_LOW, MacroAction, Primitive, encode
from iim_lerobot.task.cameras import side_calibrations, side_view_names
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_IMAGES, OBS_STATE
from torch import Tensor, nn

from lerobot_policy_iim.checkpoint import SHIPPED_ROOT, check_checkpoint, shipped_part
from lerobot_policy_iim.config_common import producer_command
from lerobot_policy_iim.hub import IIMCardMixin
from lerobot_policy_iim.iim.configuration_iim import PART_TYPES, IIMConfig, release_folder
from lerobot_policy_iim.iim.strategies import END, need

CATEGORY_TO_PRIMITIVE = (Primitive.P1, Primitive.P2, Primitive.END)
MIN_GRASP_Z = 0.004  # the fingertips never aim below the film on the table top


def encode_part_config(cfg: PreTrainedConfig) -> dict[str, Any]:
    """A part's config as a JSON-able dict with its registered ``type`` (what ``config.parts`` stores)."""
    data = draccus.encode(cfg)
    data["type"] = cfg.type
    return data


def decode_part_config(data: dict[str, Any]) -> PreTrainedConfig:
    data = dict(data)
    kind = data.pop("type", None)
    if kind is None:
        raise ValueError(f"iim: a part config in policy.parts has no 'type' (keys {sorted(data)})")
    return draccus.decode(PreTrainedConfig.get_choice_class(kind), data)


# Mean absolute difference (images in [0, 1]) under which two top views show the same world. In simulation a
# refused action leaves the rendering identical (0); a pick that ran moves the bag in the view.
UNCHANGED_TOP_TOL = 0.01


@dataclass
class EpisodeMemory:
    """What the loop remembers of its own actions in one episode (the real robot knows this too)."""

    grasps: int = 0
    knot_actions: int = 0
    # The last decision was an end step. If the next observation holds nothing, it lifted nothing: a robot
    # with ``on_refusal=skip`` refused it, or it missed (the env ends the episode on a miss instead).
    end_sent: bool = False
    # The top view at the last decision, the grasp pixels (row, col) of the last pick, and the picks refused
    # in the world as it now is: an unchanged top view means the last action did not run.
    last_top: np.ndarray | None = None
    last_pick_px: list[tuple[int, int]] = field(default_factory=list)
    refused_px: list[tuple[int, int]] = field(default_factory=list)
    rng: np.random.Generator = field(default_factory=np.random.default_rng)


def is_repo_id(text: str) -> bool:
    """Whether ``text`` reads as a Hub repo id (``USER/NAME``) rather than a file path."""
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    if text.count("/") != 1 or text.startswith((".", "~")) or "\\" in text:
        return False
    try:
        validate_repo_id(text)
    except HFValidationError:
        return False
    return True


def load_part(name: str, path: str, want: str) -> PreTrainedPolicy:
    """The ``want`` policy of ``--policy.<name>_path``: a checkpoint folder (``pretrained_model``) or a Hub
    repo id, through ``from_pretrained``, which takes both."""
    from huggingface_hub.errors import HfHubHTTPError

    folder = Path(path).expanduser()
    cls = get_policy_class(want)
    if folder.is_dir():
        try:
            check_checkpoint(folder, want)
        except (FileNotFoundError, ValueError) as e:
            raise type(e)(f"iim: --policy.{name}_path={path!r}: {e}") from e
        return cls.from_pretrained(str(folder))
    if not is_repo_id(path):
        # a part of the layout the experiments write names the command that writes it
        hint = f"; run {producer_command(folder)} first" if "parts" in folder.parts else ""
        raise FileNotFoundError(
            f"iim: --policy.{name}_path={path!r} is no folder (and not a Hub repo id USER/NAME) of a "
            f"{want}{hint}"
        )
    try:
        return cls.from_pretrained(path)
    except (OSError, ValueError, HfHubHTTPError) as e:
        first = str(e).splitlines()[0] if str(e) else ""
        raise FileNotFoundError(
            f"iim: --policy.{name}_path={path!r} is no local folder, and the Hub repo {path!r} gave no "
            f"{want}: {type(e).__name__}: {first}"
        ) from e


class IIMPolicy(IIMCardMixin, PreTrainedPolicy):
    """The IIM loop as one LeRobot policy (see the module docstring); ``select_action`` -> (B, 19)."""

    config_class = IIMConfig
    name = "iim"

    def __init__(self, config: IIMConfig, **kwargs: Any) -> None:
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.parts = nn.ModuleDict({name: self._build_part(name) for name in config.needed_parts})
        progress, pick, knot = config.row.strategies
        self.progress_strategy = progress(config, self.parts)
        self.pick_strategy = pick(config, self.parts)
        self.knot_strategy = knot(config, self.parts)
        self._memory: list[EpisodeMemory] = []
        self._calibrations: dict[tuple[int, int], list[CameraCalibration]] = {}
        self.last_decisions: list[dict[str, Any]] = []

    # ------------------------------------------------------------------------------- parts
    def _build_part(self, name: str) -> PreTrainedPolicy:
        cfg = self.config
        want = PART_TYPES[name]
        if name in cfg.parts:
            part_cfg = decode_part_config(cfg.parts[name])
            if part_cfg.type != want:
                raise ValueError(f"iim: policy.parts[{name!r}] is a {part_cfg.type!r} config, not {want!r}")
            return get_policy_class(want)(part_cfg)  # the bundle's model.safetensors fills the weights
        path = cfg.part_path(name)
        if path is None and (released := shipped_part(release_folder(name, cfg.baseline))) is not None:
            path = str(released)  # the released part: what --policy.<part>_path defaults to
            setattr(cfg, f"{name}_path", path)
        if path is None:
            raise ValueError(
                f"iim baseline={cfg.baseline!r} needs the {want} part: set --policy.{name}_path to its "
                f"trained checkpoint (a pretrained_model folder; {SHIPPED_ROOT} releases none of it), or "
                "load a saved bundle with --policy.path"
            )
        part = load_part(name, path, want)
        if part.config.type != want:
            raise ValueError(f"iim: --policy.{name}_path={path!r} is a {part.config.type!r}, not {want!r}")
        cfg.parts[name] = encode_part_config(part.config)
        return part

    def get_optim_params(self) -> dict:
        return {}

    def reset(self) -> None:
        """A new batch of episodes: forget the grasp and knot counts."""
        self._memory = []

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict | None]:
        raise NotImplementedError(
            "iim is not trained as a whole: train its parts (iim_keypoint, iim_gcn, iim_sam, iim_primitive, "
            "iim_vbe) with lerobot-train and assemble them with --policy.<part>_path or save_bundle"
        )

    # ------------------------------------------------------------------------------- inputs
    def _side_keys(self) -> list[str]:
        return [f"{OBS_IMAGES}.{name}" for name in side_view_names(self.config.num_views)]

    _need = staticmethod(need)

    def _top_key(self) -> str:
        return self.pick_strategy.top_key

    def side_views(self, row: dict[str, Tensor]) -> Tensor:
        """(h, 3, H, W) float [0, 1] side views of one row."""
        views = [self._need(row, k, "the keypoint detector f") for k in self._side_keys()]
        shapes = {tuple(v.shape) for v in views}
        if len(shapes) != 1 or len(next(iter(shapes))) != 3 or next(iter(shapes))[0] != 3:
            raise ValueError(f"iim: the side views must share one (3, H, W) shape, got {sorted(shapes)}")
        return torch.stack([v.float() for v in views])

    def calibrations(self, size: tuple[int, int]) -> list[CameraCalibration]:
        """The side cameras, from ``calibration_file`` or the simulated rig at ``size`` (height, width)."""
        if size not in self._calibrations:
            names = side_view_names(self.config.num_views)
            if self.config.calibration_file:
                cams = load_calibrations(self.config.calibration_file, required=names)
            else:
                cams = side_calibrations(size, self.config.num_views)
            cals = [cams[n] for n in names]
            for n, c in zip(names, cals, strict=True):
                if (c.height, c.width) != tuple(size):
                    raise ValueError(
                        f"iim: camera {n!r} is calibrated for {(c.height, c.width)} (h, w), the images "
                        f"are {size}"
                    )
            self._calibrations[size] = cals
        return self._calibrations[size]

    # ------------------------------------------------------------------------------- decisions
    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """(B, ACTION_DIM) macro actions for a batch of observations (one decision per row)."""
        tensors = {k: v for k, v in batch.items() if isinstance(v, Tensor)}
        if OBS_STATE not in tensors:
            raise KeyError(
                f"iim reads '{OBS_STATE}' (gripper positions and held flags, the env's agent_pos); "
                f"the batch has keys {sorted(batch)}"
            )
        b = tensors[OBS_STATE].shape[0] if tensors[OBS_STATE].ndim == 2 else 1
        if tensors[OBS_STATE].ndim == 1:
            tensors = {k: v.unsqueeze(0) for k, v in tensors.items()}
        if len(self._memory) != b:
            self._memory = [EpisodeMemory(rng=np.random.default_rng([self.config.seed, i])) for i in range(b)]
        out, self.last_decisions = [], []
        for i in range(b):
            row = {k: v[i] for k, v in tensors.items()}
            vec, info = self.decide(row, self._memory[i])
            out.append(vec)
            self.last_decisions.append(info)
        return torch.from_numpy(np.stack(out)).to(tensors[OBS_STATE].device)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        return self.select_action(batch).unsqueeze(1)

    def decide(
        self, row: dict[str, Tensor], mem: EpisodeMemory, category: int | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """One decision for one observation row -> (action (19,), what was decided and the timings).
        ``category`` (0 p1, 1 p2, 2 end) overrides G's answer (the decision-time benchmark times picks)."""
        state = self._need(row, OBS_STATE, "the stage").detach().cpu().double().numpy()
        if state.shape != (AGENT_POS_DIM,):
            raise ValueError(
                f"iim: '{OBS_STATE}' must hold the {AGENT_POS_DIM} values of the env's agent_pos, got shape "
                f"{state.shape}; the dual_kinova joint state ({ROBOT_STATE_DIM}) is converted by the iim "
                "preprocessor's 'iim_robot_state_to_agent_pos' step (save a bundle without it again)"
            )
        self._note_refused_picks(row, mem)
        if state[6] > 0.5 and state[7] > 0.5:
            mem.end_sent = False
            return self._knot(row, state, mem)
        end_failed, mem.end_sent = mem.end_sent, False
        return self._adjust(row, mem, category, end_failed)

    def _note_refused_picks(self, row: dict[str, Tensor], mem: EpisodeMemory) -> None:
        """An action that ran moved the bag, and a refused one moved nothing: when the top view is the last
        decision's (mean absolute difference under ``UNCHANGED_TOP_TOL``), the last pick was refused and its
        grasp pixels are left out of the next one (``grasp_selection.blank_refused``)."""
        top = row.get(self._top_key())
        if top is None:
            return
        now = top.detach().float().cpu().numpy()
        last, mem.last_top = mem.last_top, now
        same = (
            last is not None
            and last.shape == now.shape
            and float(np.abs(now - last).mean()) < UNCHANGED_TOP_TOL
        )
        if not same:
            mem.refused_px = []
        else:
            mem.refused_px.extend(mem.last_pick_px)
        mem.last_pick_px = []

    def _knot(self, row: dict[str, Tensor], state: np.ndarray, mem: EpisodeMemory) -> tuple[np.ndarray, dict]:
        t0 = time.perf_counter()
        kind = Primitive.KNOT1 if mem.knot_actions == 0 else Primitive.KNOT2
        mem.knot_actions += 1
        goal, source = self.knot_strategy.goal(row, state, kind)
        goal = np.clip(goal, WORKSPACE_LOW, WORKSPACE_HIGH)
        vec = encode(MacroAction(kind, R=np.zeros(3), goal=goal))
        info = {"kind": kind.name, "goal": goal, "goal_source": source, "ms": {"knot": _ms(t0)}}
        return vec, info

    def _adjust(
        self, row: dict[str, Tensor], mem: EpisodeMemory, forced: int | None = None, end_failed: bool = False
    ) -> tuple[np.ndarray, dict]:
        cfg, progress = self.config, self.progress_strategy
        ms: dict[str, float] = {}
        info: dict[str, Any] = {"ms": ms, "grasps_before": mem.grasps}
        if self.pick_strategy.reads_top_view:  # a bad top view is an error before anything runs
            self._need(row, self._top_key(), "the grasp planner (the top-down view)")
        t0 = time.perf_counter()
        views = self.side_views(row)
        xy, conf = self.parts["keypoint"].predict_keypoints(views)
        keypoints = torch.cat([xy, conf[..., None]], dim=-1).cpu()  # (h, 19, 3)
        ms["keypoints"] = _ms(t0)

        t0 = time.perf_counter()
        category, proba = progress.category(row, keypoints)
        ms["progress"] = _ms(t0)
        if forced is not None:
            category = int(forced)
        if mem.grasps >= cfg.max_grasps:
            category = END
            info["note"] = f"{cfg.max_grasps} grasps used: end"
        elif end_failed and category == END and progress.adjusts:
            # The same observation would give the same end step again: change the bag's pose first, as a
            # person adjusts a bag the arms cannot lift as it stands.
            category = 0
            info["note"] = "the last end step lifted nothing (refused or missed): adjust first"
        info["progress"] = None if proba is None else proba.cpu().numpy()
        info["keypoints"] = keypoints.numpy()  # f's (h, 19, 3): for pictures of the loop
        info["category"] = CATEGORY_TO_PRIMITIVE[category].name

        if category == END:
            vec, end_info = self._end(views, keypoints.numpy(), ms)
            info.update(end_info)
            if vec is not None or not progress.adjusts or mem.grasps >= cfg.max_grasps:
                if vec is None:
                    vec = self._blind_end(end_info.get("points"))
                    info["note"] = f"end planned blind: {end_info['end_reason']}"
                info["kind"] = Primitive.END.name
                mem.end_sent = True
                return vec, info
            info["note"] = f"end not plannable ({end_info['end_reason']}): pick instead"
            category = 0
        vec, pick_info = self._pick(row, views, want_p2=category == 1, mem=mem, ms=ms)
        info.update(pick_info)
        mem.grasps += 1
        return vec, info

    # ------------------------------------------------------------------------------- end step
    def _end(self, views: Tensor, keypoints: np.ndarray, ms: dict) -> tuple[np.ndarray | None, dict]:
        cals = self.calibrations(tuple(views.shape[-2:]))
        return plan_end_step(keypoints, cals, self.config.insert_normal, ms, images=views)

    @staticmethod
    def _blind_end(points: np.ndarray | None) -> np.ndarray:
        """An insert-and-lift aimed past both sides of the bag's middle, for when no ring could be
        located: it is executed (a row that never adjusts, or the grasp budget spent) and the world
        decides that it fails."""
        centre = np.array([0.0, 0.0, 0.1])
        if points is not None and np.isfinite(points).all(axis=1).any():
            centre = np.nanmean(np.where(np.isfinite(points), points, np.nan), axis=0)
        r = np.clip(centre + [0.08, 0.0, 0.0], WORKSPACE_LOW, WORKSPACE_HIGH)
        lft = np.clip(centre - [0.08, 0.0, 0.0], WORKSPACE_LOW, WORKSPACE_HIGH)
        away = np.array([0.0, 1.0, 0.0])
        return encode(MacroAction(Primitive.END, R=r, L=lft, n_R=away, n_L=away))

    # ------------------------------------------------------------------------------- pick step
    def _depth_fn(self, views: Tensor, ms: dict, notes: list[str]) -> gs.DepthFn:
        cfg = self.config
        if cfg.depth_source == "fixed":
            z = float(cfg.fixed_grasp_height)
            return lambda xy: z
        from iim_lerobot.perception.sfm import grasp_depth, sparse_cloud

        t0 = time.perf_counter()
        images = [(v.permute(1, 2, 0).clamp(0, 1) * 255).round().byte().cpu().numpy() for v in views]
        cals = self.calibrations(tuple(views.shape[-2:]))
        cloud = sparse_cloud(images, cals, num_threads=cfg.sfm_threads, **sfm_settings(cfg.sfm_preset))
        ms["sfm"] = _ms(t0)

        def depth(xy: np.ndarray) -> float:
            d = grasp_depth(cloud, xy)
            if not d.ok:
                notes.append(f"no SfM depth at {np.round(xy, 3).tolist()}: {d.message}")
                return float("nan")
            if d.fallback:
                notes.append(d.message)
            return max(d.z - cfg.grasp_below_surface, MIN_GRASP_Z)

        return depth

    def _pick(
        self, row: dict[str, Tensor], views: Tensor, want_p2: bool, mem: EpisodeMemory, ms: dict
    ) -> tuple[np.ndarray, dict]:
        notes: list[str] = []
        top = self._need(row, self._top_key(), "the grasp planner (the top-down view)").unsqueeze(0)
        depth_fn = self._depth_fn(views, ms, notes)
        t0 = time.perf_counter()
        vec, plan = self.pick_strategy.pick(top, want_p2, mem, depth_fn, notes)
        choice = plan["choice"]
        mem.last_pick_px = [(p.row, p.col) for p in (choice.R, choice.L) if p is not None]
        ms["grasp"] = _ms(t0)
        return vec, {"kind": plan["choice"].kind.name, "plan": plan, "depth_notes": notes}


def plan_end_step(
    keypoints: np.ndarray,
    cals: list[CameraCalibration],
    normal: str = "tls",
    ms: dict | None = None,
    images: Any = None,
) -> tuple[np.ndarray | None, dict]:
    """The end step from f's detections (h, 19, 3: x, y, confidence per view of ``cals``): one labelling
    across the views, the triangulated skeleton, the insert-and-lift it plans (``normal``: one of
    ``planning.insertion.INSERT_NORMALS``) -> (action vector or None, {"points", "end_reason"}).
    ``images`` (h side views, as ``segment_bag`` takes them) are needed for ``sightline`` only; where a ring
    has no sight line that plan falls back to the TLS one and the reason says so."""
    from iim_lerobot.geometry.correspondence import skeleton_from_detections

    if normal == "sightline" and images is None:  # a wrong count is end_action_from_sight_lines' error
        raise ValueError(
            f"plan_end_step: insert_normal='sightline' needs the {len(cals)} side views as images, got none"
        )
    t0 = time.perf_counter()
    skel = skeleton_from_detections(keypoints[..., :2], keypoints[..., 2], cals)
    if ms is not None:
        ms["triangulation"] = _ms(t0)
    if normal == "sightline":
        from iim_lerobot.planning.sightline import end_action_from_sight_lines

        act, reason = end_action_from_sight_lines(skel.points, images, cals)
        if act is None:
            act, why = end_action_from_skeleton(skel.points, normal="tls")
            reason = f"{reason}: TLS plan instead ({why})"
    else:
        act, reason = end_action_from_skeleton(skel.points, normal=normal)
    return (None if act is None else encode(act)), {"points": skel.points, "end_reason": reason}


def sfm_settings(preset: str) -> dict[str, Any]:
    """``sparse_cloud`` keyword arguments of an ``IIMConfig.sfm_preset`` (``perception.sfm``'s presets)."""
    from iim_lerobot.perception import sfm

    presets = {"fast": sfm.SFM_FAST, "exhaustive": sfm.SFM_EXHAUSTIVE}
    if preset not in presets:
        raise ValueError(f"iim sfm_preset={preset!r}; choose one of {sorted(presets)}")
    return dict(presets[preset])


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


def save_bundle(policy: IIMPolicy, path: str | Path) -> Path:
    """Write ``policy`` (config with every part's config, one model.safetensors) and its pre/post
    processors to ``path``, the folder ``lerobot-eval --policy.path`` reads."""
    from lerobot_policy_iim.iim.processor_iim import make_iim_pre_post_processors

    path = Path(path)
    policy.save_pretrained(path)
    pre, post = make_iim_pre_post_processors(policy.config)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path
