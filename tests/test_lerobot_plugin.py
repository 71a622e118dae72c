"""The LeRobot plugin ``lerobot_policy_iim``: discovery, the ``plastic_bag`` env config, ``iim_oracle``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from iim_lerobot.task.actions import ACTION_DIM

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent


def _subprocess_env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(HF_HUB_OFFLINE="1", MUJOCO_GL="egl", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    return env


def test_plugin_is_discovered_through_lerobot_registries() -> None:
    # A fresh interpreter: only LeRobot's own discovery may import the plugin.
    code = (
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "from lerobot.configs.policies import PreTrainedConfig\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "assert 'plastic_bag' not in EnvConfig.get_known_choices()\n"
        "register_third_party_plugins()\n"
        "env_cls = EnvConfig.get_choice_class('plastic_bag')\n"
        "pol_cls = PreTrainedConfig.get_choice_class('iim_oracle')\n"
        "from lerobot.policies.factory import get_policy_class\n"
        "print(env_cls.__module__, pol_cls.__module__, get_policy_class('iim_oracle').__name__)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=_subprocess_env(), capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == [
        "lerobot_policy_iim.env_config",
        "lerobot_policy_iim.oracle.configuration_iim_oracle",
        "IIMOraclePolicy",
    ]


def test_registry_resolves_in_process() -> None:
    import lerobot_policy_iim  # noqa: F401
    from lerobot_policy_iim.env_config import PlasticBagEnv
    from lerobot_policy_iim.oracle.configuration_iim_oracle import IIMOracleConfig

    assert EnvConfig.get_choice_class("plastic_bag") is PlasticBagEnv
    assert PreTrainedConfig.get_choice_class("iim_oracle") is IIMOracleConfig


def test_unknown_task_raises_naming_it() -> None:
    from lerobot_policy_iim.env_config import PlasticBagEnv

    with pytest.raises(ValueError, match="no_such_task"):
        PlasticBagEnv(task="no_such_task")


def test_bag_json_is_parsed_and_bad_json_is_refused() -> None:
    from lerobot_policy_iim.env_config import parse_bag

    assert parse_bag("red") == "red"
    assert parse_bag('{"variant": "red", "width": 0.4}') == {"variant": "red", "width": 0.4}
    # what the lerobot CLI (draccus, YAML) stores for --env.bag='{"variant": "red"}'
    assert parse_bag("{'variant': 'red'}") == {"variant": "red"}
    with pytest.raises(ValueError, match="JSON"):
        parse_bag('{"variant": "red",')


def test_env_config_features_and_gym_kwargs() -> None:
    from lerobot.envs.utils import env_to_policy_features
    from lerobot_policy_iim.env_config import PlasticBagEnv

    from iim_lerobot.sim.state import STATE_DIM

    for task, gym_id in [
        ("full", "iim/PlasticBag-v0"),
        ("adjust", "iim/PlasticBagAdjust-v0"),
        ("knot", "iim/PlasticBagKnot-v0"),
    ]:
        assert PlasticBagEnv(task=task).gym_id == gym_id
    cfg = PlasticBagEnv(bag='{"variant": "red", "width": 0.4}')
    assert cfg.gym_kwargs["bag"] == {"variant": "red", "width": 0.4}
    feats = env_to_policy_features(cfg)
    assert feats[ACTION] == PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))
    assert feats[OBS_ENV_STATE] == PolicyFeature(FeatureType.ENV, (STATE_DIM,))
    assert feats[OBS_STATE].type is FeatureType.STATE
    assert feats["observation.images.top"].shape == (3, cfg.top_height, cfg.top_width)
    assert feats["observation.images.side_14"].shape == (3, cfg.side_height, cfg.side_width)
    assert {"observation.images.wrist_left", "observation.images.wrist_right"} <= set(feats)


def _oracle_config(state_dim: int = 6):
    from lerobot_policy_iim.oracle.configuration_iim_oracle import IIMOracleConfig

    return IIMOracleConfig(
        device="cpu",
        input_features={OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (state_dim,))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )


def test_oracle_is_not_trainable_and_needs_the_state() -> None:
    from lerobot_policy_iim.oracle.configuration_iim_oracle import IIMOracleConfig
    from lerobot_policy_iim.oracle.modeling_iim_oracle import IIMOraclePolicy

    policy = IIMOraclePolicy(_oracle_config())
    assert list(policy.parameters()) == []
    with pytest.raises(NotImplementedError, match="not trained"):
        policy.forward({})
    with pytest.raises(ValueError, match=OBS_ENV_STATE):
        IIMOraclePolicy(
            IIMOracleConfig(device="cpu", input_features={OBS_STATE: PolicyFeature(FeatureType.STATE, (8,))})
        )


def test_oracle_save_and_reload_with_processors(tmp_path: Path) -> None:
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot_policy_iim.oracle.modeling_iim_oracle import IIMOraclePolicy

    cfg = _oracle_config()
    policy = IIMOraclePolicy(cfg)
    pre, post = make_pre_post_processors(cfg)
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)

    reloaded = IIMOraclePolicy.from_pretrained(tmp_path)
    assert reloaded.config.input_features == cfg.input_features
    # lerobot-eval reloads the pipelines with these overrides, addressed by step name.
    pre2, post2 = make_pre_post_processors(
        reloaded.config,
        pretrained_path=str(tmp_path),
        preprocessor_overrides={
            "device_processor": {"device": "cpu"},
            "rename_observations_processor": {"rename_map": {}},
        },
    )
    batch = pre2({OBS_ENV_STATE: torch.arange(6, dtype=torch.float32)})
    assert batch[OBS_ENV_STATE].shape == (1, 6)
    assert torch.equal(batch[OBS_ENV_STATE][0], torch.arange(6, dtype=torch.float32))  # identity
    action = post2(torch.ones(1, ACTION_DIM))
    assert torch.equal(action, torch.ones(1, ACTION_DIM))


def test_oracle_select_action_matches_expert() -> None:
    import gymnasium as gym
    import numpy as np
    from lerobot_policy_iim.oracle.modeling_iim_oracle import IIMOraclePolicy

    import iim_lerobot.envs  # noqa: F401
    from iim_lerobot.expert import expert_action_from_state
    from iim_lerobot.sim.state import STATE_DIM

    env = gym.make("iim/PlasticBag-v0", bag="white")
    try:
        obs, _ = env.reset(seed=0)
    finally:
        env.close()
    state = np.asarray(obs["environment_state"], dtype=np.float32)
    assert state.shape == (STATE_DIM,)
    policy = IIMOraclePolicy(_oracle_config(STATE_DIM))
    batch = torch.from_numpy(np.stack([state, state]))
    action = policy.select_action({OBS_ENV_STATE: batch})
    assert action.shape == (2, ACTION_DIM) and action.dtype == torch.float32
    np.testing.assert_allclose(action[0].numpy(), expert_action_from_state(state), rtol=1e-6, atol=1e-6)


def test_lerobot_eval_runs_the_oracle(tmp_path: Path) -> None:
    exe = VENV_BIN / "lerobot-eval"
    cmd = [str(exe) if exe.exists() else shutil.which("lerobot-eval") or "lerobot-eval"]
    out_dir = tmp_path / "eval"
    cmd += [
        "--env.type=plastic_bag",
        "--env.task=full",
        "--policy.type=iim_oracle",
        "--eval.n_episodes=1",  # a whole-task episode is 1-2 min of physics on 2 cores
        "--eval.batch_size=1",
        "--policy.device=cpu",
        f"--output_dir={out_dir}",
    ]
    proc = subprocess.run(
        cmd, env=_subprocess_env(), capture_output=True, text=True, timeout=900, cwd=tmp_path
    )
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-6000:])
    log = proc.stdout + proc.stderr
    assert "random weights" not in log and "Device 'None'" not in log  # the oracle has no weights
    info = json.loads((out_dir / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 1
    # lerobot-eval's first drop (its default seed, 1000) goes the way it goes in-process, through the same
    # env and action vector on this machine, so a broken conversion on the way (action order, dtype) shows
    assert overall["pc_success"] == 100.0 * _expert_in_process(task="full", bag="white", seed=1000)
    videos = sorted((out_dir / "videos").rglob("*.mp4"))
    assert videos and all(v.stat().st_size > 0 for v in videos)


def _expert_in_process(task: str, bag: str, seed: int) -> bool:
    """Whether the expert succeeds on one seeded episode of ``PlasticBagEnv`` run in this process."""
    from iim_lerobot.envs.plastic_bag import PlasticBagEnv
    from iim_lerobot.expert import expert_action_from_state

    tiny = (24, 32)
    env = PlasticBagEnv(task=task, bag=bag, side_views=1, top_size=tiny, side_size=tiny, wrist_size=tiny)
    try:
        obs, _ = env.reset(seed=seed)
        done, info = False, {}
        while not done:
            obs, _, terminated, truncated, info = env.step(expert_action_from_state(obs["environment_state"]))
            done = terminated or truncated
        return bool(info["is_success"])
    finally:
        env.close()


def _modules_loaded_by(statement: str, prefixes: tuple[str, ...]) -> list[str]:
    """The modules of ``prefixes`` a fresh interpreter holds after ``statement``."""
    listing = f"sorted(m for m in sys.modules if m.startswith({prefixes!r}))"
    code = f"import json, sys\n{statement}\nprint(json.dumps({listing}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_importing_the_plugins_loads_no_simulator_and_no_opencv() -> None:
    """Every ``lerobot-*`` command imports both plugins at start-up: they stand on the task layer (no MuJoCo,
    no simulated world, env or expert, no OpenCV, no pycolmap). The robot's sim backend config reads the bag
    variants (``iim_lerobot.sim.variants``, plain dataclasses) to check ``--robot.backend.bag``."""
    heavy = ("mujoco", "cv2", "pycolmap", "iim_lerobot.envs", "iim_lerobot.expert", "iim_lerobot.sim")
    assert _modules_loaded_by("import lerobot_policy_iim", heavy) == []
    loaded = _modules_loaded_by("import lerobot_policy_iim, lerobot_robot_dual_kinova", heavy)
    assert set(loaded) <= {"iim_lerobot.sim", "iim_lerobot.sim.variants"}, loaded
