"""The Hub model card of the ``iim_*`` policies, shared by all of them through :class:`IIMCardMixin`.

LeRobot 0.4.4's ``PreTrainedPolicy.push_model_to_hub`` (what ``lerobot-train --policy.push_to_hub=true`` runs)
saves the weights, the config and the train config, writes ``README.md`` from
``self.generate_model_card(dataset_repo_id, model_type, license, tags)`` and uploads the folder in one commit.
LeRobot's own card knows only its built-in policy types ("Model type not recognized" otherwise) and names no
plugin to install. The mixin overrides that one method: the card names the plugin distribution, the loading
commands, the paper and the licence. The mixin goes first among a policy's bases
(``class IIMSamPolicy(IIMCardMixin, PreTrainedPolicy)``).
"""

from __future__ import annotations

import importlib.metadata
import sys

from huggingface_hub import ModelCard, ModelCardData
from iim_lerobot.hub import CITATION_BIBTEX, LICENSE_HUB, LICENSE_SPDX, PAPER, PROJECT_TAGS

PLUGIN = "lerobot_policy_iim"
EVAL_ARGS = "--env.type=plastic_bag --env.task=full --eval.n_episodes=10"
# The iim parts, as iim's --policy.<part>_path takes them (iim.configuration_iim.PART_TYPES reversed).
PART_OF: dict[str, str] = {
    "iim_keypoint": "keypoint",
    "iim_gcn": "gcn",
    "iim_sam": "sam",
    "iim_primitive": "primitive",
    "iim_vbe": "vbe",
}


def plugin_version() -> str:
    try:
        return importlib.metadata.version(PLUGIN)
    except importlib.metadata.PackageNotFoundError:
        return "unknown (not installed)"


def _summary(cls: type) -> str:
    """The first sentence of the policy module's docstring (what the policy is)."""
    doc = (sys.modules[cls.__module__].__doc__ or "").strip().split("\n\n")[0]
    return " ".join(doc.split())


def model_card(
    cls: type,
    model_type: str,
    repo_id: str,
    dataset_repo_id: str | None,
    license: str | None,
    tags: list[str],
) -> ModelCard:
    """The card of a ``model_type`` policy of class ``cls`` pushed to ``repo_id``."""
    license = license or LICENSE_HUB
    card_data = ModelCardData(
        license=license,
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(tags) | {"robotics", "lerobot", "LeRobot", model_type, *PROJECT_TAGS}),
        model_name=model_type,
        datasets=dataset_repo_id or None,
    )
    part = PART_OF.get(model_type)
    if part is None:
        eval_line = f"lerobot-eval --policy.path={repo_id} {EVAL_ARGS}"
        use = "It is a whole policy of the simulated `plastic_bag` env: evaluate it with `lerobot-eval`."
    else:
        eval_line = (
            f"lerobot-eval --policy.type=iim --policy.{part}_path={repo_id} [--policy.<part>_path=...] "
            f"{EVAL_ARGS}"
        )
        use = (
            f"It is the `{part}` part of the `iim` policy (the IIM loop): `iim` takes it with "
            f"`--policy.{part}_path` (a Hub repo id or a folder), next to the other parts its baseline needs."
        )
    trained_on = f"Trained on [`{dataset_repo_id}`](https://huggingface.co/datasets/{dataset_repo_id}).\n\n"
    text = f"""---
{card_data.to_yaml()}
---

# {model_type}: {repo_id}

{_summary(cls)}

{use}

{trained_on if dataset_repo_id else ""}Paper: {PAPER}

## Install

The policy type `{model_type}` is a LeRobot plugin: install the `{PLUGIN}` distribution (it brings
`iim_lerobot`, the simulated bag world, and LeRobot) before loading it; LeRobot imports installed
`lerobot_policy_*` distributions by itself.

```bash
pip install {PLUGIN}
# or from a checkout of the iim-lerobot repository:
pip install -e . -e policies/{PLUGIN}
```

Pushed with `{PLUGIN}` {plugin_version()}.

## Load

```bash
{eval_line}
```

```python
from {cls.__module__} import {cls.__name__}

policy = {cls.__name__}.from_pretrained("{repo_id}")
```

## License

{LICENSE_SPDX if license == LICENSE_HUB else license} (`{license}`).

## Citation

```bibtex
{CITATION_BIBTEX}
```
"""
    return ModelCard(text)


class IIMCardMixin:
    """Replaces LeRobot's ``PreTrainedPolicy.generate_model_card`` by :func:`model_card`."""

    def generate_model_card(
        self, dataset_repo_id: str, model_type: str, license: str | None, tags: list[str] | None
    ) -> ModelCard:
        repo_id = getattr(self.config, "repo_id", None) or "<repo_id>"
        return model_card(type(self), model_type, repo_id, dataset_repo_id, license, list(tags or []))
