"""``iim-benchmark table1 --quick``: the whole pipeline at CI size (PBPose -> f, demonstrations, keypoint
annotation, training of every part, evaluation of three rows, the report), its resumability, and a
one-episode ``lerobot-eval`` of a bundle of the parts it trained."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from iim_experiments import table1
from iim_experiments.rollout import FAILURE_STAGES
from iim_experiments.table1.report import rate_text

torch.set_num_threads(1)
ROWS = ("DI", "IIM", "oracle")
# One evaluated bag: the held-out grey goes through the same episode and table code, and every whole-task
# episode costs 1-2 min of physics on CI's 2 cores (grey's added 40 % to the fixture's evaluation).
BAGS = ("white",)
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("table1")
    argv = ["--quick", "--output-dir", str(out), "--rows", *ROWS, "--eval-bags", *BAGS, "--workers", "2"]
    assert table1.main(argv) == 0
    return out


def _episodes(out: Path, row: str) -> list[dict]:
    return [json.loads(line) for line in (out / "eval" / f"{row}.jsonl").read_text().splitlines()]


def test_every_stage_ran_and_the_parts_were_trained(quick_run: Path) -> None:
    stages = json.loads((quick_run / "stages.json").read_text())
    assert set(stages) == {"keypoint", "record", "annotate", "train", "evaluate"}
    assert all(s["wall_s"] >= 0 and s["cpu_s"] >= 0 for s in stages.values())
    # the episodes ran in the pool's processes: the stage's CPU time counts them, the waiting parent is idle
    assert stages["evaluate"]["workers"] == 2
    assert stages["evaluate"]["cpu_s"] >= 0.5 * stages["evaluate"]["wall_s"]
    assert table1.parts_for(ROWS) == {"keypoint", "gcn", "sam", "primitive"}  # DI, IIM: no VBE classifier
    for part in ("keypoint", "gcn", "sam", "primitive"):
        assert (quick_run / "parts" / part / "model.safetensors").stat().st_size > 0, part
    assert not (quick_run / "parts" / "vbe_s").exists()  # only what the rows run is trained
    assert table1.parts_for(("VBE-S", "HKT")) == {"keypoint", "vbe_s", "sam", "primitive", "gcn"}
    # one demonstration per trained bag, each a successful whole-task expert episode ending with the knot
    for bag in table1.TRAINED_BAGS:
        assert stages["record"][bag]["episodes"] == 1
    kinds = np.round(table1.load_columns([quick_run / "demos" / "white"], ["action"])["action"][:, 0])
    assert kinds[-2:].tolist() == [3, 4] and kinds[-3] == 2  # ... end, knot action 1, knot action 2
    kp = table1.load_columns([quick_run / "demos_kp" / "white"], ["observation.keypoints"])
    frames = len(kinds)
    assert kp["observation.keypoints"].reshape(frames, 15, 19, 3)[..., 2].max() <= 1.0  # x, y, confidence
    # one extra knot demonstration per bag from the in-air start (knot action 1, knot action 2), which the
    # primitive trains on beside the whole-task demonstrations' knot frames
    knot = {
        b: table1.load_columns([quick_run / "knot_demos" / b], ["action"])["action"]
        for b in table1.TRAINED_BAGS
    }
    assert all(np.round(a[:, 0]).tolist() == [3, 4] for a in knot.values())
    whole = table1.load_columns([quick_run / "demos" / b for b in table1.TRAINED_BAGS], ["action"])["action"]
    assert stages["train"]["primitive"]["frames"] == int((np.round(whole[:, 0]) >= 3).sum()) + 2 * 3


def _md_cells(md: str, metric: str, label: str) -> dict[str, str]:
    """The simulated cells of one line of ``table1.md``, by row."""
    line = next(x for x in md.splitlines() if x.startswith(f"| {metric} (sim) | {label} |"))
    return dict(zip(ROWS, [c.strip() for c in line.strip("|").split("|")[2:]], strict=True))


def test_table_counts_are_the_episode_logs(quick_run: Path) -> None:
    """The table is what the episode logs say: its counts, rates and grasps recomputed from
    ``eval/<row>.jsonl``, every episode in its bag group, and one logged episode per job the size asks for.
    No single episode's outcome is asserted: a chaotic rollout differs across processors."""
    table = json.loads((quick_run / "table1.json").read_text())["sim"]
    md = (quick_run / "table1.md").read_text()
    labels = {"trained": "white", "grey": "none ran (unlearned)"}  # the bags the episodes really ran
    for row in ROWS:
        eps = _episodes(quick_run, row)
        assert {e["row"] for e in eps} == {row} and {e["bag"] for e in eps} <= set(BAGS)
        full = [e for e in eps if e["task"] == "full"]
        knot = [e for e in eps if e["task"] == "knot"]
        assert len(full) == len(BAGS)  # one episode per evaluated bag at the quick size
        assert len(knot) == (len(BAGS) if row in table1.KNOT_ROWS else 0)
        assert len({(e["task"], e["bag"], e["seed"]) for e in eps}) == len(eps)  # none logged twice
        assert all(e["seed"] == table1.EVAL_SEED for e in eps)
        for group, bags in (("trained", table1.TRAINED_BAGS), ("grey", (table1.HELD_OUT_BAG,))):
            sel = [e for e in full if e["bag"] in bags]
            sel_knot = [e for e in knot if e["bag"] in bags]
            assert len(sel) == sum(b in bags for b in BAGS)  # no episode counted in the wrong group
            cell = table[row][group]
            assert cell["ASR"] == [sum(e["adjusted"] for e in sel), len(sel)]
            assert cell["FSR"] == [sum(e["success"] for e in sel), len(sel)]
            assert cell["KSR"] == [sum(e["success"] for e in sel_knot), len(sel_knot)]
            assert cell["FSR"][0] <= cell["ASR"][0]  # a knot needs the lift
            if sel:
                assert cell["grasps"] == pytest.approx(np.mean([e["grasps"] for e in sel]))
            else:
                assert cell["grasps"] is None
            for metric in ("ASR", "KSR", "FSR"):  # the Markdown rates are the logged counts
                k, n = cell[metric]
                rate = "-" if n == 0 else rate_text(k, n)  # its interval: test_table1_report.py
                assert _md_cells(md, metric, labels[group])[row] == rate
        for e in eps:  # a failure names the stage of FAILURE_STAGES it happened in, a success none
            assert (e["failure"] == "") == e["success"]
            assert e["success"] or e["failure"].split(":", 1)[0] in FAILURE_STAGES
        for e in full:
            assert 0 <= e["grasps"] <= 10
            if e["adjusted"] and not e["success"]:  # lifted: it failed in the knot or the world broke
                assert e["failure"].split(":", 1)[0] in ("knot 1", "knot 2", "health", "invalid action")
            assert isinstance(e["success"], bool) and isinstance(e["adjusted"], bool)
            assert len(e["steps"]) >= 1 and len(e["decision_ms"]) <= len(e["steps"])
    for e in _episodes(quick_run, "DI"):
        if e["task"] == "full":
            assert e["steps"][0] == "END" and e["grasps"] == 0  # DI inserts from the first observation
    knot = [e for e in _episodes(quick_run, "IIM") if e["task"] == "knot"]
    assert len(knot) == len(BAGS) and all(e["steps"][0] == "KNOT1" for e in knot)


