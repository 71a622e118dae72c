"""``iim-benchmark set-down``: the release state a pick-and-place reports and the table built from samples."""

from __future__ import annotations

import numpy as np
import pytest
from iim_experiments.set_down import FILLER_RESTS, set_down_samples, summarize

from iim_lerobot.task.primitives import RELEASE_HEIGHT, RELEASE_HEIGHT_P2


@pytest.mark.parametrize("p2_floor", [None, 0.15])
def test_the_release_state_follows_each_primitives_set_down_rule(p2_floor):
    """p1 opens at ``RELEASE_HEIGHT``; p2 lowers until the filler rests, so it opens either with the filler on
    the table or at its floor (``RELEASE_HEIGHT_P2``, or the one asked for): properties of the primitives,
    whatever the rollout."""
    floor = RELEASE_HEIGHT_P2 if p2_floor is None else p2_floor
    samples = set_down_samples("white", [1000, 1001], steps=3, p2_floor=p2_floor)
    assert samples
    for s in samples:
        if s["primitive"] == "P1":
            assert abs(s["gripper_z"] - RELEASE_HEIGHT) < 1e-3, s  # the move ends within a millimetre
        else:
            assert s["filler_bottom_z"] <= FILLER_RESTS or s["gripper_z"] <= floor + 1e-3, s
            assert s["gripper_z"] >= floor - 1e-3, s


def test_summarize_counts_hand_made_samples():
    def sample(prim, standing, bottom_z, filler_z, gripper_z, film_z, healthy=True):
        return {"primitive": prim, "standing": standing, "bottom_z": bottom_z, "filler_bottom_z": filler_z,
                "gripper_z": gripper_z, "film_min_z": film_z, "healthy": healthy}  # fmt: skip

    samples = [
        sample("P2", True, 0.01, 0.002, 0.30, 0.000),
        sample("P2", False, 0.09, 0.050, 0.25, 0.020),
        sample("P2", False, 0.05, 0.030, 0.25, 0.010, healthy=False),
        sample("P1", False, 0.20, 0.220, 0.45, 0.200),
    ]
    out = summarize(samples)
    assert out["P2"] == {"n": 3, "standing": 1, "bottom_on_table": 2, "filler_in_the_air": 2, "unhealthy": 1,
                         "gripper_mm": 250.0, "filler_bottom_mm": 30.0, "film_min_mm": 10.0}  # fmt: skip
    assert out["P1"]["n"] == 1 and out["P1"]["filler_in_the_air"] == 1 and out["P1"]["bottom_on_table"] == 0
    assert np.isclose(out["P1"]["gripper_mm"], 450.0)
