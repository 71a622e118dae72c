"""Table 1's stage 6: the table (``table1.md`` / ``table1.json``) beside the paper's real-robot numbers, and
Fig. 7 (G's task progress over the grasp steps of the IIM episodes)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from iim_experiments.table1.stages import HELD_OUT_BAG, TRAINED_BAGS, Stages

# Table 1 of the paper (real robot): (successes, attempts) on the three trained bags and on grey.
PAPER = {
    "ASR": {"DI": ((2, 60), (1, 20)), "RP": ((8, 60), (2, 20)), "VBE-S": ((42, 60), (8, 20)),
            "VBE-T": ((39, 60), (6, 20)), "IIM": ((53, 60), (16, 20))},
    "KSR": {"HKT": ((25, 60), (8, 20)), "IIM": ((59, 60), (18, 20))},
    "FSR": {"DI": ((2, 60), (0, 20)), "RP": ((8, 60), (2, 20)), "VBE-S": ((42, 60), (6, 20)),
            "VBE-T": ((38, 60), (5, 20)), "HKT": ((23, 60), (5, 20)), "IIM": ((52, 60), (16, 20))},
}  # fmt: skip


def _pct(k: int, n: int) -> str:
    return "-" if n == 0 else f"{100 * k / n:.1f}% ({k}/{n})"


def summarize(out: Path, rows: tuple[str, ...]) -> dict:
    """Per row and bag group (``trained``, ``grey``): (successes, episodes) of ASR, KSR and FSR and the
    mean grasps of the whole-task episodes, counted from ``eval/<row>.jsonl``."""
    table: dict[str, dict] = {}
    for row in rows:
        path = out / "eval" / f"{row}.jsonl"
        eps = [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []
        cell: dict[str, Any] = {}
        for group, bags in (("trained", TRAINED_BAGS), ("grey", (HELD_OUT_BAG,))):
            full = [e for e in eps if e["task"] == "full" and e["bag"] in bags]
            knot = [e for e in eps if e["task"] == "knot" and e["bag"] in bags]
            cell[group] = {
                "ASR": (sum(e["adjusted"] for e in full), len(full)),
                "KSR": (sum(e["success"] for e in knot), len(knot)),
                "FSR": (sum(e["success"] for e in full), len(full)),
                "grasps": float(np.mean([e["grasps"] for e in full])) if full else None,
            }
        table[row] = cell
    return table


def write_report(out: Path, rows: tuple[str, ...], stages: Stages) -> str:
    """Write ``table1.md``, ``table1.json`` and ``fig7_progress.png``; returns the Markdown table."""
    table = summarize(out, rows)
    lines = ["| metric | bags | " + " | ".join(rows) + " |", "|---|---|" + "---|" * len(rows)]
    for metric in ("ASR", "KSR", "FSR"):
        for group, label in (("trained", "red, black, white"), ("grey", "grey (unlearned)")):
            cells = [_pct(*table[r][group][metric]) for r in rows]
            lines.append(f"| {metric} (sim) | {label} | " + " | ".join(cells) + " |")
            j = 0 if group == "trained" else 1
            paper = [_pct(*PAPER[metric][r][j]) if r in PAPER[metric] else "-" for r in rows]
            lines.append(f"| {metric} (paper, real) | {label} | " + " | ".join(paper) + " |")
    text = "\n".join(lines)
    (out / "table1.md").write_text(text + "\n")
    (out / "table1.json").write_text(
        json.dumps({"sim": table, "paper": PAPER, "stages": stages.data}, indent=2)
    )
    fig7(out)
    return text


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
    fig.tight_layout()
    fig.savefig(out / "fig7_progress.png", dpi=120)
    plt.close(fig)
