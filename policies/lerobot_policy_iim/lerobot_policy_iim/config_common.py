"""What the iim policy configs share: identity normalization, single-frame inputs and AdamW with a cosine
schedule, a quiet default device, ``push_to_hub`` off by default, and one-line errors for bad command input.

One-line errors: ``IIMConfigError`` is a ``ValueError`` raised for input a person typed (a config value, a
path). Importing this module (every ``lerobot-*`` command imports the plugin) wraps ``sys.excepthook`` so
that an uncaught exception whose chain holds an ``IIMConfigError`` prints that error's message as one line
(``error: ...``) instead of the traceback; draccus wraps errors of ``__post_init__`` in its ``ParsingError``,
the message is taken from inside it. A YAML error of a ``--key=value`` argument (draccus reads each value
as YAML before a config sees it) is printed as one line naming the argument. Other exceptions keep their
traceback. In-process callers see an ordinary ``ValueError``.
"""

from __future__ import annotations

import inspect
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

from lerobot.configs.types import NormalizationMode
from lerobot.optim.optimizers import AdamConfig, AdamWConfig, OptimizerConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig, LRSchedulerConfig
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR


def identity_normalization() -> dict[str, NormalizationMode]:
    """``normalization_mapping`` of every iim config: identity for every feature type. Each model scales its
    own images; keypoints are pixels, goals and grasp points metres, the category rides in ``action[0]``,
    and all must reach the losses and the env unchanged (the normalizer would also cast the label through
    the stats dtype, and the action stats mix the knot goals with the zeros other kinds write there)."""
    return {k: NormalizationMode.IDENTITY for k in ("VISUAL", "STATE", "ENV", "ACTION")}


class IIMConfigError(ValueError):
    """Bad input a person gave on the command line or in a config file; printed as one line when uncaught."""


def _chain(exc: BaseException | None) -> list[BaseException]:
    """``exc`` and its causes / contexts, outermost first."""
    seen: list[BaseException] = []
    while exc is not None and exc not in seen:
        seen.append(exc)
        exc = exc.__cause__ or exc.__context__
    return seen


def _yaml_argument_error(exc: BaseException) -> str | None:
    """For a YAML error raised while draccus read the command line: the ``--key=value`` argument that does
    not parse, named in one line; None when ``exc`` is no such error."""
    try:
        import yaml
    except ImportError:  # pragma: no cover - draccus depends on PyYAML
        return None
    if not isinstance(exc, yaml.YAMLError):
        return None
    for arg in sys.argv[1:]:
        if not arg.startswith("--") or "=" not in arg:
            continue
        key, value = arg[2:].split("=", 1)
        try:
            yaml.safe_load(value)
        except yaml.YAMLError as e:
            problem = getattr(e, "problem", None) or str(e).splitlines()[0]
            return f"--{key}={value!r} does not parse (the value is read as YAML / JSON): {problem}"
    return None


def one_line_error(exc: BaseException) -> str | None:
    """The one line an uncaught ``exc`` is shown as (see the module docstring), or None for a traceback."""
    for e in _chain(exc):
        if isinstance(e, IIMConfigError):
            return str(e)
        line = _yaml_argument_error(e)
        if line is not None:
            return line
    return None


def _excepthook(
    kind: type[BaseException], exc: BaseException, tb: TracebackType | None, _previous: Any = sys.excepthook
) -> None:
    line = one_line_error(exc)
    if line is None:
        _previous(kind, exc, tb)
    else:
        print(f"error: {line}", file=sys.stderr)


if not getattr(sys.excepthook, "_iim_one_line", False):
    _excepthook._iim_one_line = True  # type: ignore[attr-defined]
    sys.excepthook = _excepthook


def default_device() -> str:
    """``cuda`` when a GPU is there, else ``cpu``: the device a config gets when none is given (LeRobot's
    own fallback picks the same, with two warnings per config)."""
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


# Folder names under an ``iim-benchmark table1 --output-dir`` (``iim-quickstart``: ``outputs/quickstart``).
_LAYOUT = ("demos", "demos_kp", "knot_demos", "pbpose", "parts")
_PART_ROWS = {"vbe_s": "VBE-S", "vbe_t": "VBE-T"}
PBPOSE_ROOT = Path("outputs/pbpose")  # the paper-size PBPose (configs/train_iim_keypoint_pbpose.json)
# PBPose-end, the loop's own states and views (datasets/pbpose.md): what f's end-state fine-tune reads
PBPOSE_END_ROOT = Path("outputs/pbpose_end")
PBPOSE_END_OPTIONS = (
    "--repo-id local/pbpose_end --scenes-per-variant 60 --p-standing 0 --p-adjusted 1 --adjust-to-end "
    "--p-rig-view 0.5 --p-in-air 0"
)