def test_report_figures_are_written(quick_run: Path) -> None:
    strip = cv2.imread(str(quick_run / "iim_episode.png"))
    assert strip is not None and strip.shape[0] >= 2 * 240  # at least the drop and one step
    fig = cv2.imread(str(quick_run / "fig7_progress.png"))
    assert fig is not None and fig.shape[1] > 300


def test_a_rerun_resumes_without_redoing_a_stage(quick_run: Path, capsys) -> None:
    before = (quick_run / "eval" / "IIM.jsonl").read_text()
    argv = ["--quick", "--output-dir", str(quick_run), "--rows", *ROWS, "--eval-bags", *BAGS]
    assert table1.main(argv) == 0
    printed = capsys.readouterr().out
    for stage in ("keypoint", "record", "annotate", "train"):
        assert f"[{stage}] done before" in printed
    assert (quick_run / "eval" / "IIM.jsonl").read_text() == before  # no episode evaluated twice


def test_report_only_rebuilds_the_table_from_the_episode_lines_alone(quick_run: Path, tmp_path: Path) -> None:
    shutil.copytree(quick_run / "eval", tmp_path / "eval")
    assert table1.main(["--report-only", "--output-dir", str(tmp_path), "--rows", *ROWS]) == 0
    rebuilt = json.loads((tmp_path / "table1.json").read_text())["sim"]
    ran = json.loads((quick_run / "table1.json").read_text())["sim"]
    assert {row: rebuilt[row] for row in ROWS} == {row: ran[row] for row in ROWS}
    assert not (tmp_path / "parts").exists() and not (tmp_path / "demos").exists()  # nothing ran
    with pytest.raises(SystemExit, match="eval"):
        table1.main(["--report-only", "--output-dir", str(tmp_path / "empty"), "--rows", *ROWS])


