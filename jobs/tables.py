"""Success-rate tables from ``gatelord plan`` results (``gatelord table RESULTS.json...``).

Results are grouped by (task, model); each file is one seed (one run of ``plan``). A row holds
the success rate as mean +/- std over seeds, a 95% Wilson interval over all pooled episodes,
the number of seeds and episodes, the mean planning time per step, and the p-value of a
two-sided Fisher exact test of its pooled successes/failures against a reference row of the
same task (by default the task's row with the highest pooled success rate).
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from scipy.stats import fisher_exact

from planner import wilson_interval

MODEL_ORDER = ("oracle", "gatelord", "gru", "lstm", "elman", "crnn", "random")


@dataclass(frozen=True)
class Row:
    """One (task, model) line of the table.

    ``successes`` counts the pooled successful episodes (of ``episodes``). ``reference`` names
    the row of the same task this one is tested against and ``p_value`` is the two-sided
    Fisher exact p-value of the two rows' pooled successes/failures; both are ``None`` on the
    reference row itself.
    """

    task: str
    model: str
    planner: str
    seeds: int
    episodes: int
    successes: int
    success_mean: float
    success_std: float
    ci95_lo: float
    ci95_hi: float
    ms_per_step: float | None
    reference: str | None = None
    p_value: float | None = None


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


def aggregate(results: list[dict[str, Any]], reference: str | None = None) -> list[Row]:
    """Group results by (task, label, planner), aggregate over seeds and test significance.

    The label is the one given to ``gatelord plan --label`` (files without one: the model).
    ``reference`` is passed to :func:`add_significance`.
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
        rows.append(
            Row(
                *key,
                seeds=len(runs),
                episodes=n,
                successes=wins,
                success_mean=mean,
                success_std=std,
                ci95_lo=lo,
                ci95_hi=hi,
                ms_per_step=sum(ms) / len(ms) if ms else None,
            )
        )
    return add_significance(rows, reference)


def fisher_p(wins_a: int, n_a: int, wins_b: int, n_b: int) -> float:
    """Two-sided Fisher exact p-value of ``wins_a``/``n_a`` against ``wins_b``/``n_b``."""
    table = [[wins_a, n_a - wins_a], [wins_b, n_b - wins_b]]
    return float(fisher_exact(table, alternative="two-sided").pvalue)


def _row_label(row: Row, rows: list[Row]) -> str:
    """The row's model label, with ``/planner`` where the label alone is ambiguous."""
    same = [r for r in rows if r.task == row.task and r.model == row.model]
    return row.model if len(same) == 1 else f"{row.model}/{row.planner}"


def _pick_reference(task_rows: list[Row], reference: str | None) -> Row:
    """The reference row of one task: ``reference`` (a model label) or the best row."""
    if reference is None:
        # highest pooled success rate; ties go to the row listed first
        return max(task_rows, key=lambda r: r.successes / r.episodes if r.episodes else -1.0)
    exact = [r for r in task_rows if f"{r.model}/{r.planner}" == reference]
    matches = exact or [r for r in task_rows if r.model == reference]
    labels = ", ".join(_row_label(r, task_rows) for r in task_rows)
    task = task_rows[0].task
    if not matches:
        raise ValueError(
            f"--reference {reference!r} is not a model of task {task!r}; available: {labels}"
        )
    if len(matches) > 1:
        raise ValueError(
            f"--reference {reference!r} is ambiguous in task {task!r} (several planners); "
            f"use one of: {labels}"
        )
    return matches[0]


def add_significance(rows: list[Row], reference: str | None = None) -> list[Row]:
    """Test each row against a reference row of its task (two-sided Fisher exact test).

    Args:
        rows: aggregated rows (any number of tasks).
        reference: model label (as in the table's model column; ``label/planner`` where one
            label has rows for several planners) of the reference row in every task; ``None``:
            per task, the row with the highest pooled success rate.

    Returns:
        The rows in the same order, with ``reference`` and ``p_value`` filled in (``None`` on
        the reference row itself).

    Raises:
        ValueError: ``reference`` is not (or not uniquely) a row of some task.
    """
    refs: dict[str, Row] = {}
    for task in dict.fromkeys(r.task for r in rows):
        refs[task] = _pick_reference([r for r in rows if r.task == task], reference)
    out = []
    for r in rows:
        ref = refs[r.task]
        if r is ref:
            out.append(replace(r, reference=None, p_value=None))
        else:
            p = fisher_p(r.successes, r.episodes, ref.successes, ref.episodes)
            out.append(replace(r, reference=_row_label(ref, rows), p_value=p))
    return out


def format_p(p: float | None) -> str:
    """A p-value for Markdown: 3 significant digits, ``<1e-4`` below that, ``ref`` for None."""
    if p is None:
        return "ref"
    if p < 1e-4:
        return "<1e-4"
    return f"{p:#.3g}"


def to_markdown(rows: list[Row]) -> str:
    """A Markdown table of the rows."""
    lines = [
        "| task | model | planner | success rate (mean ± std over seeds) | 95% CI (pooled) "
        "| p (Fisher, vs ref) | seeds x episodes | ms / step |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ms = f"{r.ms_per_step:.1f}" if r.ms_per_step is not None else "-"
        lines.append(
            f"| {r.task} | {r.model} | {r.planner} | {r.success_mean:.2f} ± {r.success_std:.2f} "
            f"| [{r.ci95_lo:.2f}, {r.ci95_hi:.2f}] | {_p_cell(r)} "
            f"| {r.seeds} x {r.episodes // r.seeds} | {ms} |"
        )
    return "\n".join(lines) + "\n"


def _p_cell(row: Row) -> str:
    """Markdown cell of the p-value column: ``ref`` or ``p (vs REFERENCE)``."""
    if row.p_value is None:
        return "ref"
    return f"{format_p(row.p_value)} (vs {row.reference})"


def to_csv(rows: list[Row]) -> str:
    """CSV text of the rows (one header line)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(asdict(rows[0]).keys()) if rows else ["task"])
    writer.writeheader()
    for r in rows:
        writer.writerow(asdict(r))
    return buf.getvalue()


def save_figure(fig: Any, path: str | Path) -> Path:
    """Lays out a pyplot figure, writes it as PNG (folders made as needed) and closes it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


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
    return save_figure(fig, path)


def write_tables(
    result_paths: list[str | Path],
    out_prefix: str | Path,
    with_plot: bool = False,
    reference: str | None = None,
) -> dict[str, Path]:
    """Aggregate results files and write ``PREFIX.md``, ``PREFIX.csv`` (and ``PREFIX.png``).

    ``reference`` picks the row every other row of a task is tested against (see
    :func:`add_significance`; default: the task's best row).
    """
    rows = aggregate(load_results(result_paths), reference=reference)
    prefix = Path(out_prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    written = {"md": prefix.with_suffix(".md"), "csv": prefix.with_suffix(".csv")}
    written["md"].write_text(to_markdown(rows))
    written["csv"].write_text(to_csv(rows))
    if with_plot:
        written["png"] = plot(rows, prefix.with_suffix(".png"))
    return written
