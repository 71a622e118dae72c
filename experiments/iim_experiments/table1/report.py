"""Table 1's stage 6: the table (``table1.md`` / ``table1.json``) beside the paper's real-robot numbers, and
Fig. 7 (G's task progress over the grasp steps of the IIM episodes)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from iim_experiments.rollout import FAILURE_STAGES
from iim_experiments.table1.stages import HELD_OUT_BAG, TRAINED_BAGS, Stages
from iim_lerobot.task.primitives import HELD_CLASSES

# Table 1 of the paper (real robot): (successes, attempts) on the three trained bags and on grey.
PAPER = {
    "ASR": {"DI": ((2, 60), (1, 20)), "RP": ((8, 60), (2, 20)), "VBE-S": ((42, 60), (8, 20)),
            "VBE-T": ((39, 60), (6, 20)), "IIM": ((53, 60), (16, 20))},
    "KSR": {"HKT": ((25, 60), (8, 20)), "IIM": ((59, 60), (18, 20))},
    "FSR": {"DI": ((2, 60), (0, 20)), "RP": ((8, 60), (2, 20)), "VBE-S": ((42, 60), (6, 20)),
            "VBE-T": ((38, 60), (5, 20)), "HKT": ((23, 60), (5, 20)), "IIM": ((52, 60), (16, 20))},
}  # fmt: skip


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a rate of ``k`` successes in ``n`` trials (95 % at z = 1.96): unlike
    k/n +- z*se it stays inside [0, 1] and is not empty at 0/n or n/n, which small rows hit."""
    if n <= 0:
        raise ValueError(f"wilson_interval needs n > 0 trials, got n={n}")
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def rate_text(k: int, n: int) -> str:
    """A Table 1 cell: the rate, the counts and the Wilson 95 % interval in percent, '-' without trials."""
    if n == 0:
        return "-"
    lo, hi = wilson_interval(k, n)
    return f"{100 * k / n:.1f}% ({k}/{n}) [{100 * lo:.0f}-{100 * hi:.0f}]"


def group_label(bags_ran: list[str], group: str) -> str:
    """A bag group's name in the table: the bags its episodes really ran, not the group's whole list."""
    ran = ", ".join(bags_ran) if bags_ran else "none ran"
    return f"{ran} (unlearned)" if group == "grey" else ran


def failure_counts(episodes: list[dict]) -> dict[str, int]:
    """Failed episodes per stage of ``FAILURE_STAGES`` (the part of an episode's ``failure`` before ':')."""
    counts = dict.fromkeys(FAILURE_STAGES, 0)
    for e in episodes:
        if not e["success"]:
            stage = e["failure"].split(":", 1)[0]
            if stage not in counts:
                raise ValueError(f"episode seed={e['seed']} bag={e['bag']}: failure stage {stage!r} is not "
                                 f"one of {FAILURE_STAGES}")  # fmt: skip
            counts[stage] += 1
    return counts


def pick_counts(episodes: list[dict]) -> dict[str, Any] | None:
    """The grasps of the whole-task episodes' pick-and-places (``rollout.pick_record``, one per arm) by what
    they held (``HELD_CLASSES``), all of them and split by what C_right's image showed when the pick was
    chosen (``in view``: both handles wholly in the image; ``out of view``: a handle at least partly
    outside); and the health failures of episodes that picked the bottom seal. None where no line records
    its picks."""
    if not any("picks" in e for e in episodes):
        return None
    out: dict[str, Any] = {k: dict.fromkeys(HELD_CLASSES, 0) for k in ("all", "in view", "out of view")}
    for e in episodes:
        for p in e.get("picks", []):
            view = "in view" if p["handles_in_view"] == 2 else "out of view"
            for held in p["held"]:
                out["all"][held] += 1
                out[view][held] += 1
    health = [e for e in episodes if not e["success"] and e["failure"].startswith("health")]
    out["health"] = len(health)
    out["health after a bottom pick"] = sum(
        any("bottom" in p["held"] for p in e.get("picks", [])) for e in health
    )
    return out


