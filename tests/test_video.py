"""Video datasets read on a fresh machine: ``lerobot-record`` (which writes video) with the ``dual_kinova``
sim robot and the ``iim_expert`` teleop, then the frames read back with LeRobot's DEFAULT video backend
(torchcodec, which needs the system FFmpeg libraries: Debian 12's ``ffmpeg`` package) and checked against an
independent PyAV decode, and ``lerobot-dataset-viz`` run headless on the recording (``--save 1`` writes a
Rerun ``.rrd`` file instead of spawning a viewer)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
REPO_ID = "local/iim_video_test"
H, W = 48, 64


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(HF_HUB_OFFLINE="1", MUJOCO_GL="egl", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    return env


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """One short episode (one macro action; the bag drop dominates the ~50 s) recorded as video."""
    tmp = tmp_path_factory.mktemp("video")
    root = tmp / "iim_video_test"
    cmd = [
        str(VENV_BIN / "lerobot-record"),
        "--robot.type=dual_kinova",
        "--robot.backend.type=sim",
        "--robot.side_views=1",
        *[f"--robot.{k}_{d}={v}" for k in ("top", "side", "wrist") for d, v in (("height", H), ("width", W))],
        "--robot.on_refusal=end_episode",
        "--teleop.type=iim_expert",
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={root}",
        "--dataset.num_episodes=1",
        "--dataset.episode_time_s=1",  # one macro action: one frame per camera
        "--dataset.single_task=Knot the plastic bag",
        "--dataset.fps=1",
        "--dataset.reset_time_s=0",
        "--dataset.push_to_hub=false",
        "--dataset.video=true",
        "--display_data=false",
        "--play_sounds=false",
    ]
    out = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=400, cwd=tmp)
    assert out.returncode == 0, out.stderr[-4000:]
    return root


def test_torchcodec_loads_with_the_system_ffmpeg() -> None:
    try:
        import torchcodec.decoders  # noqa: F401
    except Exception as e:  # pragma: no cover - the message is the point
        pytest.fail(
            "torchcodec cannot load the system FFmpeg libraries (Debian/Ubuntu: `sudo apt-get install "
            f"ffmpeg`; .ci/run installs it): {str(e).splitlines()[0]}"
        )


def _pyav_frames(path: Path) -> list[np.ndarray]:
    """Every frame of a video file as HxWx3 uint8 RGB, decoded with PyAV directly (not through LeRobot)."""
    import av

    with av.open(str(path)) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]


def test_the_default_video_backend_reads_the_recorded_frames(recorded: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(REPO_ID, root=recorded)  # no video_backend: LeRobot's default
    assert ds.video_backend == "torchcodec"
    assert ds.num_episodes == 1 and len(ds) >= 1
    cams = ds.meta.video_keys
    assert "observation.images.top" in cams and all(ds.features[k]["dtype"] == "video" for k in cams)
    ref = LeRobotDataset(REPO_ID, root=recorded, video_backend="pyav")
    ep = ds.meta.episodes[0]
    for idx in range(len(ds)):
        item, item_ref = ds[idx], ref[idx]
        for key in cams:
            img = item[key]
            assert img.dtype == torch.float32 and tuple(img.shape) == (3, H, W)
            assert 0.0 <= float(img.min()) and float(img.max()) <= 1.0
            # a rendered scene, not zeros or one colour
            assert float(img.std()) > 0.01, f"{key}: a flat frame"
            # LeRobot's pyav path
            assert float((img - item_ref[key]).abs().mean()) < 2e-3, key
            # and PyAV on the file itself: frame idx of this episode's span in the (concatenated) video file
            frames = _pyav_frames(ds.root / ds.meta.get_video_file_path(0, key))
            first = int(round(float(ep[f"videos/{key}/from_timestamp"]) * ds.fps))
            direct = torch.from_numpy(frames[first + idx]).permute(2, 0, 1).float() / 255.0
            assert float((img - direct).abs().mean()) < 2e-3, key
    # the cameras see different things
    item = ds[0]
    assert float((item["observation.images.top"] - item["observation.images.side_00"]).abs().mean()) > 0.02


def test_lerobot_dataset_viz_writes_an_rrd_headless(recorded: Path, tmp_path: Path) -> None:
    """``lerobot-dataset-viz --save 1`` logs every frame (decoded with the default backend) to a ``.rrd`` file
    and spawns no viewer; ``--mode distant`` would serve it over gRPC/web until interrupted instead."""
    out_dir = tmp_path / "viz"
    cmd = [
        str(VENV_BIN / "lerobot-dataset-viz"),
        f"--repo-id={REPO_ID}",
        f"--root={recorded}",
        "--episode-index=0",
        "--num-workers=0",
        "--save=1",
        f"--output-dir={out_dir}",
    ]
    env = {k: v for k, v in _env().items() if k != "DISPLAY"}
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-4000:]
    rrd = out_dir / f"{REPO_ID.replace('/', '_')}_episode_0.rrd"
    assert rrd.is_file() and rrd.stat().st_size > 3 * H * W, sorted(p.name for p in out_dir.iterdir())
    import rerun as rr

    logged = {c.entity_path for c in rr.dataframe.load_recording(str(rrd)).schema().component_columns()}
    cams = ("top", "side_00", "wrist_right", "wrist_left")
    assert {f"/observation.images.{c}" for c in cams} | {"/action/0", "/state/0"} <= logged, sorted(logged)
