"""Table 1's report from episode lines alone: hand-made ``eval/<row>.jsonl`` give the known counts, groups,
labels and Wilson intervals (no rollout)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from iim_experiments.rollout import failure_reason, pick_record
from iim_experiments.table1.report import rate_text, summarize, wilson_interval, write_report
from iim_experiments.table1.stages import Stages


def _episode(
    row: str, task: str, bag: str, seed: int, success: bool, adjusted: bool, grasps: int,
    stood: bool | None = None, failure: str | None = None,
) -> dict:  # fmt: skip
    stood = adjusted if stood is None else stood
    if failure is None:
        failure = "" if success else "knot 1: goal 40 mm from the back layer" if adjusted else "lift: missed"
    return {"row": row, "task": task, "bag": bag, "seed": seed, "success": success, "adjusted": adjusted,
            "grasps": grasps, "steps": ["END"], "decision_ms": [], "progress": [], "stood": stood,
            "failure": failure}  # fmt: skip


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


def test_the_stage_decomposition_and_failures_are_counted(tmp_path: Path) -> None:
    (tmp_path / "eval").mkdir()
    # 10 whole-task episodes on white: 2 never stand, 1 stands but never ends, 7 stand and try the lift;
    # of those 2 miss the lift and 5 are lifted; of the lifted, 1 misses knot 2, 4 knot.
    eps = [_episode("IIM", "full", "white", s, False, False, 10, False, "never stood: 10") for s in range(2)]
    eps += [_episode("IIM", "full", "white", 2, False, False, 10, True, "no end: 10 grasps")]
    eps += [_episode("IIM", "full", "white", 3 + s, False, False, 4, True, "lift: misses") for s in range(2)]
    eps += [_episode("IIM", "full", "white", 5, False, True, 3, True, "knot 2: bag fell")]
    eps += [_episode("IIM", "full", "white", 6 + s, True, True, 2, True) for s in range(4)]
    # a lift from a pose that never passed the standing check counts as lifted, not as stood
    eps += [_episode("IIM", "full", "grey", 20, True, True, 1, False)]
    eps += [_episode("IIM", "knot", "red", 30 + s, s < 2, False, 0, False, None if s < 2 else "knot 1: far")
            for s in range(3)]  # fmt: skip
    (tmp_path / "eval" / "IIM.jsonl").write_text("".join(json.dumps(e) + "\n" for e in eps))

    table = summarize(tmp_path, ("IIM",))
    c = table["IIM"]["trained"]
    assert c["stood"] == (8, 10) and c["lifted|stood"] == (5, 8) and c["knotted|lifted"] == (4, 5)
    assert c["ASR"] == (5, 10) and c["FSR"] == (4, 10) and c["KSR"] == (2, 3)
    assert c["failures"] == {"invalid action": 0, "health": 0, "never stood": 2, "no end": 1, "lift": 2,
                             "knot 1": 0, "knot 2": 1}  # fmt: skip
    assert c["knot_failures"]["knot 1"] == 1 and sum(c["knot_failures"].values()) == 1
    g = table["IIM"]["grey"]
    assert g["stood"] == (0, 1) and g["lifted|stood"] == (0, 0) and g["knotted|lifted"] == (1, 1)

    lines = write_report(tmp_path, ("IIM",), Stages(tmp_path)).splitlines()
    assert ("| IIM | red, white | 80.0% (8/10) [49-94] | 62.5% (5/8) [31-86] | 80.0% (4/5) [38-96] | "
            "never stood 2/0, no end 1/0, lift 2/0, knot 1 0/1, knot 2 1/0 |") in lines  # fmt: skip
    assert "| IIM | grey (unlearned) | 0.0% (0/1) [0-79] | - | 100.0% (1/1) [21-100] | none |" in lines

    (tmp_path / "eval" / "IIM.jsonl").write_text(json.dumps({**eps[0], "failure": "timeout: 3"}) + "\n")
    with pytest.raises(ValueError, match="'timeout'"):
        summarize(tmp_path, ("IIM",))


def test_failure_reasons_name_the_stage_from_the_envs_info() -> None:
    base = {"unstable": False, "filler_out": False, "off_table": False, "health_notes": [], "grasps": 10,
            "standing_reason": "mouth 3 cm above the bottom (needs 8 cm)", "primitive": "P1"}  # fmt: skip
    assert failure_reason(base, stood=False) == (
        "never stood: 10 grasps used, last check: mouth 3 cm above the bottom (needs 8 cm)"
    )
    assert failure_reason(base, stood=True).startswith("no end: 10 grasps used")
    lift = {**base, "primitive": "END", "grasps": 3,
            "insert_and_lift": {"success": False, "reason": "left gripper misses the ring"}}  # fmt: skip
    assert failure_reason(lift, stood=True) == "lift: left gripper misses the ring"
    knot1 = {**base, "primitive": "KNOT1", "knot": {"success": False, "goal_distance": 0.0412}}
    assert failure_reason(knot1, stood=True) == "knot 1: goal 41 mm from the back layer of the left handle"
    knot2 = {**base, "primitive": "KNOT2", "knot": {"success": False, "goal_distance": 0.01}}
    assert failure_reason(knot2, stood=True) == "knot 2: goal 10 mm from the front layer of the right handle"
    knot2["knot"]["bag_min_z"] = 0.002
    assert failure_reason(knot2, stood=True) == "knot 2: the bag fell to 0.002 m after the pull"
    broken = {**lift, "unstable": True, "health_notes": ["solver diverged"]}
    assert failure_reason(broken, stood=True) == "health: solver diverged"
    refused = {**base, "primitive": "KNOT1", "invalid_action": "action kind KNOT1 is not allowed here"}
    assert failure_reason(refused, stood=False).startswith("invalid action: action kind KNOT1")


def _pick_info(held: dict[str, str], handles: dict[str, bool], film: float = 0.9) -> dict:
    """A pick-and-place step's info as the env gives it: what each arm's jaws held, what the view showed."""
    return {"missed": {a: c == "nothing" for a, c in held.items()}, "held": held,
            "top_view": {"film": film, "handles": handles}}  # fmt: skip


def test_each_pick_is_logged_with_what_it_held_and_what_the_view_showed() -> None:
    both = {"left": True, "right": True}
    assert pick_record(_pick_info({"right": "handle"}, both, 1.0)) == {
        "held": ["handle"], "film_in_view": 1.0, "handles_in_view": 2}  # fmt: skip
    # the bottom seal counts as bottom though body film comes with it; the right arm is listed first
    r = pick_record(_pick_info({"left": "nothing", "right": "bottom"}, {"left": False, "right": True}, 0.4))
    assert r == {"held": ["bottom", "nothing"], "film_in_view": 0.4, "handles_in_view": 1}
    assert pick_record(_pick_info({"right": "body"}, both))["held"] == ["body"]


def test_the_picks_are_counted_by_what_they_held_and_by_the_view(tmp_path: Path) -> None:
    (tmp_path / "eval").mkdir()
    in_view, cut = 2, 1
    picks = {  # seed -> (held, handles in view) per pick
        1: [(["handle"], in_view), (["bottom"], cut)],  # health failure after a bottom grasp
        2: [(["nothing"], cut), (["handle", "body"], in_view)],  # a p2: two grasps
        3: [(["handle"], in_view)],  # health failure with no bottom grasp
        4: [(["bottom"], in_view), (["handle"], cut)],  # a bottom grasp, and knotted anyway
    }
    eps = []
    for seed, ps in picks.items():
        ok = seed == 4
        e = _episode("IIM", "full", "white", seed, ok, ok, len(ps), ok, None if ok else
                     "health: filler left the bag" if seed in (1, 3) else "never stood: 10")  # fmt: skip
        e["picks"] = [{"held": h, "film_in_view": 0.9, "handles_in_view": v} for h, v in ps]
        eps.append(e)
    eps.append(_episode("IIM", "full", "grey", 9, False, False, 10, False, "never stood: 10"))  # no picks
    (tmp_path / "eval" / "IIM.jsonl").write_text("".join(json.dumps(e) + "\n" for e in eps))

    c = summarize(tmp_path, ("IIM",))["IIM"]
    p = c["trained"]["picks"]
    assert p["all"] == {"handle": 4, "body": 1, "bottom": 2, "nothing": 1}
    assert p["in view"] == {"handle": 3, "body": 1, "bottom": 1, "nothing": 0}
    assert p["out of view"] == {"handle": 1, "body": 0, "bottom": 1, "nothing": 1}
    assert (p["health"], p["health after a bottom pick"]) == (2, 1)
    assert c["grey"]["picks"] is None  # a line logged without its picks is not counted as picking nothing

    lines = write_report(tmp_path, ("IIM",), Stages(tmp_path)).splitlines()
    assert ("| IIM | white | 8: handle 4, body 1, bottom 2, nothing 1 "
            "| 5: handle 3, body 1, bottom 1, nothing 0 "
            "| 3: handle 1, body 0, bottom 1, nothing 1 | 1/2 |") in lines  # fmt: skip


def test_an_episode_prints_its_outcome_or_the_stage_it_failed_in() -> None:
    from iim_experiments.table1.evaluation import episode_line

    lift = _episode(
        "IIM", "full", "grey", 100003, False, False, 4, True, "lift: left gripper misses the ring"
    )
    assert (
        episode_line(lift)
        == "    IIM full grey  seed 100003: failed at lift: left gripper misses the ring, 4 grasps"
    )
    knot = _episode("oracle", "knot", "white", 100000, True, False, 0)
    assert episode_line(knot) == " oracle knot white seed 100000: knotted"


def test_the_episode_strip_draws_the_policys_keypoints_under_its_outcome(tmp_path: Path) -> None:
    import cv2
    import numpy as np
    from iim_experiments.rollout import Episode, outcome_text, wrap_text, write_strip

    top_w, side_w, h = 40, 64, 48
    frames = [np.zeros((h, top_w + side_w, 3), np.uint8) for _ in range(2)]  # the drop and after step 1
    kp = np.zeros((19, 3))
    kp[:, :2] = [30.0, 20.0]  # every keypoint on one pixel of the side view, visible
    kp[:, 2] = 1.0
    ep = Episode("grey", 7, grasps=1, steps=["END"], frames=frames, keypoints=[kp], failure="lift: missed")
    title = outcome_text(ep, "IIM")
    assert title == "IIM, grey, seed 7: failed at lift: missed (1 grasps)"
    write_strip(tmp_path / "s.png", ep, title, side_width=side_w)
    assert wrap_text(title, 10_000) == [title] and len(wrap_text("a b", 1)) == 2
    img = cv2.imread(str(tmp_path / "s.png"))[..., ::-1]
    bar = img.shape[0] - 2 * h  # the title, wrapped to the strip's width: several lines at 104 px
    assert bar >= 8 + 16 * 3 and img.shape[1:] == (top_w + side_w, 3)
    assert img[:bar].max() > 200  # the title bar carries text
    first, second = img[bar : bar + h], img[bar + h :]
    assert tuple(first[20, top_w + 30]) == (60, 220, 60)  # the last keypoint's colour, at its side-view pixel
    assert first[24:, :top_w].max() == 0  # nothing drawn on the top view (below the label)
    assert second[24:].max() == 0  # no decision was taken on the last frame
