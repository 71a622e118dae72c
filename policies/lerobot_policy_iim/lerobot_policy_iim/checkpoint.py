"""What a part's checkpoint folder must hold, checked before ``from_pretrained`` reads it, so that a missing
or broken file is an error naming the folder and the file, not a stack trace from deep inside a loader."""

from __future__ import annotations

import json
from pathlib import Path

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
# The trained parts the project ships (``iim-release-part``), in the checkout this package is installed from.
SHIPPED_ROOT = Path(__file__).resolve().parents[3] / "checkpoints"


def shipped_part(part: str) -> Path | None:
    """The released checkpoint of ``part`` (``checkpoints/<part>`` of the checkout), or None where this
    install has none (a package installed from an archive, or a part not released)."""
    path = SHIPPED_ROOT / part
    return path if (path / WEIGHTS).is_file() else None


def check_checkpoint(path: str | Path, want: str | None = None) -> dict:
    """The config (``config.json`` as a dict) of the checkpoint folder ``path``, after checking that the
    config and the weights are there and readable, and (``want``) that it is a checkpoint of that policy
    type. Raises FileNotFoundError for a missing folder or file, ValueError for a broken or foreign one."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"checkpoint {path}: no such folder")
    if not (path / CONFIG).is_file():
        raise FileNotFoundError(f"checkpoint {path} holds no {CONFIG} (a pretrained_model folder has one)")
    try:
        config = json.loads((path / CONFIG).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"checkpoint {path}: {CONFIG} is not JSON ({e})") from e
    if want is not None and config.get("type") != want:
        raise ValueError(f"checkpoint {path} is a {config.get('type')!r} checkpoint, not {want!r}")
    if not (path / WEIGHTS).is_file():
        raise FileNotFoundError(f"checkpoint {path} holds no {WEIGHTS}")
    try:
        with safe_open(str(path / WEIGHTS), framework="pt") as f:
            n = len(list(f.keys()))
    except Exception as e:  # safetensors raises its own error type on a truncated or foreign file
        raise ValueError(f"checkpoint {path}: {WEIGHTS} is unreadable ({type(e).__name__}: {e})") from e
    if n == 0:
        raise ValueError(f"checkpoint {path}: {WEIGHTS} holds no tensors")
    return config
