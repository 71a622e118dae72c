"""Recording demonstrations: ``lerobot-record`` with the ``dual_kinova`` sim robot and the ``iim_expert``
teleop (headless, in a subprocess), and ``iim-record-demos`` resuming after an injected crash."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from iim_lerobot.sim.state import STATE_DIM
from iim_lerobot.task.actions import ACTION_NAMES

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
SMALL = ["--side-views", "3", "--top-size", "48x64", "--side-size", "48x64", "--wrist-size", "48x64"]
CAMERAS = ["top", "side_00", "side_01", "side_02", "wrist_right", "wrist_left"]


# What every headless lerobot-record run here shares. 0.4.4 drops image features from the dataset when
# video=false: keep the default (video) on.
RECORD_FLAGS = [
    "--dataset.single_task=Knot the plastic bag",
    "--dataset.fps=1",
    "--dataset.reset_time_s=0",
    "--dataset.push_to_hub=false",
    "--dataset.video=true",
    "--display_data=false",
    "--play_sounds=false",
]


# The sim robot at small renders, driven by the expert teleoperator, ending an episode on a refusal.
SMALL_SIM_EXPERT = [
    "--robot.type=dual_kinova",
    "--robot.backend.type=sim",
    "--robot.side_views=3",
    *[f"--robot.{k}_{d}={v}" for k in ("top", "side", "wrist") for d, v in (("height", 48), ("width", 64))],
    "--robot.on_refusal=end_episode",
    "--teleop.type=iim_expert",
]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(HF_HUB_OFFLINE="1", MUJOCO_GL="egl", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    return env


def test_lerobot_record_with_the_sim_robot_and_the_expert_teleop(tmp_path: Path) -> None:
    from lerobot_robot_dual_kinova.dual_kinova import STATE_NAMES

    root = tmp_path / "iim_demos_test"
    cmd = [
        str(VENV_BIN / "lerobot-record"),
        *SMALL_SIM_EXPERT,
        "--dataset.repo_id=local/iim_demos_test",
        f"--dataset.root={root}",
        "--dataset.num_episodes=2",
        "--dataset.episode_time_s=6",  # one or two macro actions: episodes end on time, not on the task
        *RECORD_FLAGS,
    ]
    out = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=400, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-4000:]
    ds = LeRobotDataset("local/iim_demos_test", root=root, video_backend="pyav")
    assert ds.num_episodes == 2 and len(ds) >= 2
    assert ds.meta.robot_type == "dual_kinova"
    f = ds.features
    assert f["observation.state"]["shape"] == (14,) and f["observation.state"]["names"] == list(STATE_NAMES)
    assert f["action"]["shape"] == (19,) and f["action"]["names"] == list(ACTION_NAMES)
    for cam in CAMERAS:
        assert f[f"observation.images.{cam}"]["shape"] == (48, 64, 3)
    item = ds[0]
    assert tuple(item["observation.images.side_01"].shape) == (3, 48, 64)
    assert int(round(float(item["action"][0]))) in (0, 1, 2)  # an adjusting primitive first


# lerobot-record in this process's interpreter with the sim robot's send_action raising a RuntimeError (not a
# refusal) at the second action of episode 2, after that episode's first frame is in the buffer. The first
# action of episode 2 returns at once without moving (a sim action can outlast the episode time, and the
# second action must come within it). Episodes are counted by LeRobotDataset.save_episode; the driver writes
# the count and the actions per episode to the file named by its first argument.
CRASH_DRIVER = """
import json, sys
from pathlib import Path
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.scripts.lerobot_record import main
from lerobot_robot_dual_kinova.dual_kinova import DualKinova

stats_path = Path(sys.argv[1])
stats = {"saved": 0, "sends": [0]}
real_save, real_send = LeRobotDataset.save_episode, DualKinova.send_action


def save_episode(self, *args, **kwargs):
    out = real_save(self, *args, **kwargs)
    stats["saved"] += 1
    stats["sends"].append(0)
    stats_path.write_text(json.dumps(stats))
    return out


def send_action(self, action):
    stats["sends"][-1] += 1
    stats_path.write_text(json.dumps(stats))
    if stats["saved"] == 1:
        if stats["sends"][-1] == 2:
            raise RuntimeError("injected crash in episode 2")
        return dict(action)
    return real_send(self, action)


