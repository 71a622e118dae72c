"""The three strategies a row of Table 1 composes ``iim`` from (``configuration_iim.ROWS``):

* progress: what decides p1 / p2 / end at an adjusting decision: G (``iim_gcn`` on f's keypoints), VBE-S /
  VBE-T (``iim_vbe`` on the side views / the top view), or none (DI: the end step at once, never adjusting);
* pick: the grasp points of p1 / p2: φ (``iim_sam``'s maps and the paper's selection rule), random pixels of
  the bag mask (RP), or none (a row that never picks);
* knot goal: the goal of knot actions 1 and 2: learned (``iim_primitive`` on the wrist images) or fixed
  (HKT: fixed offsets from the grippers).

Each strategy names the trained parts it reads (``parts``), so a row's parts follow from its strategies, and
carries the rules in which rows differ as properties (``ProgressStrategy.adjusts``,
``PickStrategy.reads_top_view``). A strategy reads its part from the policy's ``nn.ModuleDict`` at each
call, so every weight stays in the policy's state dict and a part swapped or patched there is the one used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from iim_lerobot.geometry.camera import CameraCalibration
from iim_lerobot.planning import grasp_selection as gs
from iim_lerobot.planning.placement import placement_side
from iim_lerobot.task.actions import MIN_GRASP_SEPARATION, MacroAction, Primitive, encode
from iim_lerobot.task.cameras import top_view_calibration
from lerobot.utils.constants import OBS_IMAGES
from torch import Tensor, nn

if TYPE_CHECKING:  # annotations only: the config imports this module at plugin import
    from lerobot.policies.pretrained import PreTrainedPolicy

    from lerobot_policy_iim.iim.configuration_iim import IIMConfig
    from lerobot_policy_iim.iim.modeling_iim import EpisodeMemory

END = 2  # G's category of the end step (0 p1, 1 p2)
DEFAULT_TOP_KEY = f"{OBS_IMAGES}.top"


def need(row: dict[str, Tensor], key: str, why: str) -> Tensor:
    """``row[key]``; a missing key or non-finite values are an error that names it (``why``: who reads it)."""
    if key not in row:
        raise KeyError(f"iim: {why} needs '{key}'; the batch has keys {sorted(row)}")
    value = row[key]
    if not torch.isfinite(value.float()).all():
        raise ValueError(f"iim: '{key}' contains NaN or infinite values")
    return value


class Strategy:
    """A strategy of the loop: the trained parts it reads (``PART_TYPES`` names), looked up at each call."""

    parts: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: IIMConfig, modules: nn.ModuleDict) -> None:
        self.config = config
        self._part_modules = modules

    def part(self, name: str) -> PreTrainedPolicy:
        return self._part_modules[name]


# ----------------------------------------------------------------------------------------------- progress
class ProgressStrategy(Strategy):
    """What an adjusting decision does next: 0 p1, 1 p2, 2 end, with the class probabilities (or None).

    ``adjusts``: whether the row ever adjusts the bag. One that does follows an end step that lifted nothing
    with a pick (the same observation would give the same end step again) and picks where the end step is
    not plannable; one that does not (DI) sends the end step again, blind where it is not plannable, since
    it has no pick to fall back on."""

    adjusts: ClassVar[bool] = True

    def category(self, row: dict[str, Tensor], keypoints: Tensor) -> tuple[int, Tensor | None]:
        raise NotImplementedError


class GcnProgress(ProgressStrategy):
    """G (``iim_gcn``): the category from the mean state of f's keypoints (h, 19, 3) over the side views."""

    parts = ("gcn",)

    def category(self, row: dict[str, Tensor], keypoints: Tensor) -> tuple[int, Tensor | None]:
        proba = self.part("gcn").predict_proba(keypoints.unsqueeze(0))[0]
        return int(proba.argmax()), proba


class VbeProgress(ProgressStrategy):
    """VBE (``iim_vbe``): the category from an image classifier on the views named by ``view``; the part
    must be trained on the row's views (a side-view classifier cannot be read as a top-view one)."""

    parts = ("vbe",)
    view: ClassVar[str]

    def __init__(self, config: IIMConfig, modules: nn.ModuleDict) -> None:
        super().__init__(config, modules)
        got = getattr(self.part("vbe").config, "view", None)
        if got != self.view:
            raise ValueError(
                f"iim baseline={config.baseline!r} needs an iim_vbe part with view={self.view!r}; "
                f"the one given has view={got!r}"
            )

    def category(self, row: dict[str, Tensor], keypoints: Tensor) -> tuple[int, Tensor | None]:
        proba = self.part("vbe").predict_proba({k: v.unsqueeze(0) for k, v in row.items()})[0]
        return int(proba.argmax()), proba