def producer_command(path: str | Path) -> str:
    """The command that writes ``path`` when it lies in the layout ``iim-benchmark table1`` writes."""
    if Path(path) == PBPOSE_ROOT:
        return f"iim-make-pbpose --root {PBPOSE_ROOT}"
    if Path(path) == PBPOSE_END_ROOT:
        return f"iim-make-pbpose --root {PBPOSE_END_ROOT} {PBPOSE_END_OPTIONS}"
    parts = Path(path).parts
    for i, name in enumerate(parts):
        if name in _LAYOUT:
            out = Path(*parts[:i]) if i else Path(".")
            leaf = parts[i + 1] if i + 1 < len(parts) else ""
            if name == "parts" and leaf in _PART_ROWS:
                return f"iim-benchmark table1 --quick --output-dir {out} --rows {_PART_ROWS[leaf]}"
            if name == "parts" and out != Path("outputs/table1"):
                # iim-quickstart evaluates the releases in checkpoints/ and trains no parts/ of its own
                return f"iim-benchmark table1 --quick --output-dir {out}"
            if out == Path("outputs/quickstart"):
                return "iim-quickstart"
            if out == Path("outputs/table1"):
                return "iim-benchmark table1"
            return f"iim-benchmark table1 --quick --output-dir {out}"
    return "iim-record-demos (or point --dataset.root at a LeRobot dataset)"


def _cli_source(key: str) -> str:
    """Where a setting came from: ``--<key>`` on the command line, else the ``--config_path`` file."""
    from lerobot.configs import parser

    if any(a.startswith(f"--{key}=") for a in sys.argv[1:]):
        return f"--{key}"
    return parser.parse_arg("config_path") or f"--{key}"


def check_dataset_root(root: str | Path | None, source: str = "--dataset.root") -> None:
    """A local dataset root must hold a LeRobot dataset (``meta/info.json``); None (a Hub repo) passes."""
    if root is None:
        return
    root = Path(root)
    if not root.exists():
        raise IIMConfigError(
            f"{source}: dataset root {root} does not exist; run {producer_command(root)} first"
        )
    if not (root / "meta" / "info.json").is_file():
        raise IIMConfigError(
            f"{source}: dataset root {root} has no meta/info.json, so it is not a LeRobot dataset; "
            f"run {producer_command(root)} to write one"
        )


def check_part_path(flag: str, path: str | Path, want: str) -> None:
    """A trained part's folder (``--policy.<part>_path``) must hold the ``config.json`` of a ``want`` policy;
    one line naming the path, and for a missing folder the command that writes it."""
    p = Path(path)
    source = _cli_source(flag.removeprefix("--"))
    where = "" if source.startswith("--") else f"{source}: "
    if not p.exists():
        raise IIMConfigError(f"{where}{flag}={p} does not exist; run {producer_command(p)} first")
    config = p / "config.json"
    if not config.is_file():
        raise IIMConfigError(f"{where}{flag}={p} holds no config.json of a {want} (a pretrained_model dir)")
    kind = json.loads(config.read_text()).get("type")
    if kind != want:
        raise IIMConfigError(f"{where}{flag}={p} is a {kind!r} checkpoint, not {want!r}")


def _training_pipeline(frame: FrameType | None) -> Any:
    """The ``TrainPipelineConfig`` whose ``validate`` asked for the optimizer preset, or None."""
    from lerobot.configs.train import TrainPipelineConfig

    while frame is not None:
        owner = frame.f_locals.get("self")
        if isinstance(owner, TrainPipelineConfig):
            return owner
        frame = frame.f_back
    return None


class SingleFrameConfig:
    """Mixin for every iim ``PreTrainedConfig`` dataclass; list it before ``PreTrainedConfig`` in the bases.

    Every iim policy decides from the current frame alone (no observation or action history, no chunks).
    For every subclass ``push_to_hub`` defaults to false (a checkpoint stays local; set
    ``--policy.push_to_hub=true --policy.repo_id=...`` to upload) and ``device`` to ``default_device()``."""

    device: str | None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        # ``@dataclass`` runs after this: a field annotated in the class body with a default replaces the
        # inherited ``PreTrainedConfig.push_to_hub = True`` (its position among the fields stays).
        annotations = dict(cls.__dict__.get("__annotations__", {}))
        if "push_to_hub" not in annotations:
            annotations["push_to_hub"] = "bool"
            cls.__annotations__ = annotations
            cls.push_to_hub = False  # type: ignore[attr-defined]

    def __post_init__(self) -> None:
        if not self.device:
            self.device = default_device()
        super().__post_init__()  # type: ignore[misc]

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None


