"""Hugging Face Hub sharing of the project's datasets: the paper, the licence and the dataset cards.

LeRobot 0.4.4's ``LeRobotDataset.push_to_hub`` uploads the dataset folder and then writes its own template
card (``create_lerobot_dataset_card``: ``task_categories: [robotics]`` always, "Paper: [More Information
Needed]" unless told, ``license: apache-2.0`` by default). :func:`push_dataset` runs that push for the data
files (without the version tag), replaces the template card by this project's card (:func:`dataset_card`) and
then tags the codebase version as LeRobot does, so that the tag points at the commit holding our card.

The card's text is the repository's ``datasets/<name>.md`` (its body: how the data is made, the features and
their meaning), after front matter built here (:data:`DATASET_CARDS`; the ``.md`` files' front matter is the
same, ``tests/test_hub.py`` checks it), followed by the paper, the world's version, the licence, LeRobot's
``meta/info.json`` and the citation. Where the ``.md`` is not installed (a non-editable install), a short body
with a feature table read from ``meta/info.json`` stands in for it.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from huggingface_hub import DatasetCard
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

PAPER_TITLE = "Iterative Interactive Modeling for Knotting Plastic Bags"
PAPER_AUTHORS = ("Chongkai Gao", "Zekun Li", "Haichuan Gao", "Feng Chen")
PAPER_VENUE = "Conference on Robot Learning (CoRL), 2022"
PAPER = f"*{PAPER_TITLE}*, {', '.join(PAPER_AUTHORS)}. {PAPER_VENUE}."
CITATION_BIBTEX = f"""@inproceedings{{gao2022iim,
  title     = {{{PAPER_TITLE}}},
  author    = {{{" and ".join(PAPER_AUTHORS)}}},
  booktitle = {{Conference on Robot Learning (CoRL)}},
  year      = {{2022}}
}}"""

# The project's licence: SPDX identifier (pyproject.toml, LICENSE) and the Hub's licence identifier.
LICENSE_SPDX = "Apache-2.0"
LICENSE_HUB = "apache-2.0"
PROJECT_TAGS = ("iim", "plastic-bag", "simulation", "deformable-objects")
REPO_ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class CardSpec:
    """One dataset's card: its ``datasets/`` file, title, Hub tags (``LeRobot`` first) and task category."""

    source: str
    title: str
    tags: tuple[str, ...]
    task_category: str

    def front_matter(self) -> dict[str, Any]:
        """The card's YAML metadata (LeRobot's ``configs`` entry, so the Hub's viewer reads the parquet)."""
        return {
            "license": LICENSE_HUB,
            "pretty_name": self.title,
            "tags": list(self.tags),
            "task_categories": [self.task_category],
            "configs": [{"config_name": "default", "data_files": "data/*/*.parquet"}],
        }


DATASET_CARDS: dict[str, CardSpec] = {
    "iim_demos": CardSpec(
        source="iim_demos.md",
        title="IIM demonstrations (simulated)",
        tags=("LeRobot", "iim", "plastic-bag", "dual-kinova", "simulation", "deformable-objects"),
        task_category="robotics",
    ),
    "pbpose": CardSpec(
        source="pbpose.md",
        title="PBPose (simulated): plastic-bag keypoints",
        tags=(
            "LeRobot",
            "iim",
            "plastic-bag",
            "keypoints",
            "pose-estimation",
            "simulation",
            "deformable-objects",
        ),
        task_category="keypoint-detection",
    ),
}


def project_version() -> str:
    """The installed version of ``iim_lerobot`` (the simulated world's version)."""
    try:
        return importlib.metadata.version("iim_lerobot")
    except importlib.metadata.PackageNotFoundError:
        return "unknown (not installed)"


def split_front_matter(text: str) -> tuple[dict[str, Any], str]:
    """(YAML front matter, body) of a Markdown card; ({}, text) without front matter."""
    import yaml

    if not text.startswith("---\n"):
        return {}, text
    end = text.find("\n---\n", 4)
    if end < 0:
        raise ValueError("card front matter opened with '---' is never closed")
    return yaml.safe_load(text[4:end]) or {}, text[end + 5 :].lstrip("\n")


def card_source(kind: str) -> Path | None:
    """The repository's ``datasets/<name>.md`` of ``kind``, or None where it is not installed."""
    path = REPO_ROOT / "datasets" / DATASET_CARDS[kind].source
    return path if path.is_file() else None


