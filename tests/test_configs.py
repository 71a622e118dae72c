"""``configs/``: every lerobot-train and lerobot-eval config parses into LeRobot's pipeline config with the
policy, baseline and paths its file name and ``iim-benchmark table1``'s output layout say."""

import json
import sys
from pathlib import Path

import draccus
import pytest
from lerobot.configs.eval import EvalPipelineConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot_policy_iim.iim.configuration_iim import BASELINE_PARTS

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
register_third_party_plugins()


def parse(cls: type, path: Path, monkeypatch: pytest.MonkeyPatch):
    """The pipeline config lerobot-train / lerobot-eval build from ``--config_path=path``: the file decoded
    by draccus into ``cls`` (what their parser does after building its help, which costs ~10 s a call)."""
    monkeypatch.setattr(sys, "argv", ["lerobot", f"--config_path={path}"])
    return draccus.decode(cls, json.loads(path.read_text()))


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("train_*.json")), ids=lambda p: p.stem)
def test_train_configs_parse(path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = parse(TrainPipelineConfig, path, monkeypatch)
    name = path.stem.removeprefix("train_")
    if name.startswith("iim_keypoint_pbpose"):  # f at the paper's size and its end-state fine-tune: below
        return
    assert cfg.policy.type == ("iim_vbe" if name.startswith("iim_vbe") else name)
    if cfg.policy.type == "iim_vbe":
        assert cfg.policy.view == {"s": "side", "t": "top"}[name[-1]]
    assert cfg.steps > 0 and cfg.batch_size > 0 and cfg.dataset.root.startswith("outputs/quickstart/")
    assert cfg.policy.push_to_hub is False


def test_the_paper_size_keypoint_config_trains_on_pbpose_train_no_grey(monkeypatch) -> None:
    """f at the paper's size trains on the default PBPose's ``train_no_grey`` split: the episode list in the
    config is the one ``split_episodes`` gives for the default config (no val, test or grey scene)."""
    from iim_lerobot.perception.pbpose import PBPoseConfig, scene_plans, split_episodes

    cfg = parse(TrainPipelineConfig, CONFIGS / "train_iim_keypoint_pbpose.json", monkeypatch)
    splits = split_episodes(scene_plans(PBPoseConfig()))
    assert cfg.policy.type == "iim_keypoint" and cfg.policy.top_down
    assert cfg.dataset.root == "outputs/pbpose" and cfg.dataset.episodes == splits["train_no_grey"]
    assert not set(cfg.dataset.episodes) & set(splits["grey"] + splits["val"] + splits["test"])
    assert cfg.steps >= 10_000 and cfg.save_freq <= 2000 and cfg.policy.push_to_hub is False


def test_the_end_state_fine_tune_trains_on_pbpose_end_train_no_grey(monkeypatch) -> None:
    """The end-state fine-tune of f reads PBPose-end (``iim-make-pbpose --scenes-per-variant 60
    --adjust-to-end --p-rig-view 0.5 ...``: the splits follow from the seed and the scene count alone) and
    only its ``train_no_grey`` scenes, at the paper-size run's input."""
    from iim_lerobot.perception.pbpose import PBPoseConfig, scene_plans, split_episodes

    cfg = parse(TrainPipelineConfig, CONFIGS / "train_iim_keypoint_pbpose_end.json", monkeypatch)
    paper = parse(TrainPipelineConfig, CONFIGS / "train_iim_keypoint_pbpose.json", monkeypatch)
    splits = split_episodes(scene_plans(PBPoseConfig(scenes_per_variant=60)))
    assert cfg.dataset.root == "outputs/pbpose_end" and cfg.dataset.episodes == splits["train_no_grey"]
    assert not set(cfg.dataset.episodes) & set(splits["grey"] + splits["val"] + splits["test"])
    assert cfg.policy.type == "iim_keypoint" and cfg.policy.input_size == paper.policy.input_size
    assert cfg.policy.top_down and cfg.policy.push_to_hub is False


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("eval_*.json")), ids=lambda p: p.stem)
def test_eval_configs_parse_and_run_the_released_parts(path: Path, monkeypatch) -> None:
    from lerobot_policy_iim.checkpoint import shipped_part
    from lerobot_policy_iim.iim.configuration_iim import release_folder

    cfg = parse(EvalPipelineConfig, path, monkeypatch)
    row = path.stem.removeprefix("eval_")
    assert cfg.env.type == "plastic_bag" and cfg.env.task == "full"
    assert cfg.policy.device == "cpu"
    if row == "oracle":
        assert cfg.policy.type == "iim_oracle"
        return
    assert cfg.policy.type == "iim" and cfg.policy.baseline == row
    for part in BASELINE_PARTS[row]:  # no path given: the bundle takes checkpoints/<part> (vbe: vbe_s|t)
        assert cfg.policy.part_path(part) is None, f"{path.name} names a {part} path (default: its release)"
        folder = release_folder(part, row)
        assert folder == (row if part == "vbe" else part)
        assert shipped_part(folder) is not None, f"{path.name} runs {part}; checkpoints/{folder} is missing"
    assert len(list(CONFIGS.glob("eval_*.json"))) == len(BASELINE_PARTS) + 1
