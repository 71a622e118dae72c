"""Shared test setup: offline, headless EGL rendering, one thread (the test machine's cores are shared)."""

import os

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["MUJOCO_GL"] = "egl"
os.environ["OMP_NUM_THREADS"] = "1"

import pytest  # noqa: E402

try:
    import torch  # noqa: E402
except ImportError:  # pragma: no cover - torch is a project dependency, but the sim tests do not need it
    torch = None
if torch is not None:
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def white_world():
    """One ``BagWorld`` of the white bag for the whole session, so its MuJoCo models compile once."""
    from iim_lerobot.sim.variants import VARIANTS
    from iim_lerobot.sim.world import BagWorld

    world = BagWorld(VARIANTS["white"])
    yield world
    world.close()
