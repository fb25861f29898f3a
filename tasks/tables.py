"""Success-rate tables from ``gatelord plan`` results (``gatelord table RESULTS.json...``).

Results are grouped by (task, model); each file is one seed (one run of ``plan``). A row holds
the success rate as mean +/- std over seeds, a 95% Wilson interval over all pooled episodes,
the number of seeds and episodes, and the mean planning time per step.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from planner import wilson_interval

MODEL_ORDER = ("oracle", "gatelord", "gru", "lstm", "elman", "crnn", "random")


@dataclass(frozen=True)
class Row:
    """One (task, model) line of the table."""

    task: str
    model: str
    planner: str
    seeds: int
    episodes: int
    success_mean: float
    success_std: float
    ci95_lo: float
    ci95_hi: float
    ms_per_step: float | None


def load_results(paths: list[str | Path]) -> list[dict[str, Any]]:
    """Read results files; a file that is not a ``plan`` results JSON names itself."""
    out = []
    for path in paths:
        try:
            data = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ValueError(f"{path}: no such results file") from None
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not a JSON file ({err})") from None
        missing = [k for k in ("task", "model", "episodes", "success_rate") if k not in data]
        if data.get("kind") != "plan" or missing:
            raise ValueError(f"{path}: not a `gatelord plan` results file (missing {missing})")
        out.append(data)
    return out


def aggregate(results: list[dict[str, Any]]) -> list[Row]:
    """Group results by (task, label, planner) and aggregate over seeds.

    The label is the one given to ``gatelord plan --label`` (files without one: the model).
    """
    groups: dict[tuple[str, str, str], list[dict]] = {}
    for r in results:
        label = r.get("label") or r["model"]
        groups.setdefault((r["task"], label, r.get("planner", "icem")), []).append(r)

    def order(key):
        task, model, planner = key
        base = model.split("-")[0]  # "gatelord-paper" sorts with "gatelord"
        rank = MODEL_ORDER.index(base) if base in MODEL_ORDER else len(MODEL_ORDER)
        return task, rank, model, planner

    rows = []
    for key in sorted(groups, key=order):
        runs = groups[key]
        rates = [r["success_rate"] for r in runs]
        mean = sum(rates) / len(rates)
        std = (
            math.sqrt(sum((x - mean) ** 2 for x in rates) / (len(rates) - 1))
            if len(rates) > 1
            else 0.0
        )
        wins = sum(int(e["success"]) for r in runs for e in r["episodes"])
        n = sum(len(r["episodes"]) for r in runs)
        lo, hi = wilson_interval(wins, n)
        ms = [r["ms_per_step"] for r in runs if r.get("ms_per_step") is not None]
        rows.append(Row(*key, len(runs), n, mean, std, lo, hi, sum(ms) / len(ms) if ms else None))
    return rows


def to_markdown(rows: list[Row]) -> str:
    """A Markdown table of the rows."""
    lines = [
        "| task | model | planner | success rate (mean ± std over seeds) | 95% CI (pooled) "
        "| seeds x episodes | ms / step |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ms = f"{r.ms_per_step:.1f}" if r.ms_per_step is not None else "-"
        lines.append(
            f"| {r.task} | {r.model} | {r.planner} | {r.success_mean:.2f} ± {r.success_std:.2f} "
            f"| [{r.ci95_lo:.2f}, {r.ci95_hi:.2f}] | {r.seeds} x {r.episodes // r.seeds} | {ms} |"
        )
    return "\n".join(lines) + "\n"


def to_csv(rows: list[Row]) -> str:
    """CSV text of the rows (one header line)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(asdict(rows[0]).keys()) if rows else ["task"])
    writer.writeheader()
    for r in rows:
        writer.writerow(asdict(r))
    return buf.getvalue()


def plot(rows: list[Row], path: str | Path) -> Path:
    """Bar chart of success rates per task and model with 95% intervals, saved as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r.task for r in rows})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.5), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        sub = [r for r in rows if r.task == task]
        labels = [
            r.model if r.planner in ("icem", "random") else f"{r.model}/{r.planner}" for r in sub
        ]
        means = [r.success_mean for r in sub]
        err = [
            [m - r.ci95_lo for m, r in zip(means, sub, strict=True)],
            [r.ci95_hi - m for m, r in zip(means, sub, strict=True)],
        ]
        ax.bar(labels, means, yerr=err, capsize=4, color="#4a7ebb")
        ax.set_ylim(0, 1.05)
        ax.set_title(task)
        ax.set_ylabel("success rate")
        ax.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_tables(
    result_paths: list[str | Path], out_prefix: str | Path, with_plot: bool = False
) -> dict[str, Path]:
    """Aggregate results files and write ``PREFIX.md``, ``PREFIX.csv`` (and ``PREFIX.png``)."""
    rows = aggregate(load_results(result_paths))
    prefix = Path(out_prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    written = {"md": prefix.with_suffix(".md"), "csv": prefix.with_suffix(".csv")}
    written["md"].write_text(to_markdown(rows))
    written["csv"].write_text(to_csv(rows))
    if with_plot:
        written["png"] = plot(rows, prefix.with_suffix(".png"))
    return written