LeRobotDataset.save_episode, DualKinova.send_action = save_episode, send_action
sys.argv = ["lerobot-record", *sys.argv[2:]]
main()
"""


def test_lerobot_record_keeps_the_finished_episode_when_the_next_one_crashes(tmp_path: Path) -> None:
    """What LeRobot 0.4.4 does when the robot raises mid-recording: ``record`` saves each episode (its
    parquet rows and, with ``video_encoding_batch_size=1``, its videos) when it ends, and on the way out
    ``VideoEncodingManager`` drops the interrupted episode's images and ``finalize`` closes the parquet
    writers, so the finished episode stays on disk, complete and readable, and the exception still ends the
    process with an error."""
    root = tmp_path / "iim_demos_crash2"
    stats = tmp_path / "stats.json"
    cmd = [
        sys.executable,
        "-c",
        CRASH_DRIVER,
        str(stats),
        *SMALL_SIM_EXPERT,
        "--dataset.repo_id=local/iim_demos_crash2",
        f"--dataset.root={root}",
        "--dataset.num_episodes=2",
        "--dataset.episode_time_s=20",
        *RECORD_FLAGS,
    ]
    out = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=400, cwd=tmp_path)
    seen = json.loads(stats.read_text())
    assert out.returncode != 0, f"the injected crash did not happen: {seen}"
    assert "injected crash in episode 2" in out.stderr, out.stderr[-4000:]
    assert seen["saved"] == 1 and seen["sends"][1] == 2, seen
    frames = seen["sends"][0]  # one frame per action of episode 1

    ds = LeRobotDataset("local/iim_demos_crash2", root=root, video_backend="pyav")
    assert ds.num_episodes == 1 and len(ds) == frames and ds.meta.total_frames == frames
    assert ds.meta.episodes[0]["length"] == frames
    for i in range(len(ds)):  # every frame decodes, from the parquet rows and the videos
        item = ds[i]
        assert int(item["episode_index"]) == 0 and int(item["frame_index"]) == i
        assert tuple(item["observation.state"].shape) == (14,) and tuple(item["action"].shape) == (19,)
        for cam in CAMERAS:
            assert tuple(item[f"observation.images.{cam}"].shape) == (3, 48, 64)
    assert not (root / "images").exists()  # the interrupted episode's PNGs are gone


def test_record_demos_resumes_after_a_crash_and_keeps_finished_episodes(tmp_path: Path, monkeypatch) -> None:
    from lerobot_robot_dual_kinova import record_demos
    from lerobot_robot_dual_kinova.dual_kinova import STATE_NAMES, DualKinova

    root = tmp_path / "demos"
    args = [
        "--bag",
        "white",
        "--root",
        str(root),
        "--repo-id",
        "local/iim_demos_crash",
        *SMALL,
        "--max-steps",
        "1",
    ]
    real_send = DualKinova.send_action
    calls = {"n": 0}

    def crashing_send(self, action):
        calls["n"] += 1
        if calls["n"] == 2:  # inside the second episode, after its observation and the expert's choice
            raise RuntimeError("injected crash")
        return real_send(self, action)

    monkeypatch.setattr(DualKinova, "send_action", crashing_send)
    with pytest.raises(RuntimeError, match="injected crash"):
        record_demos.main([*args, "--episodes", "3"])
    ds = LeRobotDataset("local/iim_demos_crash", root=root)
    assert ds.num_episodes == 1 and len(ds) == 1

    monkeypatch.setattr(DualKinova, "send_action", real_send)
    assert record_demos.main([*args, "--episodes", "2"]) == 0
    ds = LeRobotDataset("local/iim_demos_crash", root=root)
    assert ds.num_episodes == 2 and len(ds) == 2
    f = ds.features
    assert f["observation.environment_state"]["shape"] == (STATE_DIM,)
    assert f["observation.state"]["names"] == list(STATE_NAMES)
    assert f["action"]["names"] == list(ACTION_NAMES)
    assert all(f[f"observation.images.{c}"]["dtype"] == "image" for c in CAMERAS)
    item = ds[1]
    assert tuple(item["observation.images.top"].shape) == (3, 48, 64)
    assert bool(item["next.done"])  # --max-steps 1 truncates every episode after its first frame
    side = json.loads((root / "meta" / "iim_record_demos.json").read_text())
    assert [e["seed"] for e in side["episodes"]] == [0, 1]  # the crashed attempt (seed 1) was recorded again
    assert np.all(np.isfinite(item["observation.environment_state"].numpy()))


def test_lerobot_record_runs_an_iim_bundle_on_the_sim_robot(tmp_path: Path) -> None:
    """The learned loop on the robot: ``lerobot-record --policy.path=<iim bundle>`` with the sim robot. The
    policy reads the joint state through the preprocessor's forward kinematics, and the recorded decision is
    the one the same bundle makes in this process from the robot's first observation."""
    import torch
    from lerobot.datasets.utils import build_dataset_frame
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.constants import OBS_STATE
    from lerobot.utils.control_utils import predict_action
    from lerobot_policy_iim.iim.modeling_iim import IIMPolicy, save_bundle
    from lerobot_robot_dual_kinova import DualKinova, DualKinovaConfig, side_cameras
    from lerobot_robot_dual_kinova.config_dual_kinova import SimBackendConfig
    from lerobot_robot_dual_kinova.planner import READY_TCP
    from test_iim import make_policy

    from iim_lerobot.task.actions import Primitive

    torch.set_num_threads(1)
    bundle = save_bundle(make_policy("iim"), tmp_path / "iim_bundle")  # tiny untrained parts, fixed depth
    cams = tmp_path / "side_cameras.json"  # the robot's view poses are not the rig's
    assert side_cameras.main(["--out", str(cams)]) == 0
    root = tmp_path / "eval_iim_robot"
    cmd = [
        str(VENV_BIN / "lerobot-record"),
        "--robot.type=dual_kinova",
        "--robot.backend.type=sim",
        "--robot.backend.seed=5",
        "--robot.reach_fallbacks=true",
        "--robot.on_refusal=end_episode",
        f"--policy.path={bundle}",
        f"--policy.calibration_file={cams}",
        "--policy.device=cpu",
        "--dataset.repo_id=local/eval_iim_robot",  # lerobot-record wants eval_ names with a policy
        f"--dataset.root={root}",
        "--dataset.num_episodes=1",
        "--dataset.episode_time_s=1",  # one decision
        *RECORD_FLAGS,
    ]
    out = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-4000:]
    ds = LeRobotDataset("local/eval_iim_robot", root=root, video_backend="pyav")
    assert ds.features["observation.state"]["shape"] == (14,)
    recorded = np.asarray(ds.hf_dataset[0]["action"], dtype=np.float32)

    robot = DualKinova(DualKinovaConfig(id="test_iim_on_robot", backend=SimBackendConfig(seed=5)))
    robot.connect()
    try:
        obs = robot.get_observation()
    finally:
        robot.disconnect()
    policy = IIMPolicy.from_pretrained(bundle)
    policy.config.calibration_file = str(cams)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(bundle))
    frame = build_dataset_frame(ds.features, obs, prefix="observation")
    # the preprocessor puts the parked grippers where the planner parks them, holding nothing
    state = pre({OBS_STATE: torch.from_numpy(frame[OBS_STATE])})[OBS_STATE][0].numpy()
    np.testing.assert_allclose(state[:6], [*READY_TCP["right"], *READY_TCP["left"]], atol=2e-3)
    assert state[6:].tolist() == [0.0, 0.0]
    action = predict_action(frame, policy, torch.device("cpu"), pre, post, use_amp=False,
                            task="Knot the plastic bag", robot_type="dual_kinova")  # fmt: skip
    assert policy.last_decisions[0]["kind"] in ("P1", "P2", "END")  # adjusting: the bag is on the table
    # the recorded decision used the robot's cameras (an end step triangulates, a pick reconstructs with them)
    np.testing.assert_allclose(action.numpy().reshape(-1), recorded, atol=1e-5)
    assert int(round(float(recorded[0]))) in (Primitive.P1, Primitive.P2, Primitive.END)
