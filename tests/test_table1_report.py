"""Table 1's report from episode lines alone: hand-made ``eval/<row>.jsonl`` give the known counts, groups,
labels and Wilson intervals (no rollout)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from iim_experiments.table1.report import rate_text, summarize, wilson_interval, write_report
from iim_experiments.table1.stages import Stages


def _episode(row: str, task: str, bag: str, seed: int, success: bool, adjusted: bool, grasps: int) -> dict:
    return {"row": row, "task": task, "bag": bag, "seed": seed, "success": success, "adjusted": adjusted,
            "grasps": grasps, "steps": ["END"], "decision_ms": [], "progress": []}  # fmt: skip


def test_wilson_interval_matches_the_textbook_values() -> None:
    # Newcombe (1998), "Two-sided confidence intervals for the single proportion", Table I, the score method
    assert wilson_interval(81, 263) == pytest.approx((0.2553, 0.3662), abs=1e-4)
    assert wilson_interval(15, 148) == pytest.approx((0.0624, 0.1605), abs=1e-4)
    assert wilson_interval(0, 20) == pytest.approx((0.0, 0.1611), abs=1e-4)
    assert wilson_interval(1, 29) == pytest.approx((0.0061, 0.1718), abs=1e-4)
    # and at Table 1's sizes, by hand from Wilson's formula
    assert wilson_interval(8, 10) == pytest.approx((0.4902, 0.9433), abs=5e-4)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=5e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=5e-4)
    assert wilson_interval(52, 60) == pytest.approx((0.7583, 0.9307), abs=5e-4)
    assert rate_text(8, 10) == "80.0% (8/10) [49-94]" and rate_text(0, 0) == "-"
    with pytest.raises(ValueError, match="n=0"):
        wilson_interval(0, 0)


def test_the_table_is_rebuilt_from_episode_lines(tmp_path: Path) -> None:
    (tmp_path / "eval").mkdir()
    iim = [_episode("IIM", "full", "white", s, s < 3, s < 4, 2 + s) for s in range(5)]
    iim += [_episode("IIM", "full", "red", 10 + s, True, True, 3) for s in range(3)]
    iim += [_episode("IIM", "full", "grey", 20 + s, s == 0, True, 4) for s in range(2)]
    iim += [_episode("IIM", "knot", "black", 30 + s, s != 1, False, 0) for s in range(4)]
    di = [_episode("DI", "full", "white", s, False, False, 0) for s in range(2)]
    for row, eps in (("IIM", iim), ("DI", di)):
        (tmp_path / "eval" / f"{row}.jsonl").write_text("".join(json.dumps(e) + "\n" for e in eps))

    table = summarize(tmp_path, ("DI", "IIM"))
    trained, grey = table["IIM"]["trained"], table["IIM"]["grey"]
    assert trained["bags"] == ["black", "red", "white"] and grey["bags"] == ["grey"]
    assert trained["FSR"] == (3 + 3, 8) and trained["ASR"] == (4 + 3, 8) and trained["KSR"] == (3, 4)
    assert trained["grasps"] == pytest.approx((2 + 3 + 4 + 5 + 6 + 3 * 3) / 8)
    assert grey["FSR"] == (1, 2) and grey["KSR"] == (0, 0)
    assert table["DI"]["trained"]["FSR"] == (0, 2) and table["DI"]["grey"]["bags"] == []

    md = write_report(tmp_path, ("DI", "IIM"), Stages(tmp_path))
    lines = md.splitlines()
    assert "| FSR (sim) | black, red, white | 0.0% (0/2) [0-66] | 75.0% (6/8) [41-93] |" in lines
    assert "| FSR (sim) | grey (unlearned) | - | 50.0% (1/2) [9-91] |" in lines
    assert "| KSR (sim) | black, red, white | - | 75.0% (3/4) [30-95] |" in lines
    assert (tmp_path / "fig7_progress.png").exists() is False  # no IIM step logged progress
