"""Tables of a sweep folder: evaluation (Tables 2-3 style) and planning success.

:func:`sweep_tables` reads the finished cells of a sweep folder (their ``cell.json``, their
``eval.json`` and ``plan.json``) and writes, into ``OUT/tables/`` by default:

* ``evaluation.{md,csv,png}``: one row per task x model x variant with, over the seeds, the
  mean ± sample std and the 95% t-interval (``mean ± t(0.975, n - 1) * std / sqrt(n)``,
  scipy; none for one seed) of the autoregressive test MSE, the generalisation MSE (where the
  sweep has ``gen_data``), their ratio per seed, and the gate hits / false alarms against the
  hidden event onsets (GateL0RD; from the generalisation split if there is one, else the test
  split, as the supplement's Table 2 does).
* ``error_by_event.png``: the MSE per step against the time since the first event onset (e.g.
  the Fetch grasp, supplement Fig. 22), per task and split, where the evaluations have it.
* ``comparison.md``: each row against a reference row of its task (``--reference``, a row
  label: ``MODEL`` or ``MODEL-VARIANT``; default the task's GateL0RD row, the one every claim
  of the supplement compares with): the ratio of the mean test / generalisation MSE, the
  two-sided p-value of Welch's t-test on the log MSE of the seeds (scipy; none below two seeds
  a side), and on how many of the seeds both rows share the row's MSE is the higher; only when
  some task has two rows.
* ``cost.md``: what the cells cost, from the seconds their stages recorded (train, evaluate,
  plan): minutes per cell (mean, min-max over seeds), of it training, and the core-hours of each
  row and of the whole folder (each cell runs on one core with one torch thread; the seconds
  are wall time, so they grow when more jobs than cores share the machine), plus the failed
  attempts of the last run (``OUT/failures.json``).
* ``planning.{md,csv,png}``: the ``gatelord table`` planning table (:mod:`jobs.tables`) of
  the cells' ``plan.json`` files, one row per task x model x variant (row ``MODEL`` for the
  variant ``base``, else ``MODEL-VARIANT``); only when some cell planned.

* ``rl.{md,csv}``, ``rl-tests.md``, ``learning-curves-ENV.png``: the tables of the RL cells
  (:mod:`jobs.rl_tables`: frames to a success rate, final and zero-shot success, Mann-Whitney
  tests between cell types, learning curves); only when the folder holds RL cells, which the
  tables above leave out (``cost.md`` has both).

A cell counts when it is finished (``OUT/NAME/cell.json``) and, where ``OUT/sweep.json``
lists it, with the settings hash recorded there (the latest run's): results of settings that
a later run changed but did not redo yet are left out and reported as stale.

Hook for ``gatelord table`` (cli.py): when its single argument is a sweep folder, call
:func:`table_command`::

    def cmd_table(args):
        from jobs.aggregate import is_sweep_folder, table_command

        if len(args.results) == 1 and is_sweep_folder(args.results[0]):
            out = None if args.out == Path("results/planning") else args.out  # default: OUT/tables
            return table_command(args.results[0], out, reference=args.reference)
        ...  # plan JSON files as before
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from jobs.grid import SweepError

__all__ = [
    "Comparison",
    "CostRow",
    "EvalRow",
    "Stat",
    "SweepTables",
    "comparison_markdown",
    "comparison_rows",
    "cost_rows",
    "evaluation_rows",
    "finished_cells",
    "is_sweep_folder",
    "mean_std_ci",
    "sweep_tables",
    "table_command",
]

_METRICS = ("test_mse", "gen_mse", "gen_ratio", "gate_hits", "gate_false_alarms",
            "dims_changed", "gate_openings")
# Columns of the Markdown table shown only where some row has them (newer eval.json files):
# the latent dims that change per sequence (supplement Fig. 17) and the inputs per sequence at
# which a gate opens (Fig. 12b), both under filtering on the gate table's split.
_OPTIONAL = {"dims_changed": ("latent dims changed / seq", ".2f"),
             "gate_openings": ("gate openings / seq", ".2f")}


@dataclass(frozen=True)
class Stat:
    """Mean, sample std and 95% t-interval of one metric over seeds (None where n < 2)."""

    n: int
    mean: float
    std: float | None
    ci95_lo: float | None
    ci95_hi: float | None


def mean_std_ci(values: list[float]) -> Stat | None:
    """The :class:`Stat` of ``values`` (None when empty)."""
    values = [float(v) for v in values if v is not None]
    if not values:
        return None
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return Stat(n, mean, None, None, None)
    from scipy.stats import t

    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    half = float(t.ppf(0.975, n - 1)) * std / math.sqrt(n)
    return Stat(n, mean, std, mean - half, mean + half)


@dataclass(frozen=True)
class EvalRow:
    """One task x model x variant row of the evaluation table."""

    task: str
    model: str
    variant: str
    label: str
    seeds: tuple[int, ...]
    test_mse: Stat | None
    gen_mse: Stat | None
    gate_hits: Stat | None
    gate_false_alarms: Stat | None
    gate_split: str | None
    cells: tuple[str, ...] = field(default=())
    gen_ratio: Stat | None = None
    """Generalisation MSE / test MSE, per seed, over the seeds."""
    dims_changed: Stat | None = None
    """Latent dims whose |h_t - h_0| exceeds 1e-3 in a sequence, mean over sequences."""
    gate_openings: Stat | None = None
    """Inputs per sequence with a gate open (GateL0RD)."""
    by_seed: dict[str, dict[int, float]] = field(default_factory=dict)
    """``test_mse`` / ``gen_mse`` of each seed (what :func:`comparison_rows` tests)."""


@dataclass(frozen=True)
class Comparison:
    """One metric of one evaluation row against the reference row of its task."""

    task: str
    label: str
    reference: str
    metric: str
    """``test_mse`` or ``gen_mse``."""
    ratio: float
    """Mean over the row's seeds / mean over the reference's seeds."""
    p_value: float | None
    """Two-sided Welch's t-test on the log MSE; None below two seeds a side."""
    higher: int
    """Shared seeds on which the row's MSE is above the reference's ..."""
    shared: int
    """... of this many seeds that both rows have."""


