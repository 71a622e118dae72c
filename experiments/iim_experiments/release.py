"""``iim-release-part``: a trained part's checkpoint as the project ships it, in ``checkpoints/<part>/``.

Example (f, after ``lerobot-train --config_path=configs/train_iim_keypoint_pbpose.json``)::

    iim-release-part --part keypoint \
        --checkpoint outputs/train/iim_keypoint_pbpose/checkpoints/last/pretrained_model \
        --command "lerobot-train --config_path=configs/train_iim_keypoint_pbpose.json" \
        --data "PBPose (iim-make-pbpose --root outputs/pbpose), train_no_grey" --seed 0 --cpu-hours 9.5 \
        --figures outputs/eval_keypoints.json

What it writes (and replaces: the folder holds one release, never two): the weights as fp16
``model.safetensors`` (a checkpoint's fp32 weights halve; ``from_pretrained`` casts them back to the
model's fp32 on load), the policy's ``config.json`` and processor files as lerobot-train saved them, and
``README.md``, the model card: what the part is, the training command, the data, the seed, the steps, the
CPU-hours and the held-out figures (``--figures``: a JSON report, e.g. ``iim-eval-keypoints --output``), and
the same fields as ``release.json``.
Nothing is trained or measured here: the card states what the caller measured.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any

from lerobot_policy_iim.checkpoint import WEIGHTS, check_checkpoint
from lerobot_policy_iim.iim.configuration_iim import PART_TYPES

# What can be released, folder -> policy type: every part, the VBE classifier as its two rows' models
PARTS: dict[str, str] = {
    **{k: v for k, v in PART_TYPES.items() if k != "vbe"},
    "vbe_s": PART_TYPES["vbe"],
    "vbe_t": PART_TYPES["vbe"],
}

RELEASE_ROOT = Path("checkpoints")
CARD_DATA = "release.json"  # the card's fields as JSON, for code (tests check a release against its figures)


def _card(part: str, policy_type: str, info: dict[str, Any], size_mb: float) -> str:
    figures = info.get("figures")
    bundle_flag = (f"--policy.{part}_path" if part in PART_TYPES
                   else f"--policy.baseline={part} --policy.vbe_path")  # fmt: skip
    fig_text = "```json\n" + json.dumps(figures, indent=1) + "\n```" if figures else "none given"
    return f"""---
library_name: lerobot
license: apache-2.0
tags: [LeRobot, iim, {policy_type}]
---

# {policy_type}: the released `{part}` part of iim-lerobot

Load it through LeRobot (the plugin `lerobot_policy_iim` installed):

```python
from lerobot.policies.factory import get_policy_class
from lerobot.utils.import_utils import register_third_party_plugins

register_third_party_plugins()
policy = get_policy_class("{policy_type}").from_pretrained("checkpoints/{part}")
```

or as a part of the `iim` bundle: `{bundle_flag}=checkpoints/{part}` (the bundle's default).

| | |
|---|---|
| training command | `{info["command"]}` |
| data | {info["data"]} |
| seed | {info["seed"]} |
| steps | {info["steps"]} (the config's `schedule_start_step`: a warm start goes on from there) |
| CPU-hours | {info["cpu_hours"]} |
| weights | fp16 `model.safetensors`, {size_mb:.1f} MB (trained in fp32; loaded back as fp32) |
| commit of the code | {info.get("commit", "unknown")} |

## Held-out figures

{fig_text}
"""


def trained_steps(checkpoint: Path) -> int | None:
    """The schedule steps a ``pretrained_model`` folder's weights went through: the steps its weights
    started from (``schedule_start_step`` of its config, 0 from scratch) plus its run's
    ``training_state/training_step.json``; None where the folder is not inside a lerobot-train checkpoint."""
    state = Path(checkpoint).parent / "training_state" / "training_step.json"
    if not state.is_file():
        return None
    start = json.loads((Path(checkpoint) / "config.json").read_text()).get("schedule_start_step", 0)
    return int(start) + int(json.loads(state.read_text())["step"])


def release_part(part: str, checkpoint: Path, info: dict[str, Any], root: Path = RELEASE_ROOT) -> Path:
    """Write ``checkpoint`` (a ``pretrained_model`` folder of ``part``) as the release ``root/part``,
    replacing what was there. ``info``: command, data, seed, cpu_hours, and optionally steps (default: the
    run's, ``trained_steps``), commit, figures. The release's config says its total steps as
    ``schedule_start_step``, so ``lerobot-train --policy.path=<release>`` goes on along the same schedule.
    Returns the folder."""
    from safetensors.torch import load_file, save_file

    if part not in PARTS:
        raise ValueError(f"iim-release-part: --part {part!r} must be one of {sorted(PARTS)}")
    checkpoint = Path(checkpoint)
    check_checkpoint(checkpoint, PARTS[part])
    if info.get("steps") is None:
        info = {**info, "steps": trained_steps(checkpoint)}
    missing = [k for k in ("command", "data", "seed", "cpu_hours", "steps") if info.get(k) in (None, "")]
    if missing:
        raise ValueError(
            f"iim-release-part: the model card needs {missing} (steps: give --steps where {checkpoint} "
            "is not a pretrained_model folder inside a lerobot-train checkpoint)"
        )
    out = Path(root) / part
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for f in checkpoint.iterdir():
        if f.is_file() and f.name not in (WEIGHTS, "README.md", "train_config.json"):
            shutil.copy2(f, tmp / f.name)
    config = json.loads((checkpoint / "config.json").read_text())
    config["schedule_start_step"] = int(info["steps"])
    (tmp / "config.json").write_text(json.dumps(config, indent=4))
    state = load_file(str(checkpoint / WEIGHTS))
    half = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    save_file({k: v.contiguous() for k, v in half.items()}, str(tmp / WEIGHTS))
    size_mb = (tmp / WEIGHTS).stat().st_size / 2**20
    (tmp / "README.md").write_text(_card(part, PARTS[part], info, size_mb))
    (tmp / CARD_DATA).write_text(json.dumps({"part": part, **info}, indent=1) + "\n")
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="iim-release-part", description=__doc__.split("\n\n")[0])
    ap.add_argument("--part", required=True, choices=sorted(PARTS))
    ap.add_argument("--checkpoint", required=True, help="a pretrained_model folder lerobot-train wrote")
    ap.add_argument("--command", required=True, help="the command that trained it")
    ap.add_argument("--data", required=True, help="what it was trained on")
    ap.add_argument("--seed", required=True, type=int)
    ap.add_argument("--cpu-hours", required=True, type=float)
    ap.add_argument(
        "--steps", type=int, default=None, help="schedule steps trained in all (default: its run's)"
    )
    ap.add_argument("--commit", default=None, help="the commit of the code it was trained with")
    ap.add_argument("--figures", default=None, help="a JSON report of its held-out figures")
    ap.add_argument("--root", default=str(RELEASE_ROOT), help="the release folder (default checkpoints/)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    info = {
        "command": args.command,
        "data": args.data,
        "seed": args.seed,
        "cpu_hours": args.cpu_hours,
        "steps": args.steps,
        "commit": args.commit,
        "figures": json.loads(Path(args.figures).read_text()) if args.figures else None,
    }
    try:
        out = release_part(args.part, Path(args.checkpoint), info, Path(args.root))
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(str(e)) from e
    print(f"released {args.part} to {out} ({(out / WEIGHTS).stat().st_size / 2**20:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