def test_a_fresh_clone_without_the_demonstrations_keeps_the_parts_or_says_what_it_lacks(
    quick_run: Path, tmp_path: Path, capsys
) -> None:
    # what a clone of a results folder holds: stages.json, the parts and the episode lines, no demonstrations;
    # its train record from before the stage counted demonstrations in its covers
    clone = tmp_path / "clone"
    for name in ("parts", "eval"):
        shutil.copytree(quick_run / name, clone / name)
    stages = json.loads((quick_run / "stages.json").read_text())
    del stages["train"]["covers"]["demos"]
    (clone / "stages.json").write_text(json.dumps(stages))
    weights = {p: (clone / "parts" / p / "model.safetensors").read_bytes() for p in ("gcn", "sam")}
    episodes = (clone / "eval" / "IIM.jsonl").read_text()

    def argv(rows: tuple[str, ...]) -> list[str]:
        return ["--quick", "--output-dir", str(clone), "--rows", *rows, "--eval-bags", *BAGS,
                "--episodes", "0", "--grey-episodes", "0", "--knot-episodes", "0"]  # fmt: skip

    assert table1.main(argv(ROWS)) == 0
    assert "[train] no demonstrations under" in capsys.readouterr().out
    for p, w in weights.items():
        assert (clone / "parts" / p / "model.safetensors").read_bytes() == w, f"{p} changed"
    assert (clone / "eval" / "IIM.jsonl").read_text() == episodes  # no line dropped as stale
    assert not (clone / "demos").exists()  # nothing was recorded
    # a row whose part was never trained cannot be trained here: the error names it and what to do
    with pytest.raises(SystemExit, match=r"vbe_s must be trained .*demos_kp.*Remove 'record' and 'annotate'"):
        table1.main(argv((*ROWS, "VBE-S")))


def test_a_rerun_with_another_row_trains_only_the_part_it_adds(quick_run: Path, capsys) -> None:
    parts = quick_run / "parts"
    before = {p: (parts / p / "model.safetensors").read_bytes() for p in ("gcn", "sam", "primitive")}
    episodes = (quick_run / "eval" / "IIM.jsonl").read_text()
    rows = (*ROWS, "VBE-T")
    no_episodes = ["--episodes", "0", "--grey-episodes", "0", "--knot-episodes", "0"]
    argv = ["--quick", "--output-dir", str(quick_run), "--rows", *rows, "--eval-bags", *BAGS, *no_episodes]
    assert table1.main(argv) == 0
    printed = capsys.readouterr().out
    for stage in ("keypoint", "record", "annotate"):
        assert f"[{stage}] done before" in printed
    assert "[train] done before" not in printed  # VBE-T needs a part the first run did not train
    assert (parts / "vbe_t" / "model.safetensors").stat().st_size > 0
    assert not (parts / "vbe_s").exists()
    for p, weights in before.items():
        assert (parts / p / "model.safetensors").read_bytes() == weights, f"{p} was trained again"
    train = json.loads((quick_run / "stages.json").read_text())["train"]
    assert set(train["covers"]["parts"]) == table1.parts_for(rows)
    assert {"gcn", "sam", "primitive", "vbe_t"} <= set(train)  # the first run's training reports are kept
    assert (quick_run / "eval" / "IIM.jsonl").read_text() == episodes
    assert not (quick_run / "eval" / "VBE-T.jsonl").exists()  # no episode asked for