class SideVbeProgress(VbeProgress):
    """VBE-S: ``iim_vbe`` on the h side views."""

    view = "side"


class TopVbeProgress(VbeProgress):
    """VBE-T: ``iim_vbe`` on the top view."""

    view = "top"


class NoProgress(ProgressStrategy):
    """DI: no progress estimate; every adjusting decision is the end step, planned from the first view."""

    adjusts = False

    def category(self, row: dict[str, Tensor], keypoints: Tensor) -> tuple[int, Tensor | None]:
        return END, None


# ----------------------------------------------------------------------------------------------- pick
class PickStrategy(Strategy):
    """The grasp points of a p1 / p2 from the top view ``top`` (1, 3, H, W) and the grasp height
    ``depth_fn`` -> (action vector, plan with at least ``choice``: the chosen ``GraspChoice``).

    ``reads_top_view``: whether the row picks at all; one that does reads the top view at every adjusting
    decision, so a missing or broken one is an error before any part runs. ``top_key``: the top view's key
    (the one φ was trained on where the row has φ; it is also the view compared for refused picks)."""

    reads_top_view: ClassVar[bool] = True
    _top_camera: CameraCalibration | None = None
    _top_camera_key: tuple | None = None

    @property
    def top_key(self) -> str:
        return DEFAULT_TOP_KEY

    def top_camera(self, size: tuple[int, int]) -> CameraCalibration:
        """The top view's camera: ``IIMConfig.calibration_file``'s ``top`` (a robot's), else the simulated
        C_right; read again only when the file or the image size changes."""
        key = (self.config.calibration_file, tuple(size))
        if self._top_camera is None or self._top_camera_key != key:
            self._top_camera = top_view_calibration(*key)
            self._top_camera_key = key
        return self._top_camera

    def pick(
        self, top: Tensor, want_p2: bool, mem: EpisodeMemory, depth_fn: gs.DepthFn, notes: list[str]
    ) -> tuple[np.ndarray, dict[str, Any]]:
        raise NotImplementedError


class SamPick(PickStrategy):
    """φ (``iim_sam``): the value of every (pixel, yaw) of the segmented top view, the pixels the robot
    refused in this state blanked (``grasp_selection.blank_refused``), then the paper's selection rule
    (``IIMSamPolicy.plan_from_values``: R, and L for p2 when it is worth at least 0.8 of R)."""

    parts = ("sam",)

    @property
    def top_key(self) -> str:
        return self.part("sam").config.image_key

    def pick(
        self, top: Tensor, want_p2: bool, mem: EpisodeMemory, depth_fn: gs.DepthFn, notes: list[str]
    ) -> tuple[np.ndarray, dict[str, Any]]:
        sam = self.part("sam")
        if self.config.calibration_file:  # the robot's top camera; else the one φ was trained with
            cam = self.top_camera(tuple(top.shape[-2:]))
            if sam.calibration != cam:
                sam.use_top_calibration(cam)
        values, masks = sam.predict_heatmaps(top)
        v = values[0].numpy()
        if mem.refused_px:
            v = gs.blank_refused(v, mem.refused_px, sam.config.blank_radius_px)
            notes.append(f"{len(mem.refused_px)} grasp pixel(s) the robot refused in this state left out")
        return sam.plan_from_values(v, masks[0].numpy(), want_p2, depth_fn, self.config.p2_min_value)


