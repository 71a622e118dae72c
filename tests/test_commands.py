"""The documented commands run as written, and bad input gives one line naming the field or path.

LeRobot's parser builds its help over every registered type (~15 s a call on 2 cores), so most configs
are decoded with draccus as that parser does after the help; one command goes through the whole parser
(``TrainPipelineConfig.from_pretrained``, what ``lerobot-train --config_path`` calls) and one through a
real ``lerobot-eval`` process."""

from __future__ import annotations

import json
import logging
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import draccus
import pytest
from lerobot.configs.eval import EvalPipelineConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.envs.configs import EnvConfig
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot_policy_iim.config_common import (
    IIMConfigError,
    _excepthook,
    check_dataset_root,
    check_part_path,
    one_line_error,
)

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
README = CONFIGS / "README.md"
register_third_party_plugins()


def decode(cls: type, path: Path, overrides: dict | None = None) -> object:
    data = json.loads(path.read_text())
    for key, value in (overrides or {}).items():
        node = data
        *head, last = key.split(".")
        for k in head:
            node = node.setdefault(k, {})
        node[last] = value
    return draccus.decode(cls, data)


def make_dataset(root: Path) -> Path:
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text("{}")
    return root


def documented_commands() -> list[list[str]]:
    """Every ``lerobot-train`` / ``lerobot-eval`` command of configs/README.md, split into arguments."""
    text = README.read_text().replace("\\\n", " ")
    cmds = [
        line.strip()
        for line in text.splitlines()
        if line.strip().startswith(("lerobot-train", "lerobot-eval"))
    ]
    return [c.split() for c in cmds]


# ------------------------------------------------------------------------------------ item 1: configs
@pytest.mark.parametrize("path", sorted(CONFIGS.glob("train_*.json")), ids=lambda p: p.stem)
def test_train_config_without_its_dataset_says_which_command_writes_it(path, monkeypatch, tmp_path) -> None:
    monkeypatch.chdir(tmp_path)  # no outputs/ here
    rel = f"configs/{path.name}"
    monkeypatch.setattr(sys, "argv", ["lerobot-train", f"--config_path={rel}"])
    cfg = decode(TrainPipelineConfig, path)
    assert cfg.policy.push_to_hub is False and cfg.policy.device == "cpu"
    root = Path(cfg.dataset.root)
    # where iim-quickstart writes, or the paper-size PBPose
    producer = {
        Path("outputs/pbpose"): "iim-make-pbpose --root outputs/pbpose",
        Path("outputs/pbpose_end"): "iim-make-pbpose --root outputs/pbpose_end --repo-id local/pbpose_end "
        "--scenes-per-variant 60 --p-standing 0 --p-adjusted 1 --adjust-to-end --p-rig-view 0.5 --p-in-air 0",
    }.get(root, "iim-quickstart")
    assert root.parts[:2] == ("outputs", "quickstart") or producer != "iim-quickstart", root
    with pytest.raises(IIMConfigError) as e:
        cfg.validate()
    assert str(e.value) == f"{rel}: dataset root {root} does not exist; run {producer} first"
    (tmp_path / root / "meta").mkdir(parents=True)  # a folder that is no dataset
    with pytest.raises(IIMConfigError, match=f"{re.escape(str(root))} has no meta/info.json"):
        decode(TrainPipelineConfig, path).validate()
    (tmp_path / root / "meta" / "info.json").write_text("{}")
    decode(TrainPipelineConfig, path).validate()  # no Hub, no policy.repo_id needed


def test_documented_train_command_through_lerobots_parser(monkeypatch, tmp_path) -> None:
    """README's merged-dataset command, parsed as lerobot-train parses it (config file + overrides)."""
    cmd = next(c for c in documented_commands() if any(a.startswith("--dataset.root=") for a in c))
    args = cmd[1:]
    config_path = next(a.split("=", 1)[1] for a in args if a.startswith("--config_path="))
    root = next(a.split("=", 1)[1] for a in args if a.startswith("--dataset.root="))
    assert root == "outputs/quickstart/demos/all"
    monkeypatch.chdir(tmp_path)
    shutil.copytree(CONFIGS, tmp_path / "configs")
    monkeypatch.setattr(sys, "argv", cmd)
    cli = [a for a in args if not a.startswith("--config_path=")]
    cfg = TrainPipelineConfig.from_pretrained(config_path, cli_args=cli)
    assert str(cfg.dataset.root) == root and cfg.dataset.repo_id == "local/iim_demos_all"
    with pytest.raises(
        IIMConfigError, match="--dataset.root: dataset root outputs/quickstart/demos/all does"
    ):
        cfg.validate()
    make_dataset(tmp_path / root)
    TrainPipelineConfig.from_pretrained(config_path, cli_args=cli).validate()