def test_a_rerun_with_more_steps_goes_on_from_the_part_and_redoes_only_the_episodes_that_ran_it(
    quick_run: Path, capsys
) -> None:
    parts, evals = quick_run / "parts", quick_run / "eval"
    kept = {p: (parts / p / "model.safetensors").read_bytes() for p in ("gcn", "primitive", "vbe_t")}
    sam = (parts / "sam" / "model.safetensors").read_bytes()
    di, oracle = (evals / "DI.jsonl").read_text(), (evals / "oracle.jsonl").read_text()
    iim = _episodes(quick_run, "IIM")
    assert {e["task"] for e in iim} == {"full", "knot"}
    rows = (*ROWS, "VBE-T")
    no_episodes = ["--episodes", "0", "--grey-episodes", "0", "--knot-episodes", "0"]
    argv = ["--quick", "--output-dir", str(quick_run), "--rows", *rows, "--eval-bags", *BAGS, *no_episodes]
    quick_sam = table1.SIZES["quick"].sam_steps
    assert table1.main([*argv, "--sam-steps", str(quick_sam + 2)]) == 0
    printed = capsys.readouterr().out
    assert "[train] done before" not in printed
    train = json.loads((quick_run / "stages.json").read_text())["train"]
    assert train["sam"]["steps"] == quick_sam + 2 and train["sam"]["continued_from"] == quick_sam
    assert train["covers"]["sam_steps"] == quick_sam + 2
    assert (parts / "sam" / "model.safetensors").read_bytes() != sam  # φ went on
    for p, weights in kept.items():
        assert (parts / p / "model.safetensors").read_bytes() == weights, f"{p} was trained again"
    # IIM's whole-task episodes ran φ and are dropped to be run again; its knot-task ones ran no φ and stay,
    # as do the rows that run no φ
    assert _episodes(quick_run, "IIM") == [e for e in iim if e["task"] == "knot"]
    assert "IIM: 1 episode lines ran a part trained now (sam): dropped" in printed
    assert (evals / "DI.jsonl").read_text() == di and (evals / "oracle.jsonl").read_text() == oracle
    # the same steps again: nothing to do
    assert table1.main([*argv, "--sam-steps", str(quick_sam + 2)]) == 0
    assert "[train] done before" in capsys.readouterr().out


def test_knot_demonstrations_added_train_the_knot_primitive_again_and_drop_only_its_episodes(
    quick_run: Path, capsys
) -> None:
    parts, evals = quick_run / "parts", quick_run / "eval"
    others = [p.name for p in parts.iterdir() if p.name != "primitive" and (p / "model.safetensors").exists()]
    kept = {p: (parts / p / "model.safetensors").read_bytes() for p in others}
    primitive = (parts / "primitive" / "model.safetensors").read_bytes()
    before = json.loads((quick_run / "stages.json").read_text())["train"]["primitive"]
    oracle = (evals / "oracle.jsonl").read_text()
    assert any(e["task"] == "knot" for e in _episodes(quick_run, "IIM"))  # knot-task lines ran the primitive
    knot_demos = table1.SIZES["quick"].knot_demos
    assert before["knot_episodes"] == dict.fromkeys(("white", "red", "black"), knot_demos)
    no_episodes = ["--episodes", "0", "--grey-episodes", "0", "--knot-episodes", "0"]
    argv = ["--quick", "--output-dir", str(quick_run), "--rows", *ROWS, "VBE-T", "--eval-bags", *BAGS,
            *no_episodes, "--knot-demos", str(knot_demos + 1)]  # fmt: skip
    assert table1.main(argv) == 0
    printed = capsys.readouterr().out
    stages = json.loads((quick_run / "stages.json").read_text())
    report = stages["train"]["primitive"]
    assert report["knot_episodes"] == dict.fromkeys(("white", "red", "black"), knot_demos + 1)
    assert report["frames"] == before["frames"] + 6  # two knot frames (actions 1 and 2) per knot episode
    assert stages["train"]["covers"]["knot_demos"] == knot_demos + 1
    assert (parts / "primitive" / "model.safetensors").read_bytes() != primitive
    for p, weights in kept.items():
        assert (parts / p / "model.safetensors").read_bytes() == weights, f"{p} was trained again"
    # every line that knotted with the learned primitive goes (IIM's knot-task ones, DI's whole-task ones,
    # which end with it); the oracle knots without it and keeps its lines
    assert _episodes(quick_run, "IIM") == [] and _episodes(quick_run, "DI") == []
    assert "ran a part trained now (primitive): dropped" in printed
    assert (evals / "oracle.jsonl").read_text() == oracle
    assert table1.main(argv) == 0  # the same knot episodes again: nothing to train
    assert "[train] done before" in capsys.readouterr().out