@dataclass(frozen=True)
class CostRow:
    """What the finished cells of one task x model x variant cost (stage seconds, 1 core each)."""

    task: str
    model: str
    variant: str
    cells: int
    minutes: tuple[float, ...]
    """Per timed cell (seed order): train + evaluate + plan seconds / 60."""
    train_minutes: tuple[float, ...]

    @property
    def core_hours(self) -> float:
        """Sum over the timed cells."""
        return sum(self.minutes) / 60


def is_sweep_folder(path: str | Path) -> bool:
    """Whether ``path`` is a folder made by ``gatelord sweep`` (``sweep.json`` or cells)."""
    path = Path(path)
    return path.is_dir() and ((path / "sweep.json").is_file() or any(path.glob("*/cell.json")))


def _load_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise SweepError(f"{path}: cannot read ({err})") from None


def finished_cells(folder: str | Path) -> tuple[list[dict[str, Any]], dict[str, list[str]]]:
    """The ``cell.json`` records that count, and ``{"stale": [...], "unfinished": [...]}``."""
    from jobs.cell import read_record

    folder = Path(folder)
    if not folder.is_dir():
        raise SweepError(f"{folder}: no such sweep folder")
    listed: dict[str, Any] = {}
    if (folder / "sweep.json").is_file():
        listed = _load_json(folder / "sweep.json").get("cells") or {}
    records, stale = [], []
    for path in sorted(folder.glob("*/cell.json")):
        record = read_record(path.parent)
        if record is None:
            continue
        entry = listed.get(record["name"])
        if entry is not None and entry.get("hash") != record["hashes"].get("cell"):
            stale.append(record["name"])
            continue
        records.append({**record, "folder": str(path.parent)})
    names = {r["name"] for r in records}
    unfinished = sorted(n for n in listed if n not in names and n not in stale)
    return records, {"stale": stale, "unfinished": unfinished}