def test_push_to_hub_is_off_and_the_device_is_set_without_warnings(caplog) -> None:
    from lerobot_policy_iim import IIMGcnConfig, IIMKeypointConfig, IIMOracleConfig, IIMPrimitiveConfig
    from lerobot_policy_iim.sam.configuration_iim_sam import IIMSamConfig
    from lerobot_policy_iim.vbe.configuration_iim_vbe import IIMVbeConfig

    with caplog.at_level(logging.INFO):
        cfgs = [
            c() for c in (IIMGcnConfig, IIMKeypointConfig, IIMOracleConfig, IIMPrimitiveConfig, IIMSamConfig)
        ]
        cfgs.append(IIMVbeConfig(view="top"))
    assert all(c.push_to_hub is False and c.device in ("cpu", "cuda") for c in cfgs)
    assert "is not available" not in caplog.text and "accelerated backend" not in caplog.text
    assert IIMSamConfig(push_to_hub=True, repo_id="me/x").push_to_hub is True


@pytest.mark.parametrize(
    ("config", "policy_type"), [("eval_oracle.json", "iim_oracle"), ("eval_iim.json", "iim")]
)
def test_evals_of_policies_without_own_weights_do_not_warn_about_random_weights(
    monkeypatch, caplog, config: str, policy_type: str
) -> None:
    """The oracle reads the simulator and the loop's weights are its parts': LeRobot's "built from scratch
    (random weights)" line is dropped for them, and kept for a part evaluated without a checkpoint."""
    path = CONFIGS / config
    monkeypatch.setattr(sys, "argv", ["lerobot-eval", f"--config_path={path}"])
    with caplog.at_level(logging.WARNING):
        cfg = decode(EvalPipelineConfig, path)
    assert cfg.policy.type == policy_type
    assert "random weights" not in caplog.text and "is not available" not in caplog.text
    from lerobot_policy_iim.sam.configuration_iim_sam import IIMSamConfig

    caplog.clear()
    with caplog.at_level(logging.WARNING):
        EvalPipelineConfig(env=cfg.env, policy=IIMSamConfig())
    assert "random weights" in caplog.text


def test_iim_sam_checkpoint_evaluates_without_a_depth_flag(tmp_path: Path) -> None:
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot_policy_iim.sam.configuration_iim_sam import TOP_IMAGE_KEY, IIMSamConfig
    from lerobot_policy_iim.sam.modeling_iim_sam import IIMSamPolicy

    IIMSamConfig(channels=4, num_blocks=0)._save_pretrained(tmp_path)
    cfg = PreTrainedConfig.from_pretrained(tmp_path)  # what lerobot-eval --policy.path=... builds
    assert cfg.fixed_grasp_height == pytest.approx(0.03)
    policy = IIMSamPolicy(cfg)
    out = policy.select_action({TOP_IMAGE_KEY: torch.rand(1, 3, *cfg.image_size)})
    assert out.shape[0] == 1 and torch.isfinite(out).all()


# ------------------------------------------------------------------------------ item 2: bad input
@dataclass
class EnvCli:
    env: EnvConfig


def env_error(arg: str, monkeypatch) -> str:
    argv = ["lerobot-eval", "--env.type=plastic_bag", arg]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(Exception) as e:  # noqa: PT011 - draccus wraps ours in its ParsingError
        draccus.parse(EnvCli, args=argv[1:])
    line = one_line_error(e.value)
    assert line is not None, e.value
    return line