def test_more_demonstrations_train_every_part_again_from_scratch_and_drop_the_lines_that_ran_them(
    quick_run: Path, capsys
) -> None:
    parts, evals = quick_run / "parts", quick_run / "eval"
    no_episodes = ["--episodes", "0", "--grey-episodes", "0", "--knot-episodes", "0"]
    common = ["--quick", "--output-dir", str(quick_run), "--eval-bags", *BAGS, *no_episodes]
    assert table1.main([*common, "--rows", *ROWS, "VBE-T"]) == 0  # VBE-T's part there too
    trained = [p.name for p in parts.iterdir() if p.name != "keypoint" and (p / "model.safetensors").exists()]
    assert set(trained) >= {"gcn", "sam", "primitive", "vbe_t"}
    weights = {p: (parts / p / "model.safetensors").read_bytes() for p in trained}
    # reports as written before each part named its own demonstration frames: the stage's stand for them
    stages = json.loads((quick_run / "stages.json").read_text())
    for p in trained:
        stages["train"][p].pop("demo_frames", None)
    (quick_run / "stages.json").write_text(json.dumps(stages))
    before = stages["train"]
    oracle = (evals / "oracle.jsonl").read_text()
    demos = table1.SIZES["quick"].demos
    capsys.readouterr()
    assert table1.main([*common, "--rows", *ROWS, "--demos", str(demos + 1)]) == 0  # IIM's parts only
    printed = capsys.readouterr().out
    assert "[train] done before" not in printed
    stages = json.loads((quick_run / "stages.json").read_text())
    assert stages["train"]["covers"]["demos"] == demos + 1
    for bag in ("white", "red", "black"):
        assert table1.recorded_episodes(quick_run / "demos_kp" / bag) == demos + 1
    frames, frames_before = stages["train"]["frames_by_kind"], before["frames_by_kind"]
    assert sum(frames.values()) > sum(frames_before.values())
    iim_parts = [p for p in trained if p != "vbe_t"]
    for p in iim_parts:
        assert (parts / p / "model.safetensors").read_bytes() != weights[p], f"{p} was not trained again"
        assert "continued_from" not in stages["train"][p], f"{p} went on from weights of other demonstrations"
    # G and φ train on the frames of the kinds they decide, now more of them
    assert stages["train"]["gcn"]["frames"] == sum(frames[k] for k in ("0", "1", "2"))
    assert stages["train"]["sam"]["demo_frames"] == {k: frames[k] for k in ("0", "1")}
    assert stages["train"]["sam"]["frames"] >= before["sam"]["frames"]
    # VBE-T's part, not asked for, keeps its weights and the record of the demonstrations it trained on
    assert (parts / "vbe_t" / "model.safetensors").read_bytes() == weights["vbe_t"]
    assert stages["train"]["vbe_t"]["demo_frames"] == {k: frames_before[k] for k in ("0", "1", "2")}
    # every line that ran a learned part goes; the oracle runs none and keeps its lines
    assert _episodes(quick_run, "IIM") == [] and _episodes(quick_run, "DI") == []
    assert (evals / "oracle.jsonl").read_text() == oracle
    retrained = {p: (parts / p / "model.safetensors").read_bytes() for p in iim_parts}
    argv = [*common, "--rows", *ROWS, "VBE-T", "--demos", str(demos + 1)]
    assert table1.main(argv) == 0  # VBE-T asked for now: its part trains on the new demonstrations
    stages = json.loads((quick_run / "stages.json").read_text())
    assert (parts / "vbe_t" / "model.safetensors").read_bytes() != weights["vbe_t"]
    assert "continued_from" not in stages["train"]["vbe_t"]
    assert stages["train"]["vbe_t"]["demo_frames"] == {k: frames[k] for k in ("0", "1", "2")}
    assert {p: (parts / p / "model.safetensors").read_bytes() for p in iim_parts} == retrained
    capsys.readouterr()
    assert table1.main(argv) == 0  # the same demonstrations again: nothing to train
    assert "[train] done before" in capsys.readouterr().out