def _of_tasks(
    folder: Path,
    records: list[dict[str, Any]],
    excluded: dict[str, list[str]],
    tasks: Sequence[str],
) -> tuple[list[dict[str, Any]], dict[str, list[str]]]:
    """The records and excluded cell names (``TASK-MODEL-VARIANT-sSEED``) of ``tasks`` only."""
    present = sorted({r["task"] for r in records})
    missing = [t for t in tasks if t not in present]
    if missing:
        raise SweepError(
            f"{folder}: no finished cells of task {', '.join(map(repr, missing))}; the finished "
            f"cells here are of: {', '.join(present)}"
        )
    kept = [r for r in records if r["task"] in tasks]
    names = {k: [n for n in v if any(n.startswith(f"{t}-") for t in tasks)]
             for k, v in excluded.items()}
    return kept, names


def _variant_order(folder: Path, records: list[dict[str, Any]]) -> list[str]:
    order: list[str] = []
    if (folder / "sweep.json").is_file():
        order = list(_load_json(folder / "sweep.json").get("variants") or [])
    return list(dict.fromkeys([*order, *(r["variant"] for r in records)]))


def _rows_of(
    records: list[dict[str, Any]], variants: list[str] | None
) -> list[tuple[tuple[str, str, str], list[dict[str, Any]]]]:
    """The records grouped by (task, model, variant), in table order, each group by seed.

    Order: task, then the models as :data:`jobs.tables.MODEL_ORDER`, then ``variants`` (the
    sweep's order; variants it does not list follow in the order met).
    """
    from jobs.tables import MODEL_ORDER

    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for record in records:
        groups.setdefault((record["task"], record["model"], record["variant"]), []).append(record)
    variants = list(dict.fromkeys([*(variants or []), *(k[2] for k in groups)]))

    def order(key: tuple[str, str, str]):
        task, model, variant = key
        rank = MODEL_ORDER.index(model) if model in MODEL_ORDER else len(MODEL_ORDER)
        return task, rank, model, variants.index(variant)

    return [(k, sorted(groups[k], key=lambda r: r["seed"])) for k in sorted(groups, key=order)]


def evaluation_rows(
    records: list[dict[str, Any]], variants: list[str] | None = None
) -> list[EvalRow]:
    """Aggregates the cells' ``eval.json`` over seeds: one row per task x model x variant."""
    rows = []
    for key, cells in _rows_of(records, variants):
        values: dict[str, list[float]] = {m: [] for m in _METRICS}
        by_seed: dict[str, dict[int, float]] = {}
        gate_split = None
        for record in cells:
            result = _load_json(Path(record["folder"]) / "eval.json")
            splits = result.get("splits") or {}
            test, gen = splits.get("test") or {}, splits.get("generalization")
            for metric, scores in (("test_mse", test), ("gen_mse", gen or {})):
                if scores.get("mse") is not None:
                    by_seed.setdefault(metric, {})[record["seed"]] = float(scores["mse"])
            if gen:
                if gen.get("mse") is not None and test.get("mse"):
                    values["gen_ratio"].append(gen["mse"] / test["mse"])
            scored = gen or test
            per_seq = (scored.get("latent") or {}).get("dims_changed_per_sequence")
            values["dims_changed"].append(per_seq)
            values["gate_openings"].append((scored.get("gates") or {}).get("openings_per_sequence"))
            table = (scored.get("gates") or {}).get("table") or {}
            if table.get("hits") is not None:
                values["gate_hits"].append(table["hits"])
                gate_split = "generalization" if gen else "test"
            if table.get("false_alarms") is not None:
                values["gate_false_alarms"].append(table["false_alarms"])
        for metric, per_seed in by_seed.items():  # one cell per seed: the MSE stats come from here
            values[metric] = list(per_seed.values())
        task, model, variant = key
        rows.append(
            EvalRow(
                task=task,
                model=model,
                variant=variant,
                label=cells[0].get("label") or model,
                seeds=tuple(r["seed"] for r in cells),
                gate_split=gate_split,
                cells=tuple(r["name"] for r in cells),
                by_seed=by_seed,
                **{m: mean_std_ci(v) for m, v in values.items()},
            )
        )
    return rows