def test_numeric_strings_are_numbers(monkeypatch) -> None:
    argv = ["--env.type=plastic_bag", '--env.bag={"variant":"white","young":1.2e8,"width":"0.4"}']
    cfg = draccus.parse(EnvCli, args=argv).env
    from iim_lerobot.sim.variants import resolve_bag

    params = resolve_bag(cfg.gym_kwargs["bag"])
    assert params.young == pytest.approx(1.2e8) and params.width == pytest.approx(0.4)


def test_bad_env_input_is_one_line_naming_the_field(monkeypatch) -> None:
    line = env_error('--env.bag={"variant":"white","width": }', monkeypatch)
    assert line.startswith("--env.bag=") and line.endswith("bag parameter width has no value")
    line = env_error('--env.bag={"variant":"white","young":"stiff"}', monkeypatch)
    assert "bag parameter young='stiff' is not a number" in line
    line = env_error('--env.bag={"variant":"white"', monkeypatch)
    assert line.startswith('--env.bag=\'{"variant":"white"\' does not parse')
    line = env_error("--env.bag=purple", monkeypatch)
    assert "unknown bag variant 'purple'" in line
    line = env_error("--env.task=tie", monkeypatch)
    assert line == "--env.task='tie': unknown plastic_bag task; choose one of ['adjust', 'full', 'knot']"


def test_the_exception_hook_prints_one_line(capsys) -> None:
    try:
        try:
            raise IIMConfigError("--env.task='tie': unknown plastic_bag task")
        except IIMConfigError as inner:
            raise RuntimeError("Couldn't instantiate class PlasticBagEnv") from inner
    except RuntimeError as e:
        _excepthook(type(e), e, e.__traceback__)
    err = capsys.readouterr().err
    assert err == "error: --env.task='tie': unknown plastic_bag task\n"


def test_lerobot_eval_bad_task_is_one_line() -> None:
    exe = Path(sys.executable).with_name("lerobot-eval")
    cmd = [str(exe), "--env.type=plastic_bag", "--env.task=tie", "--policy.type=iim_oracle"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and "Imported third-party plugin" not in ln]
    assert lines[-1] == (
        "error: --env.task='tie': unknown plastic_bag task; choose one of ['adjust', 'full', 'knot']"
    ), lines


def test_dataset_and_part_paths_are_named(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(sys, "argv", ["lerobot-eval"])
    (tmp_path / "cwd").mkdir()
    monkeypatch.chdir(tmp_path / "cwd")  # no outputs/ here, even after iim-quickstart ran in the checkout
    with pytest.raises(IIMConfigError, match=r"dataset root .*/nowhere does not exist"):
        check_dataset_root(tmp_path / "nowhere")
    with pytest.raises(IIMConfigError, match="has no meta/info.json"):
        check_dataset_root(tmp_path)
    check_dataset_root(make_dataset(tmp_path / "ds"))
    with pytest.raises(
        IIMConfigError,
        match="parts/sam does not exist; run iim-benchmark table1 --quick --output-dir outputs/quickstart",
    ):
        check_part_path("--policy.sam_path", "outputs/quickstart/parts/sam", "iim_sam")
    with pytest.raises(IIMConfigError, match="--rows VBE-S"):
        check_part_path("--policy.vbe_path", "outputs/quickstart/parts/vbe_s", "iim_vbe")
    with pytest.raises(IIMConfigError, match="holds no config.json"):
        check_part_path("--policy.sam_path", tmp_path, "iim_sam")
    (tmp_path / "config.json").write_text(json.dumps({"type": "iim_gcn"}))
    with pytest.raises(IIMConfigError, match="is a 'iim_gcn' checkpoint, not 'iim_sam'"):
        check_part_path("--policy.sam_path", tmp_path, "iim_sam")


def test_iim_benchmark_takes_the_env_bag_json_and_seeds(capsys) -> None:
    from iim_experiments import world_figures

    with pytest.raises(SystemExit):
        world_figures.main(["--variants", '{"variant": "white", "width": }', "--skip-di"])
    assert "--variants" in capsys.readouterr().err
    r = world_figures.di_rate(
        {"variant": "red", "young": "1.2e8"}, 5, seeds=[]
    )  # the custom bag builds a world: no KeyError
    assert r["drops"] == 0