def test_lerobot_eval_runs_a_bundle_of_the_trained_parts(quick_run: Path, tmp_path: Path) -> None:
    from lerobot_policy_iim.iim.configuration_iim import IIMConfig
    from lerobot_policy_iim.iim.modeling_iim import IIMPolicy, save_bundle

    parts = quick_run / "parts"
    cfg = IIMConfig(**{f"{p}_path": str(parts / p) for p in ("keypoint", "gcn", "sam", "primitive")})
    bundle = save_bundle(IIMPolicy(cfg), tmp_path / "iim_bundle")
    exe = Path(sys.executable).parent / "lerobot-eval"
    out_dir = tmp_path / "eval"
    cmd = [str(exe) if exe.exists() else shutil.which("lerobot-eval") or "lerobot-eval"]
    cmd += ["--env.type=plastic_bag", "--env.task=full", f"--policy.path={bundle}", "--eval.n_episodes=1",
            "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={out_dir}"]  # fmt: skip
    env = dict(os.environ, HF_HUB_OFFLINE="1", MUJOCO_GL="egl", OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1200, cwd=tmp_path)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-6000:])
    info = json.loads((out_dir / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    assert sorted((out_dir / "videos").rglob("*.mp4"))


def test_an_interrupted_recording_is_redone_not_taken_as_finished(tmp_path: Path, capsys) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "demos" / "white"
    feats = {"action": {"dtype": "float32", "shape": (2,), "names": None}}
    ds = LeRobotDataset.create("local/cut_short", fps=1, root=root, features=feats, use_videos=False)
    ds.add_frame({"action": np.zeros(2, np.float32), "task": table1.DEMO_TASK})
    ds.save_episode()
    ds.finalize()  # what record_demos' ``finally`` leaves when a run is stopped after its first episode
    assert table1.recorded_episodes(root) == 1
    assert table1.recorded_episodes(tmp_path / "nothing") == 0
    assert not table1.needs_recording(root, 1) and root.exists()  # complete: kept
    assert table1.needs_recording(root, 3)  # 1 of 3: removed, to be recorded from its first seed
    assert not root.exists() and "1 of 3 episodes" in capsys.readouterr().out
    assert table1.needs_recording(root, 3)  # nothing there yet


def test_a_stage_is_done_only_when_it_covered_what_the_rerun_needs(tmp_path: Path) -> None:
    stages = table1.Stages(tmp_path)
    stages.mark("record", 10.0, {"demos": 3, "knot_demos": 0}, white={"episodes": 3})
    stages.mark("train", 5.0, {"parts": ["gcn", "sam"]}, gcn={"loss": 1.0})
    again = table1.Stages(tmp_path)  # read back from stages.json
    assert again.done("record", {"demos": 3, "knot_demos": 0}) and again.done("record", {"demos": 2})
    assert not again.done("record", {"demos": 4})
    assert not again.done("record", {"demos": 3, "knot_demos": 6})
    assert again.done("train", {"parts": ["sam"]}) and not again.done("train", {"parts": ["sam", "vbe_t"]})
    assert not again.done("annotate") and again.done("train")
    # a stage run before this record existed (no "covers") is redone when a rerun names what it needs
    again.data["annotate"] = {"wall_s": 1.0}
    assert again.done("annotate") and not again.done("annotate", {"demos": 1})
    again.mark("train", 2.5, {"parts": ["gcn", "sam", "vbe_t"]}, vbe_t={"loss": 2.0})
    train = table1.Stages(tmp_path).data["train"]
    assert train["wall_s"] == 7.5 and train["gcn"] == {"loss": 1.0} and train["vbe_t"] == {"loss": 2.0}


def test_the_evaluation_loads_the_released_parts_stages_json_names(tmp_path: Path) -> None:
    from iim_experiments.table1.evaluation import part_paths

    for part in ("gcn", "sam"):
        (tmp_path / "parts" / part).mkdir(parents=True)
    stages = table1.Stages(tmp_path)
    stages.mark("keypoint", 0.0, source="checkpoints/keypoint")
    stages.mark("release", 0.0, {"parts": ["gcn"]}, paths={"gcn": "checkpoints/gcn"})
    # a fresh clone has no parts/ but the releases; where both exist, the release (what ships) wins
    assert part_paths(tmp_path) == {
        "keypoint": "checkpoints/keypoint",
        "gcn": "checkpoints/gcn",
        "sam": str(tmp_path / "parts" / "sam"),
    }
    with pytest.raises(FileNotFoundError, match="row VBE-S: no vbe_s part"):
        table1.make_row_policy("VBE-S", tmp_path)


def test_a_run_keeps_its_p2_threshold_and_refuses_another_over_its_episodes(tmp_path: Path) -> None:
    parts = ("keypoint", "gcn", "sam", "primitive")
    stages = table1.Stages(tmp_path)
    stages.mark("release", 0.0, paths={p: str(REPO / "checkpoints" / p) for p in parts})
    stages.mark("policy", 0.0, p2_min_value=0.1)
    # every worker builds its rows' policies from stages.json, the run's threshold included
    assert table1.make_row_policy("IIM", tmp_path).config.p2_min_value == 0.1
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "IIM.jsonl").write_text('{"row": "IIM", "task": "full"}\n')
    argv = ["--parts-from", str(REPO / "checkpoints"), "--rows", "IIM", "--output-dir", str(tmp_path)]
    with pytest.raises(SystemExit, match="run with 0.1"):
        table1.main([*argv, "--p2-min-value", "0.3", "--episodes", "0", "--grey-episodes", "0"])


def test_the_release_writes_again_only_a_part_trained_since(tmp_path: Path, monkeypatch) -> None:
    import iim_experiments.release as release
    from iim_experiments.table1.pipeline import release_parts
    from iim_experiments.training import save_policy
    from lerobot_policy_iim.primitive.configuration_iim_primitive import IIMPrimitiveConfig
    from lerobot_policy_iim.primitive.modeling_iim_primitive import IIMPrimitivePolicy

    monkeypatch.setattr(release, "RELEASE_ROOT", tmp_path / "checkpoints")
    save_policy(IIMPrimitivePolicy(IIMPrimitiveConfig()), tmp_path / "parts" / "primitive")
    stages = table1.Stages(tmp_path)
    stages.mark("keypoint", 0.0, source="checkpoints/keypoint")
    stages.mark("train", 1.0, primitive={"steps": 7, "cpu_s": 3.6})
    size = table1.SIZES["quick"]

    def released() -> dict:
        paths = release_parts(tmp_path, ("DI",), size, 0, stages, "test", ())["paths"]
        stages.mark("release", 0.0, paths=paths)
        return json.loads((Path(paths["primitive"]) / "config.json").read_text())

    assert released()["schedule_start_step"] == 7 and stages.data["release"]["paths"]["keypoint"]
    marker = tmp_path / "checkpoints" / "primitive" / "marker"
    marker.write_text("the release as it was")
    released()
    assert marker.exists()  # the release holds the report's steps: left as it is
    stages.mark("train", 1.0, primitive={"steps": 9, "cpu_s": 4.0})
    assert released()["schedule_start_step"] == 9 and not marker.exists()  # trained on: released again
    marker.write_text("the release as it was")
    release_parts(tmp_path, ("DI",), size, 0, stages, "test", ("primitive",))
    assert not marker.exists()  # trained in this run (same steps, other weights): released again


def test_a_part_trained_since_its_release_runs_from_parts_and_is_released_again(
    tmp_path: Path, monkeypatch
) -> None:
    import iim_experiments.release as release
    from iim_experiments.table1.evaluation import part_paths
    from iim_experiments.table1.pipeline import release_parts, stale_releases
    from iim_experiments.training import save_policy
    from lerobot_policy_iim.primitive.configuration_iim_primitive import IIMPrimitiveConfig
    from lerobot_policy_iim.primitive.modeling_iim_primitive import IIMPrimitivePolicy

    monkeypatch.setattr(release, "RELEASE_ROOT", tmp_path / "checkpoints")
    local = tmp_path / "parts" / "primitive"
    save_policy(IIMPrimitivePolicy(IIMPrimitiveConfig()), local)
    stages = table1.Stages(tmp_path)
    stages.mark("keypoint", 0.0, source="checkpoints/keypoint")
    first = {"frames": 600, "steps": 7, "wall_s": 2.0, "loss_first": 1.1, "loss_last": 0.5, "cpu_s": 3.6}
    stages.mark("train", 1.0, primitive=first)
    assert stale_releases(stages, ("DI",)) == ["primitive"]  # never released
    paths = release_parts(tmp_path, ("DI",), table1.SIZES["quick"], 0, stages, "test", ())["paths"]
    stages.mark("release", 0.0, paths=paths)
    assert stale_releases(stages, ("DI",)) == []
    assert part_paths(tmp_path)["primitive"] == paths["primitive"]  # what ships runs
    # trained again on more demonstrations by a run without --release: the same steps, another training
    stages.mark("train", 1.0, primitive={**first, "frames": 1200, "wall_s": 3.9, "loss_last": 0.8})
    assert part_paths(tmp_path)["primitive"] == str(local)
    assert stale_releases(stages, ("DI",)) == ["primitive"]
    # a report that only gained the names of its demonstration frames is still the released training
    stages.mark("train", 1.0, primitive={**first, "demo_frames": {"3": 300, "4": 300}})
    assert stale_releases(stages, ("DI",)) == [] and part_paths(tmp_path)["primitive"] == paths["primitive"]


def test_lines_of_a_drop_the_world_now_draws_again_are_run_again_and_the_others_kept(tmp_path: Path) -> None:
    from iim_experiments.table1.evaluation import check_drops

    (tmp_path / "eval").mkdir()

    def line(row: str, task: str, bag: str, seed: int, **extra) -> str:
        return json.dumps({"row": row, "task": task, "bag": bag, "seed": seed, "success": False, **extra})

    (tmp_path / "eval" / "DI.jsonl").write_text("\n".join([
        line("DI", "full", "white", 100000), line("DI", "full", "white", 100001),
        line("DI", "full", "grey", 100001), line("DI", "full", "black", 100002, drop_draws=3),
    ]) + "\n")  # fmt: skip
    (tmp_path / "eval" / "IIM.jsonl").write_text("\n".join([
        line("IIM", "full", "white", 100001), line("IIM", "knot", "white", 100001),
    ]) + "\n")  # fmt: skip
    draws_now = {("white", 100000): 1, ("white", 100001): 2, ("grey", 100001): 1}
    asked = []

    def draws_of(drops):
        asked.extend(drops)
        return [draws_now[d] for d in drops]

    removed = check_drops(tmp_path, ("DI", "IIM"), draws_of=draws_of)
    # each drop is reset once whatever the rows that ran it; a line that records its draws is not asked about
    assert sorted(asked) == sorted(draws_now)
    assert removed == {"DI": 1, "IIM": 1}
    di = [json.loads(x) for x in (tmp_path / "eval" / "DI.jsonl").read_text().splitlines()]
    assert [(e["bag"], e["seed"], e["drop_draws"]) for e in di] == [
        ("white", 100000, 1), ("grey", 100001, 1), ("black", 100002, 3),
    ]  # fmt: skip
    iim = [json.loads(x) for x in (tmp_path / "eval" / "IIM.jsonl").read_text().splitlines()]
    assert [(e["task"], "drop_draws" in e) for e in iim] == [("knot", False)]  # the knot start is not a drop
    # checked once: a second pass asks nothing and removes nothing
    asked.clear()
    assert check_drops(tmp_path, ("DI", "IIM"), draws_of=draws_of) == {} and asked == []