def rows_against_reference(rows: list, group, reference: str | None):
    """``(group key, row, reference row)`` for every row of each group of two rows or more.

    Args:
        rows: table rows with a ``label``.
        group: the group key of a row (its task, its environment).
        reference: the label of each group's reference row (:func:`_reference_row`).
    """
    for key in dict.fromkeys(group(r) for r in rows):
        grouped = [r for r in rows if group(r) == key]
        if len(grouped) < 2:
            continue
        ref = _reference_row(grouped, reference)
        for row in grouped:
            if row is not ref:
                yield key, row, ref


def _reference_row(task_rows: list[EvalRow], reference: str | None) -> EvalRow:
    """``reference`` (a row label) among one task's rows; default its GateL0RD row."""
    if reference is None:
        gatelord = [r for r in task_rows if r.model == "gatelord"]
        base = [r for r in gatelord if r.label == "gatelord"]
        return (base or gatelord or task_rows)[0]
    for row in task_rows:
        if row.label == reference:
            return row
    labels = ", ".join(r.label for r in task_rows)
    raise SweepError(
        f"--reference {reference!r} is not a row of task {task_rows[0].task!r}; available: {labels}"
    )


def comparison_rows(rows: list[EvalRow], reference: str | None = None) -> list[Comparison]:
    """Each row's test and generalisation MSE against the reference row of its task.

    Args:
        rows: :func:`evaluation_rows`.
        reference: row label (``MODEL``, ``MODEL-VARIANT``) of the reference in every task with
            two rows or more; None: the task's ``gatelord`` row (else its first GateL0RD row,
            else its first row).

    Raises:
        SweepError: ``reference`` is not a row of some task that has several.
    """
    from scipy.stats import ttest_ind

    out = []
    for task, row, ref in rows_against_reference(rows, lambda r: r.task, reference):
        for metric in ("test_mse", "gen_mse"):
            mine, theirs = row.by_seed.get(metric), ref.by_seed.get(metric)
            if not mine or not theirs:
                continue
            p = None
            if len(mine) > 1 and len(theirs) > 1:
                logs = [[math.log(v) for v in d.values()] for d in (mine, theirs)]
                p = float(ttest_ind(*logs, equal_var=False).pvalue)
            shared = sorted(set(mine) & set(theirs))
            higher = sum(mine[s] > theirs[s] for s in shared)
            ratio = getattr(row, metric).mean / getattr(ref, metric).mean
            out.append(Comparison(task, row.label, ref.label, metric, ratio, p, higher,
                                  len(shared)))  # fmt: skip
    return out


