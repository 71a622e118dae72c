"""``iim-benchmark table1``: the paper's experiment (Table 1, Fig. 7) in simulation, resumable stage by stage.

``pipeline`` runs the stages (``main``, the command) from ``stages`` (sizes, constants, ``stages.json``),
``parts`` (stage 1: the keypoint detector f; stage 4: G, φ, the knot primitives, the VBE classifiers),
``record`` (stage 2: expert demonstrations), ``evaluation`` (stage 5: the rows' episodes) and ``report``
(stage 6: the table and Fig. 7). Stage 3 is ``lerobot_policy_iim.annotate_keypoints``.
"""

from iim_experiments.table1.evaluation import make_row_policy, stage_evaluate
from iim_experiments.table1.parts import load_columns, parts_for, stage_keypoint, stage_train, train_part
from iim_experiments.table1.pipeline import build_parser, main
from iim_experiments.table1.record import Recording, demo_features, record_all, record_demos
from iim_experiments.table1.report import PAPER, summarize, write_report
from iim_experiments.table1.stages import (
    DEMO_TASK,
    EVAL_SEED,
    HELD_OUT_BAG,
    KNOT_ROWS,
    ROW_BASELINE,
    ROWS,
    SIZES,
    TRAINED_BAGS,
    Size,
    Stages,
    needs_recording,
    recorded_episodes,
)

__all__ = [
    "DEMO_TASK",
    "EVAL_SEED",
    "HELD_OUT_BAG",
    "KNOT_ROWS",
    "PAPER",
    "Recording",
    "ROWS",
    "ROW_BASELINE",
    "SIZES",
    "TRAINED_BAGS",
    "Size",
    "Stages",
    "build_parser",
    "demo_features",
    "load_columns",
    "main",
    "make_row_policy",
    "needs_recording",
    "parts_for",
    "record_all",
    "record_demos",
    "recorded_episodes",
    "stage_evaluate",
    "stage_keypoint",
    "stage_train",
    "summarize",
    "train_part",
    "write_report",
]