class RandomPick(PickStrategy):
    """RP: R (and L for p2) uniformly among the bag-mask pixels in reach (``segment_bag``,
    ``grasp_selection.reachable_bag``), a random yaw bin each,
    from the episode's generator (``IIMConfig.seed``); L at least ``BLANK_RADIUS_PX`` from R, and p1 on R
    where the two table points are closer than the jaws can close (``MIN_GRASP_SEPARATION``)."""

    def pick(
        self, top: Tensor, want_p2: bool, mem: EpisodeMemory, depth_fn: gs.DepthFn, notes: list[str]
    ) -> tuple[np.ndarray, dict[str, Any]]:
        from iim_lerobot.perception.segmentation import segment_bag  # OpenCV: not at plugin import

        rng = mem.rng
        mask = segment_bag(top[0].cpu().numpy())
        calib = self.top_camera(tuple(mask.shape))
        rows, cols = np.nonzero(gs.reachable_bag(mask, gs.reach_mask(calib)))
        n = gs.NUM_ROTATIONS

        def pixel(j: int) -> gs.GraspPixel:
            k = int(rng.integers(n))
            return gs.GraspPixel(int(cols[j]), int(rows[j]), k, gs.bin_to_theta(k, n), 1.0)

        r = pixel(int(rng.integers(len(rows))))
        choice = gs.GraspChoice(Primitive.P1, r)
        if want_p2:
            far = np.hypot(rows - r.row, cols - r.col) > gs.BLANK_RADIUS_PX
            if far.any():
                lft = pixel(int(rng.choice(np.flatnonzero(far))))
                choice = gs.assign_arms(gs.GraspChoice(Primitive.P2, r, lft))
        height = float(self.config.fixed_grasp_height)
        r_pt, _ = gs.grasp_point(choice.R.uv, calib, depth_fn, height)
        l_pt = None if choice.L is None else gs.grasp_point(choice.L.uv, calib, depth_fn, height)[0]
        if l_pt is not None and np.linalg.norm(l_pt[:2] - r_pt[:2]) < MIN_GRASP_SEPARATION:
            choice = gs.GraspChoice(Primitive.P1, r, p2_refused=True)  # the jaws cannot close that close
            r_pt, l_pt = gs.grasp_point(r.uv, calib, depth_fn, height)[0], None
        theta_l = 0.0 if choice.L is None else choice.L.theta
        place = placement_side(mask)
        act = MacroAction(choice.kind, R=r_pt, theta_R=choice.R.theta, L=l_pt, theta_L=theta_l, place=place)
        return encode(act), {"choice": choice, "place": place, "R": r_pt, "L": l_pt}


class NoPick(PickStrategy):
    """A row that never picks (DI): its progress strategy never asks for a pick and it reads no top view;
    a forced pick is an error."""

    reads_top_view = False

    def pick(
        self, top: Tensor, want_p2: bool, mem: EpisodeMemory, depth_fn: gs.DepthFn, notes: list[str]
    ) -> tuple[np.ndarray, dict[str, Any]]:
        raise ValueError(f"iim baseline={self.config.baseline!r} never picks: it has no grasp strategy")


# ----------------------------------------------------------------------------------------------- knot goal
class KnotGoalStrategy(Strategy):
    """The goal (3,) of knot action ``kind`` (KNOT1 / KNOT2) from the observation ``row`` and the agent state
    ``state`` (8,: right and left gripper positions, held flags) -> (goal, where it came from)."""

    def goal(self, row: dict[str, Tensor], state: np.ndarray, kind: Primitive) -> tuple[np.ndarray, str]:
        raise NotImplementedError


class LearnedKnotGoal(KnotGoalStrategy):
    """``iim_primitive``: the goal regressed from the right (action 1) or left (action 2) wrist image."""

    parts = ("primitive",)

    def goal(self, row: dict[str, Tensor], state: np.ndarray, kind: Primitive) -> tuple[np.ndarray, str]:
        prim = self.part("primitive")
        key = prim.config.right_key if kind is Primitive.KNOT1 else prim.config.left_key
        image = need(row, key, f"knot action {int(kind) - 2}").unsqueeze(0)
        return prim.predict_goal(image, kind)[0].detach().cpu().double().numpy(), "iim_primitive"


class FixedKnotGoal(KnotGoalStrategy):
    """HKT: knot action 1 at the left gripper + the first three ``hkt_goal_offsets``, action 2 at the right
    gripper + the last three: action 1 closes by the left gripper's ring, action 2 by the right gripper."""

    def goal(self, row: dict[str, Tensor], state: np.ndarray, kind: Primitive) -> tuple[np.ndarray, str]:
        off = np.asarray(self.config.hkt_goal_offsets, dtype=float)
        goal = state[3:6] + off[:3] if kind is Primitive.KNOT1 else state[0:3] + off[3:]
        return goal, "fixed offsets (HKT)"


PROGRESS_STRATEGIES: dict[str, type[ProgressStrategy]] = {
    "gcn": GcnProgress,
    "vbe_side": SideVbeProgress,
    "vbe_top": TopVbeProgress,
    "none": NoProgress,
}
PICK_STRATEGIES: dict[str, type[PickStrategy]] = {"sam": SamPick, "random": RandomPick, "none": NoPick}
KNOT_GOAL_STRATEGIES: dict[str, type[KnotGoalStrategy]] = {"learned": LearnedKnotGoal, "fixed": FixedKnotGoal}