def _feature_table(info: dict[str, Any]) -> str:
    rows = ["| feature | dtype | shape | names |", "|---|---|---|---|"]
    for key, feat in info.get("features", {}).items():
        names = feat.get("names")
        if isinstance(names, dict | list) and len(str(names)) > 80:
            names = f"{len(names)} names in meta/info.json"
        rows.append(f"| `{key}` | {feat.get('dtype')} | {tuple(feat.get('shape', ()))} | {names} |")
    return "\n".join(rows)


def dataset_card(kind: str, info: dict[str, Any], repo_id: str) -> DatasetCard:
    """The Hub card of a ``kind`` dataset (``iim_demos`` or ``pbpose``) from its ``meta/info.json``."""
    import yaml
    from huggingface_hub import DatasetCard

    if kind not in DATASET_CARDS:
        raise ValueError(f"no dataset card for {kind!r}; known: {sorted(DATASET_CARDS)}")
    spec = DATASET_CARDS[kind]
    source = card_source(kind)
    if source is not None:
        body = split_front_matter(source.read_text(encoding="utf-8"))[1].rstrip()
    else:
        body = (
            f"# {spec.title}\n\nThe full card (how the data is made, what every feature means) is "
            f"`datasets/{spec.source}` of the iim-lerobot repository.\n\n"
            f"## Features\n\n{_feature_table(info)}"
        )
    import lerobot

    meta = yaml.safe_dump(spec.front_matter(), sort_keys=False).rstrip()
    text = f"""---
{meta}
---

{body}

## Paper, version, licence

- **Paper:** {PAPER}
- **World:** the simulated bag world of iim-lerobot, `iim_lerobot` {project_version()}; recorded with LeRobot
  {lerobot.__version__} (dataset codebase {info.get("codebase_version", "?")}), repo `{repo_id}`.
- **License:** {LICENSE_SPDX} (`{LICENSE_HUB}`), the licence of iim-lerobot (its `LICENSE` file).

## Dataset structure

[meta/info.json](meta/info.json):

```json
{json.dumps(info, indent=4)}
```

## Citation

```bibtex
{CITATION_BIBTEX}
```
"""
    return DatasetCard(text)


def push_dataset(
    dataset: LeRobotDataset,
    kind: str,
    *,
    branch: str | None = None,
    private: bool = False,
    push_videos: bool = True,
    tag_version: bool = True,
    upload_large_folder: bool = False,
) -> DatasetCard:
    """Push ``dataset`` with LeRobot's ``push_to_hub``, then our card as ``README.md``, then the version tag.

    Returns the card pushed."""
    from huggingface_hub import HfApi
    from huggingface_hub.errors import RevisionNotFoundError
    from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION

    card = dataset_card(kind, dataset.meta.info, dataset.repo_id)
    spec = DATASET_CARDS[kind]
    dataset.push_to_hub(
        branch=branch,
        tags=[t for t in spec.tags if t != "LeRobot"],
        license=LICENSE_HUB,
        tag_version=False,
        push_videos=push_videos,
        private=private,
        upload_large_folder=upload_large_folder,
        paper=PAPER,
        citation_bibtex=CITATION_BIBTEX,
    )
    api = HfApi()
    api.upload_file(
        path_or_fileobj=str(card).encode("utf-8"),
        path_in_repo="README.md",
        repo_id=dataset.repo_id,
        repo_type="dataset",
        revision=branch,
        commit_message=f"Dataset card of iim-lerobot ({kind})",
    )
    if tag_version:
        with contextlib.suppress(RevisionNotFoundError):
            api.delete_tag(dataset.repo_id, tag=CODEBASE_VERSION, repo_type="dataset")
        api.create_tag(dataset.repo_id, tag=CODEBASE_VERSION, revision=branch, repo_type="dataset")
    return card


def check_push_repo_id(repo_id: str) -> None:
    """Refuse a push to LeRobot's placeholder namespace ``local/`` (or an id the Hub would refuse)."""
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    if repo_id.startswith("local/") or "/" not in repo_id:
        raise SystemExit(f"--push-to-hub needs --repo-id USER/NAME (a Hub repo id), got {repo_id!r}")
    try:
        validate_repo_id(repo_id)
    except HFValidationError as e:
        raise SystemExit(f"--repo-id {repo_id!r} is not a valid Hub repo id: {e}") from e