def comparison_markdown(comparisons: list[Comparison]) -> str:
    """The comparisons as Markdown, one line per task x row (test and generalisation)."""
    from jobs.tables import format_p

    lines = [
        "| task | row | vs | test MSE / ref | p (Welch, log test MSE) | test MSE higher on seeds "
        "| gen MSE / ref | p (Welch, log gen MSE) | gen MSE higher on seeds |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    rows: dict[tuple[str, str, str], dict[str, Comparison]] = {}
    for c in comparisons:
        rows.setdefault((c.task, c.label, c.reference), {})[c.metric] = c
    for (task, label, ref), by_metric in rows.items():
        cells = []
        for metric in ("test_mse", "gen_mse"):
            c = by_metric.get(metric)
            if c is None:
                cells.append("- | - | -")
                continue
            p = "-" if c.p_value is None else format_p(c.p_value)
            cells.append(f"{c.ratio:.2f} | {p} | {c.higher}/{c.shared}")
        lines.append(f"| {task} | {label} | {ref} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def cost_rows(records: list[dict[str, Any]], variants: list[str] | None = None) -> list[CostRow]:
    """The :class:`CostRow` of each task x model x variant.

    A stage's seconds are those of the attempt that finished it; for training that was resumed
    after a killed attempt, the epochs of every attempt count (``seconds_per_epoch * epochs``
    of its summary, where that is more). Cells without timings (records written before the
    stages kept their seconds) are counted but not timed.
    """
    rows = []
    for key, cells in _rows_of(records, variants):
        minutes, train = [], []
        for record in cells:
            stages = record.get("stages") or {}
            seconds = [(stages.get(s) or {}).get("seconds") for s in ("train", "evaluate", "plan")]
            if seconds[0] is None:
                continue
            fit = stages["train"]
            if fit.get("seconds_per_epoch") and fit.get("epochs"):
                seconds[0] = max(seconds[0], fit["seconds_per_epoch"] * fit["epochs"])
            minutes.append(sum(s for s in seconds if s is not None) / 60)
            train.append(seconds[0] / 60)
        rows.append(CostRow(*key, len(cells), tuple(minutes), tuple(train)))
    return rows


def _cells_text(row_cells: int, timed: int) -> str:
    return str(row_cells) if timed == row_cells else f"{row_cells} ({timed} timed)"


def cost_markdown(rows: list[CostRow], failed: list[dict[str, Any]] | None = None) -> str:
    """The cost table as Markdown, with a total row and a line on the failed attempts."""
    lines = [
        "| task | model | variant | cells | minutes per cell | of it training | core-hours |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        spent, train = "-", "-"
        if r.minutes:
            spent = f"{sum(r.minutes) / len(r.minutes):.1f}"
            if len(r.minutes) > 1:
                spent += f" ({min(r.minutes):.1f}-{max(r.minutes):.1f})"
            train = f"{sum(r.train_minutes) / len(r.train_minutes):.1f}"
        cells = _cells_text(r.cells, len(r.minutes))
        lines.append(
            f"| {r.task} | {r.model} | {r.variant} | {cells} | {spent} | {train} "
            f"| {r.core_hours:.2f} |"
        )
    cells = _cells_text(sum(r.cells for r in rows), sum(len(r.minutes) for r in rows))
    lines.append(f"| all | | | {cells} | | | {sum(r.core_hours for r in rows):.2f} |")
    if failed:
        hours = sum(f.get("seconds") or 0.0 for f in failed) / 3600
        names = ", ".join(f["name"] for f in failed)
        lines += ["", f"failed attempts (failures.json): {len(failed)}, {hours:.2f} core-hours: "
                  f"{names}"]  # fmt: skip
    return "\n".join(lines) + "\n"


def _cell(stat: Stat | None, fmt: str) -> str:
    if stat is None:
        return "-"
    if stat.std is None:
        return f"{stat.mean:{fmt}}"
    return f"{stat.mean:{fmt}} ± {stat.std:{fmt}} [{stat.ci95_lo:{fmt}}, {stat.ci95_hi:{fmt}}]"


def evaluation_markdown(rows: list[EvalRow]) -> str:
    """The evaluation table as Markdown: mean ± std [95% t-interval] over seeds."""
    extra = [m for m in _OPTIONAL if any(getattr(r, m) is not None for r in rows)]
    head = "".join(f" {_OPTIONAL[m][0]} |" for m in extra)
    lines = [
        "| task | model | variant | seeds | test MSE | generalisation MSE | gen / test "
        "| gate hits | gate false alarms |" + head,
        "|---|---|---|---|---|---|---|---|---|" + "---|" * len(extra),
    ]
    for r in rows:
        cells = "".join(f" {_cell(getattr(r, m), _OPTIONAL[m][1])} |" for m in extra)
        lines.append(
            f"| {r.task} | {r.model} | {r.variant} | {len(r.seeds)} | {_cell(r.test_mse, '.2e')} "
            f"| {_cell(r.gen_mse, '.2e')} | {_cell(r.gen_ratio, '.2f')} "
            f"| {_cell(r.gate_hits, '.3f')} | {_cell(r.gate_false_alarms, '.3f')} |" + cells
        )
    return "\n".join(lines) + "\n"


def evaluation_csv(rows: list[EvalRow]) -> str:
    """The evaluation table as CSV: per metric ``_mean, _std, _ci95_lo, _ci95_hi, _n``."""
    header = ["task", "model", "variant", "label", "seeds", "gate_split"]
    header += [f"{m}_{k}" for m in _METRICS for k in ("mean", "std", "ci95_lo", "ci95_hi", "n")]
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(header)
    for r in rows:
        line: list[Any] = [r.task, r.model, r.variant, r.label, " ".join(map(str, r.seeds))]
        line.append(r.gate_split or "")
        for m in _METRICS:
            stat = getattr(r, m)
            parts = (
                (None,) * 5
                if stat is None
                else (stat.mean, stat.std, stat.ci95_lo, stat.ci95_hi, stat.n)
            )
            line.extend("" if v is None else v for v in parts)
        writer.writerow(line)
    return buf.getvalue()


def evaluation_plot(rows: list[EvalRow], path: str | Path) -> Path:
    """Test and generalisation MSE per row (log scale, 95% intervals), one panel per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jobs.tables import save_figure

    tasks = list(dict.fromkeys(r.task for r in rows))
    fig, axes = plt.subplots(
        1, len(tasks), figsize=(max(4.5, 0.9 * len(rows) + 2) * len(tasks), 3.8), squeeze=False
    )
    for ax, task in zip(axes[0], tasks, strict=True):
        sub = [r for r in rows if r.task == task]
        x = list(range(len(sub)))
        for offset, metric, name, color in (
            (-0.2, "test_mse", "test", "#4a7ebb"),
            (0.2, "gen_mse", "generalisation", "#d9822b"),
        ):
            stats = [getattr(r, metric) for r in sub]
            if all(s is None for s in stats):
                continue
            means = [s.mean if s else float("nan") for s in stats]
            lo = [s.mean - s.ci95_lo if s and s.ci95_lo is not None else 0.0 for s in stats]
            hi = [s.ci95_hi - s.mean if s and s.ci95_hi is not None else 0.0 for s in stats]
            ax.bar(
                [i + offset for i in x],
                means,
                width=0.4,
                yerr=[lo, hi],
                capsize=3,
                color=color,
                label=name,
            )
        ax.set_xticks(x, [r.label for r in sub], rotation=30, ha="right")
        ax.set_yscale("log")
        ax.set_ylabel("autoregressive MSE")
        ax.set_title(task)
        ax.legend(fontsize=8)
    return save_figure(fig, path)


def error_by_event_plot(records: list[dict[str, Any]], path: str | Path) -> Path | None:
    """MSE per step against the time since the first hidden event (e.g. the Fetch grasp).

    One panel per task and split, one curve per row label (mean over seeds, shaded: std), from
    the cells' ``eval.json`` ``mse_by_event_offset``; None (nothing written) if no cell has it.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jobs.tables import save_figure

    curves: dict[tuple[str, str], dict[str, list[dict[int, float]]]] = {}
    event = None
    for record in records:
        result = _load_json(Path(record["folder"]) / "eval.json")
        for split, scores in (result.get("splits") or {}).items():
            by = scores.get("mse_by_event_offset")
            if not by:
                continue
            event = result.get("event") or event
            label = record.get("label") or record["model"]
            per_label = curves.setdefault((record["task"], split), {})
            per_label.setdefault(label, []).append(dict(zip(by["offsets"], by["mse"], strict=True)))
    if not curves:
        return None
    fig, axes = plt.subplots(1, len(curves), figsize=(4.6 * len(curves), 3.6), squeeze=False)
    for ax, ((task, split), per_label) in zip(axes[0], curves.items(), strict=True):
        for label, seeds in per_label.items():
            offsets = sorted(set().union(*seeds))
            values = [[s[o] for s in seeds if o in s] for o in offsets]
            mean = [sum(v) / len(v) for v in values]
            std = [math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else 0.0
                   for v, m in zip(values, mean, strict=True)]
            (line,) = ax.plot(offsets, mean, label=f"{label} ({len(seeds)})")
            ax.fill_between(offsets, [max(m - d, 1e-12) for m, d in zip(mean, std, strict=True)],
                            [m + d for m, d in zip(mean, std, strict=True)],
                            color=line.get_color(), alpha=0.2)
        ax.axvline(0, color="grey", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_xlabel(f"input t - first {event or 'event'} onset")
        ax.set_ylabel("autoregressive MSE")
        ax.set_title(f"{task}, {split}")
        ax.legend(fontsize=7)
    return save_figure(fig, path)


@dataclass
class SweepTables:
    """What :func:`sweep_tables` made."""

    markdown: str
    """All tables as one Markdown text (what ``gatelord table`` prints)."""
    written: dict[str, Path]
    """``eval_md``, ``eval_csv``, ``eval_png``, ``event_png`` (where evaluations have an error
    per time since the event), ``compare_md`` (where a task has two rows), ``plan_md``,
    ``plan_csv``, ``plan_png``, ``cost_md``."""
    eval_rows: list[EvalRow]
    plan_rows: list[Any]
    """:class:`jobs.tables.Row` per task x model x variant that planned."""
    excluded: dict[str, list[str]]
    """Cell names left out: ``stale`` (other settings than the latest run) and ``unfinished``."""
    cost_rows: list[CostRow] = field(default_factory=list)
    comparisons: list[Comparison] = field(default_factory=list)
    rl_rows: list[Any] = field(default_factory=list)
    """:class:`jobs.rl_tables.RLRow` per environment x cell type x variant of the RL cells."""
    rl_tests: list[Any] = field(default_factory=list)
    """:class:`jobs.rl_tables.RLTest` s between the RL rows of each environment."""


def sweep_tables(
    folder: str | Path,
    out_dir: str | Path | None = None,
    *,
    with_plot: bool = True,
    reference: str | None = None,
    tasks: Sequence[str] | None = None,
    success_rate: float = 0.9,
) -> SweepTables:
    """Writes the evaluation and planning tables of a sweep folder (module docstring).

    Args:
        folder: the sweep folder (``gatelord sweep --out``).
        out_dir: where to write (default ``FOLDER/tables``).
        with_plot: also write the PNGs.
        reference: row label (``MODEL``, ``MODEL-VARIANT``) every other row of its task is
            compared with: in ``comparison.md`` (default: the task's GateL0RD row; see
            :func:`comparison_rows`) and in the planning table (Fisher exact test, see
            :func:`jobs.tables.add_significance`; default: the task's best row).
        tasks: only the cells of these tasks (every table, the cost and the notes); e.g. one
            table per task of a sweep whose tasks were run on different machines.
        success_rate: RL cells: the training success rate whose frames to reach the RL table
            reports and tests (:mod:`jobs.rl_tables`).

    Raises:
        SweepError: if the folder holds no finished cell (of ``tasks``, where given).
    """
    folder = Path(folder)
    records, excluded = finished_cells(folder)
    if not records:
        raise SweepError(
            f"{folder}: no finished sweep cells (OUT/NAME/cell.json); run `gatelord sweep` first"
        )
    if tasks:
        records, excluded = _of_tasks(folder, records, excluded, tasks)
    out = folder / "tables" if out_dir is None else Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    variants = _variant_order(folder, records)
    rl_records = [r for r in records if r.get("cell_kind") == "rl"]
    world = [r for r in records if r.get("cell_kind") != "rl"]
    text, written, rows, plan_rows, comparisons = [], {}, [], [], []
    if world:
        text, written, rows, plan_rows, comparisons = _world_model_tables(
            world, out, variants, with_plot=with_plot, reference=reference)
    rl = None
    if rl_records:
        from jobs.rl_tables import rl_tables

        rl = rl_tables(rl_records, out, rate=success_rate, reference=reference,
                       with_plot=with_plot, variants=variants)
        written.update(rl.written)
        text += ["\n" if text else "", rl.markdown]
    from jobs.sweep import _FAILURES_FILE

    costs = cost_rows(records, variants)
    failures = folder / _FAILURES_FILE
    failed = _load_json(failures).get("failed") if failures.is_file() else None
    cost_md = cost_markdown(costs, failed)
    written["cost_md"] = out / "cost.md"
    written["cost_md"].write_text(cost_md)
    notes = []
    if excluded["stale"]:
        notes.append(f"left out (settings changed, not redone yet): {', '.join(excluded['stale'])}")
    if excluded["unfinished"]:
        notes.append(f"not finished: {', '.join(excluded['unfinished'])}")
    text += ["\n## Cost (stage seconds of the cells, one core each)\n", cost_md]
    if notes:
        text.append("\n" + "\n".join(f"- {n}" for n in notes) + "\n")
    return SweepTables("".join(text), written, rows, plan_rows, excluded, costs, comparisons,
                       rl_rows=rl.rows if rl else [], rl_tests=rl.tests if rl else [])


def _world_model_tables(
    records: list[dict[str, Any]],
    out: Path,
    variants: list[str],
    *,
    with_plot: bool,
    reference: str | None,
) -> tuple[list[str], dict[str, Path], list[EvalRow], list[Any], list[Comparison]]:
    """The evaluation, comparison and planning tables of the world-model cells' ``records``.

    Returns:
        The Markdown parts, the files written, the evaluation rows, the planning rows and the
        comparisons.
    """
    from jobs.tables import aggregate, load_results, plot, to_csv, to_markdown

    rows = evaluation_rows(records, variants)
    written = {"eval_md": out / "evaluation.md", "eval_csv": out / "evaluation.csv"}
    eval_md = evaluation_markdown(rows)
    written["eval_md"].write_text(eval_md)
    written["eval_csv"].write_text(evaluation_csv(rows))
    if with_plot:
        written["eval_png"] = evaluation_plot(rows, out / "evaluation.png")
        by_event = error_by_event_plot(records, out / "error_by_event.png")
        if by_event is not None:
            written["event_png"] = by_event
    comparisons = comparison_rows(rows, reference)
    compare_md = comparison_markdown(comparisons) if comparisons else ""
    if comparisons:
        written["compare_md"] = out / "comparison.md"
        written["compare_md"].write_text(compare_md)
    text = [
        f"## Evaluation ({len(records)} cells; mean ± std [95% t-interval] over seeds)\n",
        eval_md,
    ]
    if comparisons:
        text += [
            "\n## Against the reference row (Welch's t-test on the log MSE over seeds)\n",
            compare_md,
        ]
    plan_paths = [Path(r["folder"]) / "plan.json" for r in records if "plan" in r.get("stages", {})]
    plan_rows: list[Any] = []
    if plan_paths:
        results = load_results(plan_paths)
        plan_rows = aggregate(results, reference=reference)
        written["plan_md"], written["plan_csv"] = out / "planning.md", out / "planning.csv"
        plan_md = to_markdown(plan_rows)
        written["plan_md"].write_text(plan_md)
        written["plan_csv"].write_text(to_csv(plan_rows))
        if with_plot:
            written["plan_png"] = plot(plan_rows, out / "planning.png")
        text += ["\n## Planning (success rate over seeds; pooled 95% Wilson interval)\n", plan_md]
    return text, written, rows, plan_rows, comparisons


def table_command(
    folder: str | Path,
    out_dir: str | Path | None = None,
    *,
    with_plot: bool = True,
    reference: str | None = None,
    tasks: Sequence[str] | None = None,
    success_rate: float = 0.9,
) -> int:
    """``gatelord table SWEEP_FOLDER``: writes the tables, prints the Markdown, returns 0."""
    tables = sweep_tables(folder, out_dir, with_plot=with_plot, reference=reference, tasks=tasks,
                          success_rate=success_rate)
    sys.stdout.write(tables.markdown)
    for path in tables.written.values():
        print(f"wrote {path}", file=sys.stderr)
    return 0
