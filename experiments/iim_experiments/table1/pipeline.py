"""``iim-benchmark table1``: the paper's experiment (Table 1, Fig. 7) in simulation, resumable stage by stage.

Stages, each skipped when its result is already in ``--output-dir`` and covers what the run asks for
(``stages.json`` records what ran, what it covered and its wall time; a rerun with more rows trains the
parts they add, one with more demonstrations records them and trains the parts on them again; delete a
part's or a bag's folder to redo it):

1. ``keypoint``: generate a PBPose dataset of the trained bags and train the RLE detector f (or take
   ``--keypoint-path``).
2. ``record``: expert demonstrations of the whole task for ``white``, ``red`` and ``black`` (the paper's
   human demonstrations), through the env with ``iim_oracle``; only successful episodes are kept, as a
   person would not hand in a failed demonstration. LeRobot datasets under ``demos/<bag>``; with
   ``--knot-demos N`` also N knot episodes per bag from the in-air start under ``knot_demos/<bag>``, which
   only ``iim_primitive`` trains on (more knot frames than the whole-task demonstrations of a small run).
3. ``annotate``: ``iim-annotate-keypoints``'s ``annotate`` writes ``demos_kp/<bag>`` with
   ``observation.keypoints`` from f, so G trains on what the detector sees.
4. ``train``: G (``iim_gcn``), φ (``iim_sam``), the knot primitives (``iim_primitive``) and the VBE
   classifiers (``iim_vbe`` on the side views and on the top view) on the three bags' demonstrations,
   each with its config's optimizer and scheduler presets and ``forward`` as the loss, as lerobot-train
   runs it (the columns a part reads are decoded once, so a step costs the model only).
5. ``evaluate``: every row (DI, RP, VBE-S, VBE-T, HKT, IIM, and ``iim_oracle`` as the upper bound) on
   ``--episodes`` whole-task episodes per trained bag and ``--grey-episodes`` on ``grey`` (ASR, FSR), and
   knot-task episodes from the in-air stage for the rows whose knot differs (HKT, IIM, oracle: KSR).
   Episodes run on ``--workers`` processes and go to ``eval/<row>.jsonl`` as they finish, each with its
   outcome, whether the bag stood, and the stage it failed in; a rerun continues where it stopped.
6. ``report``: ``table1.md`` / ``table1.json`` in Table 1's layout beside the paper's real-robot numbers,
   ``fig7_progress.png`` (G's task progress over the grasp steps of IIM episodes, mean and spread) and
   ``iim_episode.png`` (a strip of one IIM episode).

``--report-only`` runs nothing and rebuilds stage 6 from the episode lines alone.

``--quick`` sizes everything down to CI time; the default size is the paper's (100 demonstrations per bag,
60 + 20 evaluated whole-task episodes per row, 60 + 20 knot-task ones for KSR) and takes hours on one core.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from iim_experiments.table1.evaluation import drop_stale_episodes, part_paths, stage_evaluate  # noqa: E402
from iim_experiments.table1.parts import (  # noqa: E402
    parts_for,
    stage_keypoint,
    stage_train,
    with_demo_frames,
)
from iim_experiments.table1.record import Recording, first_seed, record_all  # noqa: E402
from iim_experiments.table1.report import write_report  # noqa: E402
from iim_experiments.table1.stages import (  # noqa: E402
    HELD_OUT_BAG,
    ROWS,
    SIZES,
    TRAINED_BAGS,
    Size,
    Stages,
    cpu_seconds,
    needs_recording,
    recorded_episodes,
    release_holds,
)
from iim_experiments.training import save_policy  # noqa: E402


def stale_releases(stages: Stages, rows: tuple[str, ...]) -> list[str]:
    """The trained parts the rows run whose release ``stages.json`` names does not hold the training its
    train stage reports (``release_holds``): trained since, in this run or in one without ``--release``,
    or never released. ``--release`` releases them whatever the release stage covered before."""
    paths, reports = stages.data.get("release", {}).get("paths", {}), stages.data.get("train", {})
    need = sorted(parts_for(rows) - {"keypoint"})
    return [p for p in need if not release_holds(paths.get(p), reports.get(p))]


def release_parts(
    out: Path,
    rows: tuple[str, ...],
    size: Size,
    seed: int,
    stages: Stages,
    command: str,
    trained: tuple[str, ...] = (),
) -> dict[str, dict[str, str]]:
    """Release every part the rows run from ``out/parts`` into ``checkpoints/<part>`` with its model card
    (the command, the demonstrations, the seed, the steps and CPU-hours of its training), but a part this
    run did not train (``trained``) whose release already holds its training report (``release_holds``);
    returns the released paths, which the evaluation then loads (``evaluation.part_paths``)."""
    import subprocess

    from iim_experiments.release import RELEASE_ROOT, release_part

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    kp = stages.data.get("keypoint", {}).get("source", str(out / "parts" / "keypoint"))
    data = (f"{size.demos} successful expert demonstrations of the whole task per trained bag "
            f"({', '.join(TRAINED_BAGS)}; the run's record stage, {out / 'demos'}), side-view keypoints from "
            f"f ({kp}); each part on the frames of the action kinds it decides")  # fmt: skip
    paths = dict(stages.data.get("release", {}).get("paths", {}))
    for name in sorted(parts_for(rows)):
        held = release_holds(paths.get(name), stages.data.get("train", {}).get(name))
        if name != "keypoint" and name not in trained and held:
            continue  # released after the training it holds: the same weights again would change nothing
        if name == "keypoint" and "source" in stages.data.get("keypoint", {}):
            paths[name] = kp  # f came released (--keypoint-path): nothing to release
            continue
        if name == "keypoint":  # f trained by stage 1
            rec = stages.data["keypoint"]
            report = {
                "steps": size.keypoint_steps,
                "cpu_s": rec.get("cpu_s", 0.0),
                "pbpose": str(out / "pbpose"),
            }
        else:
            report = stages.data.get("train", {}).get(name)
        if report is None:
            raise SystemExit(f"--release: stages.json has no training report of {name}: rerun its training "
                             f"(delete {out / 'parts' / name})")  # fmt: skip
        what = f"PBPose of the trained bags ({out / 'pbpose'}), train_no_grey" if name == "keypoint" else data
        info = {"command": command, "data": what, "seed": seed, "steps": report["steps"],
                "cpu_hours": round(report.get("cpu_s", 0.0) / 3600, 3), "commit": commit,
                "figures": {"training": report, "held_out": "none: the part is measured by the Table 1 "
                            "rows that run it (table1.md of the run)"}}  # fmt: skip
        paths[name] = str(release_part(name, out / "parts" / name, info, RELEASE_ROOT))
    return {"paths": paths}


def training_stages(
    args: argparse.Namespace,
    argv: list[str] | None,
    size: Size,
    rows: tuple[str, ...],
    stages: Stages,
    run: Any,
) -> None:
    """Stages 1-4 and the release: f, the demonstrations, their keypoints, the parts, each through ``run``
    (which skips a stage ``stages.json`` says is done)."""
    out = args.output_dir
    kp_path = out / "parts" / "keypoint"
    if args.keypoint_path is not None:
        if not stages.done("keypoint"):
            from lerobot_policy_iim.keypoint.modeling_iim_keypoint import IIMKeypointPolicy

            save_policy(IIMKeypointPolicy.from_pretrained(args.keypoint_path), kp_path)
            stages.mark("keypoint", 0.0, source=str(args.keypoint_path))
    run("keypoint", lambda: {"path": str(stage_keypoint(out, size, args.seed))})

    def record() -> dict:
        recs = []
        for i, bag in enumerate(TRAINED_BAGS):
            recs.append(Recording(out / "demos" / bag, bag, size.demos, seed=first_seed(args.seed, i)))
            if size.knot_demos:
                recs.append(Recording(out / "knot_demos" / bag, bag, size.knot_demos,
                                      seed=first_seed(args.seed, i, "knot"), task="knot"))  # fmt: skip
        return record_all(recs, args.workers)

    run("record", record, {"demos": size.demos, "knot_demos": size.knot_demos})

    def annotate() -> dict:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from lerobot_policy_iim.annotate_keypoints import annotate as annotate_dataset
        from lerobot_policy_iim.keypoint.modeling_iim_keypoint import IIMKeypointPolicy

        detector = IIMKeypointPolicy.from_pretrained(kp_path)
        res = {}
        for bag in TRAINED_BAGS:
            dst = out / "demos_kp" / bag
            if needs_recording(dst, recorded_episodes(out / "demos" / bag)):
                src = LeRobotDataset(f"local/iim_demos_{bag}", root=out / "demos" / bag)
                res[bag] = annotate_dataset(detector, src, f"local/iim_demos_{bag}_kp", dst, progress=False)
        return res

    run("annotate", annotate, {"demos": size.demos})
    trained: list[str] = []

    def train() -> dict:
        reports = {k: v for k, v in stages.data.get("train", {}).items() if isinstance(v, dict)}
        kept = with_demo_frames(reports)  # written back: this run's frames_by_kind replaces the stage's
        if not all((out / "demos_kp" / bag / "meta" / "info.json").is_file() for bag in TRAINED_BAGS):
            return without_demonstrations(kept)
        released = stages.data.get("release", {}).get("paths", {})
        report = stage_train(out, size, args.seed, rows, {**reports, **kept}, released)
        trained.extend(k for k in report if k in parts_for(ROWS))
        return {**kept, **report}

    def without_demonstrations(kept: dict) -> dict:
        # A fresh clone holds the parts and the episode lines but not the demonstrations (never committed).
        # A train record from before the stage counted demonstrations in its covers asks for the stage again;
        # what it trained is kept when it covered everything else, and nothing can be trained here.
        earlier = {k: v for k, v in covers.items() if k not in ("demos", "knot_demos")}
        have = set(part_paths(out))
        need = sorted(parts_for(rows) - {"keypoint"})
        if stages.done("train", earlier) and all(p in have for p in need):
            print(f"[train] no demonstrations under {out / 'demos_kp'}: the parts trained before are kept")
            return kept
        missing = [p for p in need if p not in have]
        what = (f"{', '.join(missing)} must be trained (rows {', '.join(rows)})" if missing else
                f"the parts must be trained on: this run asks {earlier}, the train stage covered "
                f"{stages.data.get('train', {}).get('covers')}")  # fmt: skip
        raise SystemExit(
            f"[train] {what}, but the demonstrations are not under {out / 'demos_kp'}: they are not "
            f"committed, so a fresh clone lacks them. Remove "
            f"'record' and 'annotate' from {out / 'stages.json'} and run again to record them (about 45 and "
            f"10 min for 100 per bag on 2 cores)"
        )

    steps = {"part_steps": size.part_steps, "sam_steps": size.sam_steps}
    # the demonstrations count too: more of them train the parts again, more knot ones the knot primitive
    covers = {"parts": sorted(parts_for(rows)), **steps, "demos": size.demos, "knot_demos": size.knot_demos}
    run("train", train, covers)
    if trained:  # an episode line stands only for the parts it ran
        for row, n in drop_stale_episodes(out, set(trained)).items():
            print(f"[train] {row}: {n} episode lines ran a part trained now ({', '.join(trained)}): dropped")
    if args.release:
        command = " ".join(["iim-benchmark table1", *(sys.argv[1:] if argv is None else argv)])
        run("release", lambda: release_parts(out, rows, size, args.seed, stages, command, tuple(trained)),
            {"parts": sorted(parts_for(rows)), **steps}, redo=bool(stale_releases(stages, rows)))  # fmt: skip


# ----------------------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="iim-benchmark table1", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--output-dir", type=Path, default=Path("outputs/table1"))
    ap.add_argument("--quick", action="store_true", help="CI size: a few demonstrations, steps and episodes")
    ap.add_argument("--keypoint-path", type=Path, default=None, help="a trained iim_keypoint: skip stage 1")
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    ap.add_argument(
        "--eval-bags",
        nargs="+",
        default=[*TRAINED_BAGS, HELD_OUT_BAG],
        choices=[*TRAINED_BAGS, HELD_OUT_BAG],
        help="bags the rows are evaluated on",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing: rebuild table1.md/json and Fig. 7 from --output-dir's eval/<row>.jsonl",
    )
    ap.add_argument(
        "--parts-from",
        type=Path,
        default=None,
        help="take every part the rows run from this folder of releases (e.g. checkpoints): no recording "
        "or training, only the evaluation",
    )
    ap.add_argument(
        "--release",
        action="store_true",
        help="release the trained parts into checkpoints/<part> (fp16, with a model card) and evaluate those",
    )
    ap.add_argument(
        "--workers",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="processes the evaluated episodes run on (default: 2, or 1 on a one-core machine)",
    )
    ap.add_argument(
        "--p2-min-value",
        type=float,
        default=None,
        help="the selection rule's threshold for φ's second grasp in every row that runs φ (IIMConfig."
        "p2_min_value; default: φ's own, the paper's 0.8); kept in stages.json, one value per --output-dir",
    )
    for f in Size.__dataclass_fields__:
        ap.add_argument(f"--{f.replace('_', '-')}", type=int, default=None, help=f"override the size's {f}")
    return ap


def main(argv: list[str] | None = None) -> int:
    import torch

    args = build_parser().parse_args(argv)
    torch.set_num_threads(int(os.environ.get("IIM_THREADS", "1")))
    size = SIZES["quick" if args.quick else "full"]
    size = Size(
        **{k: (getattr(args, k) if getattr(args, k) is not None else v) for k, v in asdict(size).items()}
    )
    out = args.output_dir
    rows = tuple(args.rows)
    if args.report_only:
        if not (out / "eval").is_dir():
            raise SystemExit(f"--report-only: {out / 'eval'} does not exist (no episode lines to build from)")
        print(write_report(out, rows, Stages(out)))
        print(f"written: {out / 'table1.md'}, {out / 'table1.json'}, {out / 'fig7_progress.png'}")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages(out)

    def run(name: str, fn: Any, covers: dict[str, Any] | None = None, redo: bool = False) -> None:
        if not redo and stages.done(name, covers):
            print(f"[{name}] done before ({stages.data[name]['wall_s']} s), skipped")
            return
        t0, c0 = time.perf_counter(), cpu_seconds()
        result = fn()
        wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
        stages.mark(name, wall, covers, cpu_s=cpu, **(result if isinstance(result, dict) else {}))
        print(f"[{name}] {stages.data[name]['wall_s']} s")

    if args.parts_from is not None:
        need = sorted(parts_for(rows) | {"keypoint"})
        missing = [p for p in need if not (args.parts_from / p / "model.safetensors").is_file()]
        if missing:
            raise SystemExit(f"--parts-from {args.parts_from}: no released {missing} there (the rows "
                             f"{', '.join(rows)} run {need})")  # fmt: skip
        paths = {p: str(args.parts_from / p) for p in need}
        stages.mark("release", 0.0, {"parts": sorted(parts_for(rows))}, paths=paths)

    if args.parts_from is None:
        training_stages(args, argv, size, rows, stages, run)
    had = stages.data.get("policy", {}).get("p2_min_value")
    if had != args.p2_min_value:
        if any(p.stat().st_size for p in (out / "eval").glob("*.jsonl")):
            raise SystemExit(f"--p2-min-value {args.p2_min_value}: {out / 'eval'} holds episodes run with "
                             f"{had}; give the other value its own --output-dir")  # fmt: skip
        stages.mark("policy", 0.0, p2_min_value=args.p2_min_value)
    t0, c0 = time.perf_counter(), cpu_seconds()
    try:
        stage_evaluate(out, size, rows, tuple(args.eval_bags), args.workers)
    finally:  # a stopped evaluation's time counts too: its episodes are logged and a rerun goes on after them
        stages.mark("evaluate", time.perf_counter() - t0, cpu_s=cpu_seconds() - c0, workers=args.workers)
    text = write_report(out, rows, stages)
    print(
        "\nTable 1 in simulation (rows as in the paper; 'paper, real' are the paper's real-robot numbers)\n"
    )
    print(text)
    times = ", ".join(f"{k} {v['wall_s']} / {v.get('cpu_s', 0.0)}" for k, v in stages.data.items())
    print(f"\nstage wall / CPU times (s): {times}")
    print(f"written: {out / 'table1.md'}, {out / 'fig7_progress.png'}, {out / 'iim_episode.png'}")
    return 0
