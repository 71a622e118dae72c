"""Config of ``iim``: the paper's whole decision loop from the observations alone, and its baselines as
other strategies of the same loop (section 4, Table 1: ``ROWS``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from iim_lerobot.planning.insertion import INSERT_NORMALS
from iim_lerobot.task.actions import ACTION_DIM
from iim_lerobot.task.cameras import NUM_SIDE_VIEWS
from iim_lerobot.task.primitives import GRASP_BELOW, KNOT_GRASP_OFFSETS, MAX_GRASPS
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.utils.constants import ACTION

from lerobot_policy_iim.config_common import UntrainedPresets, identity_normalization
from lerobot_policy_iim.iim.strategies import (
    KNOT_GOAL_STRATEGIES,
    PICK_STRATEGIES,
    PROGRESS_STRATEGIES,
    KnotGoalStrategy,
    PickStrategy,
    ProgressStrategy,
)

# f: every row reads the side views' keypoints (G's input, the end step's skeleton)
LOOP_PARTS = ("keypoint",)
PART_TYPES: dict[str, str] = {
    "keypoint": "iim_keypoint",
    "gcn": "iim_gcn",
    "sam": "iim_sam",
    "primitive": "iim_primitive",
    "vbe": "iim_vbe",
}


def release_folder(part: str, baseline: str) -> str:
    """The ``checkpoints/`` folder that releases ``part`` for ``baseline``: the part's name, but for the VBE
    classifier, which VBE-S (side views) and VBE-T (top view) train as two models behind one ``vbe_path``."""
    if part == "vbe":
        if baseline not in ("vbe_s", "vbe_t"):
            raise ValueError(f"iim: baseline={baseline!r} runs no VBE classifier")
        return baseline
    return part


@dataclass(frozen=True)
class Row:
    """One row of Table 1 as the loop's three strategies (``strategies.py``): ``progress`` (what decides
    p1 / p2 / end: ``PROGRESS_STRATEGIES``), ``pick`` (the grasp points: ``PICK_STRATEGIES``) and ``knot``
    (the knot goals: ``KNOT_GOAL_STRATEGIES``). A row whose progress never adjusts never picks, and one that
    picks has a progress that asks for picks: the two are checked together."""

    progress: str
    pick: str
    knot: str

    def __post_init__(self) -> None:
        for what, value, table in (
            ("progress", self.progress, PROGRESS_STRATEGIES),
            ("pick", self.pick, PICK_STRATEGIES),
            ("knot", self.knot, KNOT_GOAL_STRATEGIES),
        ):
            if value not in table:
                raise ValueError(f"iim Row {what}={value!r}; choose one of {sorted(table)}")
        progress, pick, _ = self.strategies
        if progress.adjusts != pick.reads_top_view:
            raise ValueError(
                f"iim Row: progress={self.progress!r} {'asks' if progress.adjusts else 'never asks'} for "
                f"picks, pick={self.pick!r} {'picks' if pick.reads_top_view else 'never picks'}"
            )

    @property
    def strategies(self) -> tuple[type[ProgressStrategy], type[PickStrategy], type[KnotGoalStrategy]]:
        return (
            PROGRESS_STRATEGIES[self.progress],
            PICK_STRATEGIES[self.pick],
            KNOT_GOAL_STRATEGIES[self.knot],
        )

    @property
    def parts(self) -> tuple[str, ...]:
        """The trained parts the row runs: f, then those of its progress, pick and knot-goal strategies."""
        return LOOP_PARTS + tuple(p for s in self.strategies for p in s.parts)


# Table 1's rows by their ``--policy.baseline`` name. DI inserts from the first observation (f for the
# rings, then the knot primitives); RP replaces φ by a random pixel of the bag mask; VBE-S / VBE-T replace G
# by the image classifier ``iim_vbe`` on the side views / the top view; HKT replaces the knot primitives by
# fixed goals next to the grippers.
ROWS: dict[str, Row] = {
    "iim": Row(progress="gcn", pick="sam", knot="learned"),
    "di": Row(progress="none", pick="none", knot="learned"),
    "rp": Row(progress="gcn", pick="random", knot="learned"),
    "vbe_s": Row(progress="vbe_side", pick="sam", knot="learned"),
    "vbe_t": Row(progress="vbe_top", pick="sam", knot="learned"),
    "hkt": Row(progress="gcn", pick="sam", knot="fixed"),
}
# Which trained parts each row runs (part name -> ``PART_TYPES``), as its strategies need them.
BASELINE_PARTS: dict[str, tuple[str, ...]] = {name: row.parts for name, row in ROWS.items()}

DEPTH_SOURCES = ("sfm", "fixed")
SFM_PRESET_NAMES = ("fast", "exhaustive")  # sfm.SFM_FAST / SFM_EXHAUSTIVE, see modeling_iim.sfm_settings


@PreTrainedConfig.register_subclass("iim")
@dataclass
class IIMConfig(UntrainedPresets, PreTrainedConfig):
    """The IIM loop: f on the side views -> G -> p1 / p2 with φ, the SfM grasp depth and the placement rule,
    or the end with the triangulated skeleton's ring planes -> the two learned knot primitives.

    Build it from trained parts (``--policy.type=iim --policy.keypoint_path=... --policy.gcn_path=...``) or
    reload a saved bundle (``--policy.path=...``): a bundle holds every part's config in ``parts`` and all
    weights in one ``model.safetensors``, so it runs without the part checkpoints. Nothing is trained
    here (``forward`` raises); the parts are trained as their own policy types.

    Args:
        baseline: the row of Table 1 this instance runs: ``iim`` (the method), ``di``, ``rp``, ``vbe_s``,
            ``vbe_t`` or ``hkt`` (``ROWS``: its strategies; ``BASELINE_PARTS``: its parts).
        keypoint_path, gcn_path, sam_path, primitive_path, vbe_path: checkpoints (``pretrained_model``
            folders) of the parts the baseline needs; ignored for a part whose config is in ``parts``. None
            takes the part's release in the checkout's ``checkpoints/<part>`` (``checkpoint.shipped_part``;
            f is released), and is an error for a part with no release.
        parts: part name -> its encoded config (with ``type``); filled when the parts are loaded, saved
            with the bundle. Leave empty on the command line.
        max_grasps: the paper's limit of pick-and-place steps; at the limit the loop declares the end.
        num_views: h, the side views (``observation.images.side_00`` ...).
        depth_source: ``sfm`` (the paper: COLMAP cloud of the side views, top-10 points in a 1 cm cylinder)
            or ``fixed`` (``fixed_grasp_height``; a cheap stand-in for smoke tests, never for the benchmark).
        fixed_grasp_height: grasp height (m) of ``depth_source=fixed`` and the height used, with a note,
            when the SfM cloud has no estimate at a grasp point.
        grasp_below_surface: how far below the reconstructed film top the fingertips close (m); the same
            depth the expert grasps at (``task.primitives.GRASP_BELOW``).
        calibration_file: JSON of the robot's cameras (``geometry.camera.save_calibrations``; ``python -m
            lerobot_robot_dual_kinova.side_cameras`` writes the robot's): the side views, and ``top``, the top
            view φ and RP map pixels to table points through (a row that picks needs it). None uses the
            simulated rig (``task.cameras.side_calibrations``, ``top_calibration``) at the images' sizes.
        hkt_goal_offsets: HKT's fixed goals: knot action 1 at the left gripper + the first three, knot
            action 2 at the right gripper + the last three (m). Default: the knot's standard grasp points
            (``task.primitives.KNOT_GRASP_OFFSETS``), where the wanted layers hang on average; the expert
            grasps the layer's film nearest to them, HKT goes there blind, wherever the handle hangs.
        seed: seed of RP's random pixels.
        sfm_preset: ``fast`` (neighbour-only matching at the native image size: the decision's time budget)
            or ``exhaustive`` (every view pair, upscaled images): ``sfm.SFM_FAST`` / ``SFM_EXHAUSTIVE``.
        sfm_threads: threads of the SfM reconstruction.
        insert_normal: how the end step orients each insertion (``planning.insertion.INSERT_NORMALS``):
            ``tls`` (the paper: each ring's TLS-plane normal), ``ring_axis`` (the horizontal line through
            the two ring centres; same aim points) or ``sightline`` (along a side camera's ray through each
            ring's opening where a view sees the table through it, ``planning.sightline``; the TLS plan
            where a ring has no such line). Why the last two exist: from a learned skeleton the TLS normal
            of six noisy ring points is unreliable (README, "Table 1 in simulation").
        p2_min_value: the selection rule's threshold for φ's second grasp L (a p2 falls back to p1 below
            it); None keeps the φ part's own (``IIMSamConfig.p2_min_value``, the paper's 0.8). φ's values
            are each grasp's probability over the largest one's, so 0.8 asks for two nearly equal peaks;
            ``iim-benchmark grasps --p2-min-value`` measures how often each threshold gives p2 where the
            expert took p2 (docs/results/grasps.md).
    """

    baseline: str = "iim"
    keypoint_path: str | None = None
    gcn_path: str | None = None
    sam_path: str | None = None
    primitive_path: str | None = None
    vbe_path: str | None = None
    parts: dict[str, Any] = field(default_factory=dict)
    max_grasps: int = MAX_GRASPS
    num_views: int = NUM_SIDE_VIEWS
    depth_source: str = "sfm"
    fixed_grasp_height: float = 0.03
    grasp_below_surface: float = GRASP_BELOW
    calibration_file: str | None = None
    hkt_goal_offsets: tuple[float, ...] = KNOT_GRASP_OFFSETS
    seed: int = 0
    sfm_preset: str = "fast"
    sfm_threads: int = 1
    insert_normal: str = "tls"
    p2_min_value: float | None = None

    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=identity_normalization)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.baseline not in ROWS:
            raise ValueError(f"iim baseline={self.baseline!r}; choose one of {sorted(ROWS)}")
        if self.depth_source not in DEPTH_SOURCES:
            raise ValueError(f"iim depth_source={self.depth_source!r}; choose one of {DEPTH_SOURCES}")
        if self.sfm_preset not in SFM_PRESET_NAMES:
            raise ValueError(f"iim sfm_preset={self.sfm_preset!r}; choose one of {SFM_PRESET_NAMES}")
        if self.insert_normal not in INSERT_NORMALS:
            raise ValueError(f"iim insert_normal={self.insert_normal!r}; choose one of {INSERT_NORMALS}")
        if self.p2_min_value is not None:
            self.p2_min_value = float(self.p2_min_value)
            if not 0.0 <= self.p2_min_value < 1.0:
                raise ValueError(f"iim p2_min_value={self.p2_min_value} must lie in [0, 1) (None: φ's own)")
        self.hkt_goal_offsets = tuple(float(v) for v in self.hkt_goal_offsets)
        if len(self.hkt_goal_offsets) != 6:
            raise ValueError(f"iim hkt_goal_offsets must hold 6 numbers, got {len(self.hkt_goal_offsets)}")
        if self.max_grasps < 1 or self.num_views < 2:
            raise ValueError(
                f"iim max_grasps={self.max_grasps} must be >= 1 and num_views={self.num_views} >= 2"
            )

    @property
    def row(self) -> Row:
        """The row of Table 1 this config runs (``ROWS[baseline]``)."""
        return ROWS[self.baseline]

    @property
    def needed_parts(self) -> tuple[str, ...]:
        return self.row.parts

    def part_path(self, part: str) -> str | None:
        """The ``--policy.<part>_path`` checkpoint of ``part`` (None: not given)."""
        return getattr(self, f"{part}_path")

    def validate_features(self) -> None:
        """When outputs are declared, the 19-float macro action; the image inputs are checked per part."""
        if self.output_features and ACTION in self.output_features:
            shape = tuple(self.output_features[ACTION].shape)
            if shape != (ACTION_DIM,):
                raise ValueError(f"iim: '{ACTION}' must have shape ({ACTION_DIM},), the features say {shape}")
