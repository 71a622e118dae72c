"""``configs/``: every lerobot-train and lerobot-eval config parses into LeRobot's pipeline config with the
policy, baseline and paths its file name and ``iim-benchmark table1``'s output layout say."""

import sys
from pathlib import Path

import pytest
from lerobot.configs import parser
from lerobot.configs.eval import EvalPipelineConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot_policy_iim.configuration_iim import BASELINE_PARTS

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
register_third_party_plugins()


_GOT: dict = {}


@parser.wrap()
def _train(cfg: TrainPipelineConfig) -> None:
    _GOT["cfg"] = cfg


@parser.wrap()
def _eval(cfg: EvalPipelineConfig) -> None:
    _GOT["cfg"] = cfg


def parse(main, path: Path, monkeypatch: pytest.MonkeyPatch):
    """What lerobot-train / lerobot-eval see for ``--config_path=path`` (the same draccus wrapper)."""
    monkeypatch.setattr(sys, "argv", ["lerobot", f"--config_path={path}"])
    main()
    return _GOT.pop("cfg")


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("train_*.json")), ids=lambda p: p.stem)
def test_train_configs_parse(path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = parse(_train, path, monkeypatch)
    name = path.stem.removeprefix("train_")
    assert cfg.policy.type == ("iim_vbe" if name.startswith("iim_vbe") else name)
    if cfg.policy.type == "iim_vbe":
        assert cfg.policy.view == {"s": "side", "t": "top"}[name[-1]]
    assert cfg.steps > 0 and cfg.batch_size > 0 and cfg.dataset.root


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("eval_*.json")), ids=lambda p: p.stem)
def test_eval_configs_parse_and_point_at_the_benchmark_parts(path: Path, monkeypatch) -> None:
    cfg = parse(_eval, path, monkeypatch)
    row = path.stem.removeprefix("eval_")
    assert cfg.env.type == "plastic_bag" and cfg.env.task == "full"
    if row == "oracle":
        assert cfg.policy.type == "iim_oracle"
        return
    assert cfg.policy.type == "iim" and cfg.policy.baseline == row
    for part in BASELINE_PARTS[row]:  # table1 writes part p to <output-dir>/parts/<p> (vbe: parts/vbe_s|t)
        folder = row if part == "vbe" else part
        assert cfg.policy.part_path(part) == f"outputs/table1/parts/{folder}", part
    assert len(list(CONFIGS.glob("eval_*.json"))) == len(BASELINE_PARTS) + 1