def summarize(out: Path, rows: tuple[str, ...]) -> dict:
    """Per row and bag group (``trained``, ``grey``), counted from ``eval/<row>.jsonl``: the bags its
    episodes ran; (successes, episodes) of ASR, KSR and FSR; the whole task decomposed into its stages
    (``stood``: the bag stood within the grasp budget; ``lifted|stood``: lifted among those that stood;
    ``knotted|lifted``: knotted among the lifted ones); the failed episodes per stage (``failures``, of the
    whole task; ``knot_failures`` of the knot task) and the mean grasps of the whole-task episodes."""
    table: dict[str, dict] = {}
    for row in rows:
        path = out / "eval" / f"{row}.jsonl"
        eps = [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []
        cell: dict[str, Any] = {}
        for group, bags in (("trained", TRAINED_BAGS), ("grey", (HELD_OUT_BAG,))):
            full = [e for e in eps if e["task"] == "full" and e["bag"] in bags]
            knot = [e for e in eps if e["task"] == "knot" and e["bag"] in bags]
            stood = [e for e in full if e["stood"]]
            lifted = [e for e in full if e["adjusted"]]
            cell[group] = {
                "bags": sorted({e["bag"] for e in full + knot}),
                "ASR": (sum(e["adjusted"] for e in full), len(full)),
                "KSR": (sum(e["success"] for e in knot), len(knot)),
                "FSR": (sum(e["success"] for e in full), len(full)),
                "stood": (len(stood), len(full)),
                "lifted|stood": (sum(e["adjusted"] for e in stood), len(stood)),
                "knotted|lifted": (sum(e["success"] for e in lifted), len(lifted)),
                "failures": failure_counts(full),
                "knot_failures": failure_counts(knot),
                "grasps": float(np.mean([e["grasps"] for e in full])) if full else None,
                "picks": pick_counts(full),
            }
        table[row] = cell
    return table


def write_report(out: Path, rows: tuple[str, ...], stages: Stages) -> str:
    """Write ``table1.md``, ``table1.json`` and ``fig7_progress.png``; returns the Markdown table."""
    table = summarize(out, rows)
    lines = ["| metric | bags | " + " | ".join(rows) + " |", "|---|---|" + "---|" * len(rows)]
    paper_labels = {"trained": ", ".join(TRAINED_BAGS), "grey": f"{HELD_OUT_BAG} (unlearned)"}
    for metric in ("ASR", "KSR", "FSR"):
        for group in ("trained", "grey"):
            ran = sorted({b for r in rows for b in table[r][group]["bags"]})
            cells = [rate_text(*table[r][group][metric]) for r in rows]
            lines.append(f"| {metric} (sim) | {group_label(ran, group)} | " + " | ".join(cells) + " |")
            j = 0 if group == "trained" else 1
            paper = [rate_text(*PAPER[metric][r][j]) if r in PAPER[metric] else "-" for r in rows]
            lines.append(f"| {metric} (paper, real) | {paper_labels[group]} | " + " | ".join(paper) + " |")
    lines.append("")
    lines.append("Each rate: (successes/episodes) [Wilson 95 % interval, in percent].")
    lines += ["", *stage_table(table, rows)]
    picks = pick_table(table, rows)
    if picks:
        lines += ["", *picks]
    text = "\n".join(lines)
    (out / "table1.md").write_text(text + "\n")
    (out / "table1.json").write_text(
        json.dumps({"sim": table, "paper": PAPER, "stages": stages.data}, indent=2)
    )
    fig7(out)
    return text


def stage_table(table: dict, rows: tuple[str, ...]) -> list[str]:
    """The whole task decomposed per row and group (Markdown lines): each stage's rate given the one
    before, and the failed episodes counted by the stage they failed in."""
    lines = [
        "Whole task by stage, and where episodes failed (whole task; knot task after '/'):",
        "",
        "| row | bags | stood | lifted given stood | knotted given lifted | failures |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        for group in ("trained", "grey"):
            c = table[r][group]
            if not c["FSR"][1] and not c["KSR"][1]:
                continue
            fails = [f"{k} {c['failures'][k]}" + (f"/{c['knot_failures'][k]}" if c["KSR"][1] else "")
                     for k in FAILURE_STAGES if c["failures"][k] or c["knot_failures"][k]]  # fmt: skip
            stages = [rate_text(*c[k]) for k in ("stood", "lifted|stood", "knotted|lifted")]
            lines.append(f"| {r} | {group_label(c['bags'], group)} | " + " | ".join(stages)
                         + f" | {', '.join(fails) or 'none'} |")  # fmt: skip
    return lines


def pick_table(table: dict, rows: tuple[str, ...]) -> list[str]:
    """What the whole task's grasps held, per row and group whose lines record their picks (Markdown
    lines, empty where none do): every grasp by class, and the grasps chosen while a handle was out of
    C_right's view against those chosen with both in view."""
    lines = []
    for r in rows:
        for group in ("trained", "grey"):
            c = table[r][group]["picks"]
            if c is None:
                continue

            def cls(split: str, c: dict = c) -> str:
                n = sum(c[split].values())
                return f"{n}: " + ", ".join(f"{k} {c[split][k]}" for k in HELD_CLASSES)

            bags = group_label(table[r][group]["bags"], group)
            lines.append(f"| {r} | {bags} | {cls('all')} | {cls('in view')} | {cls('out of view')} | "
                         f"{c['health after a bottom pick']}/{c['health']} |")  # fmt: skip
    if not lines:
        return []
    head = [
        "What the whole task's grasps held (one per arm; in view: both handles wholly inside C_right's image "
        "when the pick was chosen):",
        "",
        "| row | bags | grasps | both handles in view | a handle out of view "
        "| health failures after a bottom grasp |",
        "|---|---|---|---|---|---|",
    ]
    return head + lines


def fig7(out: Path) -> None:
    """G's task progress per grasp step of the IIM episodes: progress = P(p2) / 2 + P(end), 0 at an
    ordinary pick, 1 at the end."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = out / "eval" / "IIM.jsonl"
    if not path.exists():
        return
    series = []
    for line in path.read_text().splitlines():
        e = json.loads(line)
        if e["task"] == "full" and e["progress"]:
            series.append([p[1] / 2 + p[2] for p in e["progress"]])
    if not series:
        return
    n = max(len(s) for s in series)
    m = np.full((len(series), n), np.nan)
    for i, s in enumerate(series):
        m[i, : len(s)] = s
    mean, std = np.nanmean(m, axis=0), np.nanstd(m, axis=0)
    x = np.arange(1, n + 1)
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(x, mean, "o-", label=f"mean of {len(series)} episodes")
    ax.fill_between(x, mean - std, mean + std, alpha=0.25, label="± 1 std")
    ax.set_xlabel("decision step")
    ax.set_ylabel("task progress P(p2)/2 + P(end)")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(loc="lower right")
    ax.set_title(f"Fig. 7: G's task progress over IIM's whole-task episodes (n={len(series)})", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "fig7_progress.png", dpi=120)
    plt.close(fig)
