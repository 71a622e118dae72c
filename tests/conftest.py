"""Shared test setup: offline, headless EGL rendering, one thread per test process.

The suite runs on two pytest-xdist workers (``-n 2 --dist loadscope`` in ``pyproject.toml``), one per core of
the test machine; each module stays on one worker so that its module fixtures are built once."""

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


# Longest modules first, so that two workers finish together: ``test_table1``'s one fixture (the whole quick
# Table 1 pipeline) alone is about half the suite's time, and a worker that picked it up last would run it
# after the other worker had run out of tests. The rest keep their file order.
LONGEST_FIRST = ("test_table1.py",)


def pytest_collection_modifyitems(items: list) -> None:
    def rank(item) -> int:
        name = item.path.name
        return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)

    items.sort(key=rank)  # stable: file order within a rank