class UntrainedPresets(SingleFrameConfig):
    """``SingleFrameConfig`` of a policy with nothing of its own to train (the loop, whose parts are
    trained, and the oracle): the optimizer and scheduler presets exist only because ``PreTrainedConfig``
    declares them abstract."""

    def get_optimizer_preset(self) -> OptimizerConfig:
        return AdamConfig()

    def get_scheduler_preset(self) -> LRSchedulerConfig | None:
        return None


# ``EvalPipelineConfig.__post_init__`` logs this when no ``--policy.path`` is given. The oracle has no weights
# (it reads the simulator's state) and the loop's weights are its parts' (``--policy.<part>_path``), so for an
# ``UntrainedPresets`` policy the line is not true and is dropped.
_RANDOM_WEIGHTS = "built from scratch (random weights)"


class _NoOwnWeights(logging.Filter):
    """Drops LeRobot's random-weights warning when the evaluated policy has no weights of its own."""

    def filter(self, record: logging.LogRecord) -> bool:
        if _RANDOM_WEIGHTS not in record.getMessage():
            return True
        from lerobot.configs.eval import EvalPipelineConfig

        frame = inspect.currentframe()
        while frame is not None:
            owner = frame.f_locals.get("self")
            if isinstance(owner, EvalPipelineConfig):
                return not isinstance(owner.policy, UntrainedPresets)
            frame = frame.f_back
        return True


_eval_logger = logging.getLogger("lerobot.configs.eval")
if not any(isinstance(f, _NoOwnWeights) for f in _eval_logger.filters):
    _eval_logger.addFilter(_NoOwnWeights())


@LRSchedulerConfig.register_subclass("cosine_decay_with_warmup_from")
@dataclass
class CosineDecayFromStepSchedulerConfig(CosineDecayWithWarmupSchedulerConfig):
    """LeRobot's cosine schedule entered at ``start_step``: a run warm-started from weights that already
    went through ``start_step`` steps of the schedule (a released part, on a machine without the first
    run's optimizer state) goes on at the rate the first run would have had there, not with a fresh
    warm-up at the peak rate. ``num_training_steps`` is what this run adds; LeRobot's shrinking of a short
    schedule applies to ``start_step + num_training_steps``."""

    start_step: int = 0

    def build(self, optimizer: Optimizer, num_training_steps: int) -> LambdaLR:
        whole = super().build(optimizer, self.start_step + num_training_steps).lr_lambdas[0]
        return LambdaLR(optimizer, lambda step: whole(step + self.start_step), -1)


class SingleFrameAdamWPresets(SingleFrameConfig):
    """``SingleFrameConfig`` of a trained part, with fields ``lr``, ``weight_decay``, ``grad_clip_norm``,
    ``warmup_steps``, ``decay_steps`` and ``schedule_start_step``: AdamW, a linear warm-up and a cosine
    decay to 1 % of the peak rate, entered at ``schedule_start_step`` (the schedule steps the starting
    weights already went through: 0 from scratch; ``iim-release-part`` writes a release's total, so a run
    warm-started with ``--policy.path=checkpoints/<part>`` continues its schedule).
    ``lerobot-train``'s ``validate`` (which asks for the optimizer preset before it loads the dataset) checks
    that a local ``dataset.root`` holds a dataset, in one line naming the path and the command that writes
    it."""

    lr: float
    weight_decay: float
    grad_clip_norm: float
    warmup_steps: int
    decay_steps: int
    schedule_start_step: int

    def get_optimizer_preset(self) -> OptimizerConfig:
        pipeline = _training_pipeline(inspect.currentframe())
        if pipeline is not None and getattr(pipeline.dataset, "root", None) is not None:
            check_dataset_root(pipeline.dataset.root, _cli_source("dataset.root"))
        return AdamWConfig(lr=self.lr, weight_decay=self.weight_decay, grad_clip_norm=self.grad_clip_norm)

    def get_scheduler_preset(self) -> LRSchedulerConfig | None:
        if self.schedule_start_step < 0:
            raise IIMConfigError(f"schedule_start_step={self.schedule_start_step} must be >= 0")
        schedule = {
            "num_warmup_steps": self.warmup_steps,
            "num_decay_steps": self.decay_steps,
            "peak_lr": self.lr,
            "decay_lr": self.lr * 0.01,
        }
        if self.schedule_start_step == 0:
            return CosineDecayWithWarmupSchedulerConfig(**schedule)
        return CosineDecayFromStepSchedulerConfig(**schedule, start_step=self.schedule_start_step)
