"""PBPose's vocabularies, constants and configuration, and the plan of its scenes and splits."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from iim_lerobot.sim.variants import Filler
from iim_lerobot.task.cameras import SIDE_SIZE

TASK = "Detect the 19 skeleton keypoints of the plastic bag"
SIDECAR = "meta/pbpose.json"
CAMERA = "side_00"  # the one side camera of the generator's worlds; moved to every random view

VARIANT_NAMES: tuple[str, ...] = ("white", "red", "black", "grey")
# Filled states: the paper's fillers (cloths, paperboard, bottles, tape, batteries) as the three rigid
# fillers of the variants plus a 20 g "light" one, the nearest this world has to an empty bag.
FILLERS: dict[str, Filler] = {
    "box": Filler("box", (0.07, 0.025, 0.06), 0.3),
    "bottle": Filler("bottle", (0.035, 0.07), 0.35),
    "flat_box": Filler("box", (0.08, 0.03, 0.04), 0.4),
    "light": Filler("box", (0.03, 0.02, 0.02), 0.02),
}
FILLER_NAMES: tuple[str, ...] = tuple(FILLERS)
BACKGROUNDS: tuple[str, ...] = ("wood", "plain", "checker", "blotches", "stripes")
PLACEMENTS: tuple[str, ...] = ("lying", "standing", "in_air")
KNOT_STATES: tuple[str, ...] = ("untied", "initial_stage")
SYMMETRIES: tuple[str, ...] = ("identity", "left_right", "front_back", "both")
SPLITS: tuple[str, ...] = ("train", "val", "test")
ILLUMINATION_NAMES = (
    "light_diffuse",
    "head_ambient",
    "head_diffuse",
    "light_elevation_deg",
    "light_azimuth_deg",
)
VIEW_NAMES = ("azimuth_deg", "elevation_deg", "distance_m", "fovy_deg", "roll_deg")
CAMERA_NAMES = ("fx", "fy", "cx", "cy", *(f"T_world_camera_{r}{c}" for r in range(3) for c in range(4)))

# COCO visibility, kept as is in ``observation.keypoints[:, 2]``: 2 visible, 1 in the image but hidden
# (by other film, the filler, a gripper), 0 outside the image (x, y still the true projection here).
VISIBLE, OCCLUDED, OUTSIDE = 2.0, 1.0, 0.0
DEPTH_TOLERANCE = 0.015  # m, as BagWorld.keypoints_2d: a film vertex within this of the depth map is seen
MIN_KEYPOINTS_IN_VIEW = 15  # a random view is redrawn until this many keypoints lie inside the image
RIG_VIEW_JITTER_M = 0.02  # m: a rig view's camera and aim point are off the rig's by N(0, this) per axis


@dataclass
class PBPoseConfig:
    """What to generate. The defaults are the paper's size: 4 x 360 x 30 = 43,200 images at the side
    views' resolution (``iim_lerobot.task.cameras.SIDE_SIZE``).

    Args:
        variants: bag variants, names of ``iim_lerobot.sim.variants.VARIANTS``; scenes are balanced.
        scenes_per_variant: bag states (episodes) per variant.
        views_per_scene: random camera views (frames) of each scene, spread over the states it passes
            through (``scene.state_of_view``).
        image_size: (height, width) of the rendered images.
        seed: everything (physics, factors, views, splits) follows from it and the scene index.
        p_standing: probability that a scene is set down upright (else dropped from the air).
        p_in_air: probability that a standing scene is then lifted on both grippers (knot initial stage).
        p_adjusted: probability that a dropped scene is then adjusted by the simulation expert (up to
            ``max_adjust_steps`` pick-and-place steps, fewer when it declares the end): the partly adjusted
            and adjusted standing bags the detector meets inside the IIM loop. A bag set upright is not
            one of them: p2 leaves its handles stretched apart and the body pulled long. An adjusted bag
            the expert ended on is lifted like a standing one (``p_in_air``), by the expert's end step.
        max_adjust_steps: the most expert steps of an adjusted scene (drawn uniformly from 1 to this).
        adjust_to_end: an adjusted scene runs the expert until it declares the end (at most one step fewer
            than the loop's grasp budget) instead of a drawn number of steps: its last state is then the
            one the end step triangulates its rings from, the state f must be most precise on.
        p_rig_view: share of the views taken from one of the rig's side camera poses (``task.cameras``:
            fixed positions aimed at the table's centre, jittered by ``RIG_VIEW_JITTER_M``), the rest at
            random distances and angles round the bag. The loop's side views are the rig's: a bag the
            expert moved away from their common target is seen off-centre, near and cut by the image's
            edge, which random views aimed at the bag rarely show.
        fillers: filled states to draw from (``FILLERS``).
        split_fractions: train / val / test share of the scenes of each variant.
    """

    variants: tuple[str, ...] = VARIANT_NAMES
    scenes_per_variant: int = 360
    views_per_scene: int = 30
    image_size: tuple[int, int] = SIDE_SIZE
    seed: int = 0
    p_standing: float = 0.5
    p_in_air: float = 0.3
    p_adjusted: float = 0.5
    max_adjust_steps: int = 6
    adjust_to_end: bool = False
    p_rig_view: float = 0.0
    fillers: tuple[str, ...] = FILLER_NAMES
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)

    def validate(self) -> PBPoseConfig:
        unknown = [v for v in self.variants if v not in VARIANT_NAMES]
        if unknown or not self.variants:
            raise ValueError(
                f"PBPoseConfig.variants {list(self.variants)}: must be a non-empty subset of "
                f"{list(VARIANT_NAMES)}"
            )
        bad = [f for f in self.fillers if f not in FILLERS]
        if bad or not self.fillers:
            raise ValueError(f"PBPoseConfig.fillers {list(self.fillers)}: must be a subset of {FILLER_NAMES}")
        if self.scenes_per_variant < 1 or self.views_per_scene < 1:
            raise ValueError(
                f"PBPoseConfig: scenes_per_variant={self.scenes_per_variant} and "
                f"views_per_scene={self.views_per_scene} must be >= 1"
            )
        self.image_size = tuple(int(v) for v in self.image_size)
        h, w = self.image_size
        if not (16 <= h <= 480 and 16 <= w <= 640):
            raise ValueError(f"PBPoseConfig.image_size={self.image_size} must lie within 16x16 .. 480x640")
        if self.max_adjust_steps < 1:
            raise ValueError(f"PBPoseConfig.max_adjust_steps={self.max_adjust_steps} must be >= 1")
        for name in ("p_standing", "p_in_air", "p_adjusted", "p_rig_view"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"PBPoseConfig.{name}={getattr(self, name)} must lie in [0, 1]")
        fr = self.split_fractions
        if len(fr) != 3 or min(fr) < 0 or abs(sum(fr) - 1.0) > 1e-6:
            raise ValueError(f"PBPoseConfig.split_fractions={fr} must be 3 non-negative numbers summing to 1")
        return self

    @property
    def num_scenes(self) -> int:
        return len(self.variants) * self.scenes_per_variant

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ScenePlan:
    index: int  # the episode index
    variant: str
    split: str


def scene_plans(cfg: PBPoseConfig) -> list[ScenePlan]:
    """Scene ``i`` shows variant ``variants[i % n]``. Splits are drawn per variant from ``seed`` alone
    (a seeded permutation of that variant's scenes cut at ``split_fractions``), so every split holds every
    variant in the same shares and all views of one bag state share a split (no state leaks across)."""
    cfg.validate()
    n_var = len(cfg.variants)
    split_of: dict[int, str] = {}
    for k, variant in enumerate(cfg.variants):
        idx = np.arange(k, cfg.num_scenes, n_var)
        perm = np.random.default_rng([cfg.seed, 7919, VARIANT_NAMES.index(variant)]).permutation(idx)
        n_train = int(round(cfg.split_fractions[0] * len(idx)))
        n_val = int(round(cfg.split_fractions[1] * len(idx)))
        for j, i in enumerate(perm):
            split_of[int(i)] = "train" if j < n_train else "val" if j < n_train + n_val else "test"
    return [ScenePlan(i, cfg.variants[i % n_var], split_of[i]) for i in range(cfg.num_scenes)]


def split_episodes(plans: list[ScenePlan]) -> dict[str, list[int]]:
    """Episode lists of the standard splits and of the held-out-``grey`` protocol: ``*_no_grey`` hold the
    other bags only (train on ``train_no_grey``), ``grey`` holds every grey scene (never trained on)."""
    out: dict[str, list[int]] = {s: [p.index for p in plans if p.split == s] for s in SPLITS}
    for s in SPLITS:
        out[f"{s}_no_grey"] = [p.index for p in plans if p.split == s and p.variant != "grey"]
    out["grey"] = [p.index for p in plans if p.variant == "grey"]
    return out
