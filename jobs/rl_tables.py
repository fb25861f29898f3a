"""Tables of the RL cells of a sweep folder (``gatelord table SWEEP_FOLDER``).

Read from each finished RL cell's ``log.json`` (one row per PPO update, with the success rate
and mean return over the last 100 training episodes) and ``eval.json``, one row per
environment x cell type x variant, over the seeds:

* frames to success: the frames of the first update at which the success rate over the last
  ``WINDOW`` (100) training episodes is at least ``rate`` (default 0.9), with the window full;
  a run that never gets there is *censored* at the frames it trained for (its budget). The
  table shows how many runs reached it and the median over the seeds with the censored runs
  at their budget (``> X`` where that median is only a lower bound: when at most half of the
  runs reached it, the true median lies beyond the budget of a censored run);
* final success and mean reward: the last update's values (last 100 training episodes);
* evaluation success (``eval_episodes`` episodes of the final policy on its environment) and
  zero-shot success on each other environment the cells were evaluated on;
  each mean ± sample std over the seeds;
* tests between cell types: every row of an environment against its reference row (the
  ``gatelord`` row unless ``reference`` names another label), two-sided Mann-Whitney U tests
  (scipy) over the seeds on the frames to success (censored runs at their budget, so a run
  that never reached the rate counts as slower than every run that did) and on the final
  success. ``U`` is the row's: the pairs (row seed, reference seed) in which the row's value
  is the larger, ties counted one half;
* learning curves per environment (:func:`jobs.rl.learning_curves`: success rate and mean
  reward against frames, mean ± std over the seeds of each row), with a second row of panels
  for the zero-shot success rate and mean reward against the training frames where the cells
  evaluated zero-shot during training (``zero_shot_every``).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from jobs.aggregate import Stat, _load_json, _rows_of, mean_std_ci, rows_against_reference
from jobs.grid import SweepError

__all__ = [
    "RATE",
    "WINDOW",
    "RLRow",
    "RLRun",
    "RLTest",
    "frames_to_success",
    "mann_whitney",
    "rl_rows",
    "rl_tables",
    "rl_tests",
]

RATE = 0.9
"""Default success rate whose frames to reach the table reports."""
WINDOW = 100
"""Training episodes the logged success rate averages over (:class:`jobs.rl.RLTrainJob`)."""


def frames_to_success(history: list[dict[str, Any]], rate: float = RATE,
                      window: int = WINDOW) -> int | None:
    """Frames of the first update whose success rate over the last ``window`` episodes >= rate.

    Args:
        history: ``log.json`` rows (``frames``, ``success``, ``episodes``: the episodes the
            success rate is over).
        rate: the success rate to reach.
        window: an update counts once this many episodes are behind the rate (so one early
            lucky episode does not).

    Returns:
        The frames, None when no update reached it (a censored run).
    """
    for row in history:
        success = row.get("success")
        if (row.get("episodes") or 0) >= window and success is not None and success >= rate:
            return int(row["frames"])
    return None


@dataclass(frozen=True)
class RLRun:
    """One finished RL cell (one seed) as the tables see it."""

    name: str
    seed: int
    folder: str
    frames: int
    """Frames trained (the last update's)."""
    to_success: int | None
    """Frames to reach the rate; None: never reached (censored at ``frames``)."""
    final_success: float | None
    final_return: float | None
    eval_success: float | None = None
    """Success rate of the final policy on its training environment (evaluation stage)."""
    zero_shot: dict[str, float] = field(default_factory=dict)
    """Environment id -> success rate of the final policy there (zero-shot)."""

    @property
    def censored_frames(self) -> int:
        """Frames to success with a censored run at its budget (what the test ranks)."""
        return self.frames if self.to_success is None else self.to_success


@dataclass(frozen=True)
class RLRow:
    """One environment x cell type x variant row, over its seeds."""

    env: str
    model: str
    variant: str
    label: str
    rate: float
    runs: tuple[RLRun, ...]
    final_success: Stat | None
    final_return: Stat | None
    eval_success: Stat | None
    zero_shot: dict[str, Stat] = field(default_factory=dict)

    @property
    def task(self) -> str:
        """The environment (the name the sweep tables give a row's first column)."""
        return self.env

    @property
    def seeds(self) -> tuple[int, ...]:
        """The rows' seeds, in order."""
        return tuple(r.seed for r in self.runs)

    @property
    def reached(self) -> int:
        """Runs that reached the rate."""
        return sum(r.to_success is not None for r in self.runs)

    @property
    def budget(self) -> int:
        """The most frames a run of the row trained for."""
        return max(r.frames for r in self.runs)

    @property
    def median_frames(self) -> tuple[float, bool]:
        """Median frames to success (censored runs at their budget) and whether it is exact.

        It is exact when more than half the runs reached the rate, else a lower bound.
        """
        values = sorted(r.censored_frames for r in self.runs)
        n = len(values)
        median = values[n // 2] if n % 2 else (values[n // 2 - 1] + values[n // 2]) / 2
        return float(median), 2 * self.reached > n


def _run_of(record: dict[str, Any], rate: float) -> RLRun:
    from jobs.rl_sweep import read_log

    folder = Path(record["folder"])
    history = read_log(folder)["history"]
    if not history:
        raise SweepError(f"{folder}: the training log has no updates")
    last = history[-1]
    eval_success, zero_shot = None, {}
    if "evaluate" in (record.get("stages") or {}):
        evaluations = _load_json(folder / "eval.json").get("evaluations") or {}
        for env, result in evaluations.items():
            if env == record["env"]:
                eval_success = result["success_rate"]
            else:
                zero_shot[env] = result["success_rate"]

    def number(value: Any) -> float | None:
        return None if value is None or math.isnan(value) else float(value)

    return RLRun(name=record["name"], seed=record["seed"], folder=str(folder),
                 frames=int(last["frames"]), to_success=frames_to_success(history, rate),
                 final_success=number(last.get("success")),
                 final_return=number(last.get("return")), eval_success=eval_success,
                 zero_shot=zero_shot)  # fmt: skip


def rl_rows(records: list[dict[str, Any]], rate: float = RATE,
            variants: list[str] | None = None) -> list[RLRow]:
    """The rows of the finished RL cells' records (``cell.json`` with ``folder``)."""
    rows = []
    for (env, model, variant), cells in _rows_of(records, variants):
        runs = tuple(_run_of(record, rate) for record in cells)
        envs = list(dict.fromkeys(e for r in runs for e in r.zero_shot))
        rows.append(RLRow(
            env=env, model=model, variant=variant, label=cells[0].get("label") or model,
            rate=rate, runs=runs,
            final_success=mean_std_ci([r.final_success for r in runs]),
            final_return=mean_std_ci([r.final_return for r in runs]),
            eval_success=mean_std_ci([r.eval_success for r in runs]),
            zero_shot={e: mean_std_ci([r.zero_shot.get(e) for r in runs]) for e in envs},
        ))  # fmt: skip
    return rows


def mann_whitney(x: list[float], y: list[float]) -> tuple[float, float]:
    """Two-sided Mann-Whitney U test of ``x`` against ``y`` (scipy's default method).

    Returns:
        ``(U, p)``, U of ``x``: the pairs (x_i, y_j) with x_i > y_j, ties counted one half.
    """
    from scipy.stats import mannwhitneyu

    result = mannwhitneyu(x, y, alternative="two-sided")
    return float(result.statistic), float(result.pvalue)


@dataclass(frozen=True)
class RLTest:
    """One metric of one row against the reference row of its environment."""

    env: str
    label: str
    reference: str
    metric: str
    """``frames_to_success`` (censored runs at their budget) or ``final_success``."""
    n: int
    n_reference: int
    u: float
    """The row's U (see :func:`mann_whitney`)."""
    p_value: float


def rl_tests(rows: list[RLRow], reference: str | None = None) -> list[RLTest]:
    """Each row against its environment's reference row (default: the ``gatelord`` row).

    Raises:
        SweepError: ``reference`` is not a row of some environment that has several.
    """
    out = []
    for env, row, ref in rows_against_reference(rows, lambda r: r.env, reference):
        for metric in ("frames_to_success", "final_success"):
            if metric == "frames_to_success":
                mine = [r.censored_frames for r in row.runs]
                theirs = [r.censored_frames for r in ref.runs]
            else:
                mine = [r.final_success for r in row.runs if r.final_success is not None]
                theirs = [r.final_success for r in ref.runs if r.final_success is not None]
            if not mine or not theirs:
                continue
            u, p = mann_whitney(mine, theirs)
            out.append(RLTest(env, row.label, ref.label, metric, len(mine), len(theirs),
                              u, p))  # fmt: skip
    return out


def _short(env: str) -> str:
    return env.removeprefix("MiniGrid-")


def _stat(stat: Stat | None, fmt: str = ".2f") -> str:
    if stat is None:
        return "-"
    return f"{stat.mean:{fmt}}" if stat.std is None else f"{stat.mean:{fmt}} ± {stat.std:{fmt}}"


def _frames_text(row: RLRow) -> str:
    median, exact = row.median_frames
    return f"{median:,.0f}" if exact else f"> {median:,.0f}"


def rl_markdown(rows: list[RLRow]) -> str:
    """The RL table as Markdown (success values: mean ± std over seeds)."""
    rate = rows[0].rate if rows else RATE
    lines = [
        f"| env | cell | variant | seeds | frames trained | reached {rate:g} | frames to {rate:g} "
        "(median) | final success | final mean reward | eval success | zero-shot success |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        zero = "; ".join(f"{_short(e)}: {_stat(s)}" for e, s in r.zero_shot.items()) or "-"
        lines.append(
            f"| {_short(r.env)} | {r.model} | {r.variant} | {len(r.runs)} | {r.budget:,} "
            f"| {r.reached}/{len(r.runs)} | {_frames_text(r)} | {_stat(r.final_success)} "
            f"| {_stat(r.final_return, '.3f')} | {_stat(r.eval_success)} | {zero} |"
        )
    return "\n".join(lines) + "\n"


def rl_tests_markdown(tests: list[RLTest]) -> str:
    """The tests as Markdown: per row and reference, U and p of each metric."""
    from jobs.tables import format_p

    lines = [
        "| env | row | reference | seeds | frames to success: U, p | final success: U, p |",
        "|---|---|---|---|---|---|",
    ]
    grouped: dict[tuple[str, str, str], dict[str, RLTest]] = {}
    for t in tests:
        grouped.setdefault((t.env, t.label, t.reference), {})[t.metric] = t
    for (env, label, ref), by_metric in grouped.items():
        first = next(iter(by_metric.values()))
        cells = []
        for metric in ("frames_to_success", "final_success"):
            t = by_metric.get(metric)
            cells.append("-" if t is None else f"{t.u:g}, {format_p(t.p_value)}")
        lines.append(f"| {_short(env)} | {label} | {ref} | {first.n} vs {first.n_reference} | "
                     + " | ".join(cells) + " |")  # fmt: skip
    return "\n".join(lines) + "\n"


def rl_csv(rows: list[RLRow]) -> str:
    """The RL table as CSV, with every seed's frames to success (empty: not reached)."""
    header = ["env", "model", "variant", "label", "seeds", "rate", "reached", "runs",
              "frames_trained", "frames_to_success_median", "median_exact",
              "frames_to_success_by_seed"]  # fmt: skip
    for m in ("final_success", "final_return", "eval_success"):
        header += [f"{m}_mean", f"{m}_std"]
    header += ["zero_shot_env", "zero_shot_success_mean", "zero_shot_success_std"]
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(header)
    for r in rows:
        median, exact = r.median_frames
        by_seed = " ".join(f"{run.seed}:{'' if run.to_success is None else run.to_success}"
                           for run in r.runs)  # fmt: skip
        line: list[Any] = [r.env, r.model, r.variant, r.label, " ".join(map(str, r.seeds)),
                           r.rate, r.reached, len(r.runs), r.budget, median, exact, by_seed]
        for stat in (r.final_success, r.final_return, r.eval_success):
            line += ["", ""] if stat is None else [stat.mean, "" if stat.std is None else stat.std]
        envs = list(r.zero_shot) or [None]
        for env in envs:  # one line per zero-shot environment (or one without)
            stat = r.zero_shot.get(env) if env else None
            extra = ["", "", ""] if stat is None else [env, stat.mean,
                                                       "" if stat.std is None else stat.std]
            writer.writerow(line + extra)
    return buf.getvalue()


def rl_curves(rows: list[RLRow], out: Path) -> dict[str, Path]:
    """One learning-curve PNG per environment, ``out/learning-curves-ENV.png``.

    The zero-shot curves of the cells that evaluated zero-shot during training are drawn in
    the extra panels of :func:`jobs.rl.plot_learning_curves`.
    """
    from jobs.rl import learning_curves, plot_learning_curves

    written = {}
    for env in dict.fromkeys(r.env for r in rows):
        curves = {}
        for row in (r for r in rows if r.env == env):
            for curve in learning_curves([Path(run.folder) for run in row.runs]).values():
                curves[f"{_short(env)} {row.label}"] = curve
        written[env] = plot_learning_curves(curves, out / f"learning-curves-{env}.png")
    return written


@dataclass
class RLTables:
    """What :func:`rl_tables` made."""

    markdown: str
    written: dict[str, Path]
    rows: list[RLRow]
    tests: list[RLTest]


def rl_tables(records: list[dict[str, Any]], out: Path, *, rate: float = RATE,
              reference: str | None = None, with_plot: bool = True,
              variants: list[str] | None = None) -> RLTables:
    """Writes the tables and the learning curves of the RL cells' ``records`` into ``out``.

    The files: ``rl.md``, ``rl.csv``, ``rl-tests.md`` (where an environment has two rows or
    more) and ``learning-curves-ENV.png`` per environment (``with_plot``).

    Raises:
        SweepError: a rate outside (0, 1], a cell without its training log, or a reference
            that is not a row of an environment with several.
    """
    if not 0 < rate <= 1:
        raise SweepError(f"--success-rate must be in (0, 1], got {rate}")
    rows = rl_rows(records, rate, variants)
    tests = rl_tests(rows, reference)
    written = {"rl_md": out / "rl.md", "rl_csv": out / "rl.csv"}
    table = rl_markdown(rows)
    written["rl_md"].write_text(table)
    written["rl_csv"].write_text(rl_csv(rows))
    text = [f"## Reinforcement learning ({len(records)} cells; success rates over the last "
            f"{WINDOW} training episodes, mean ± std over seeds)\n", table]  # fmt: skip
    if tests:
        tests_md = rl_tests_markdown(tests)
        written["rl_tests_md"] = out / "rl-tests.md"
        written["rl_tests_md"].write_text(tests_md)
        text += [f"\n## Between cell types (two-sided Mann-Whitney U over seeds; frames to "
                 f"{rate:g} with the runs that never reached it at their budget)\n", tests_md]
    if with_plot:
        for env, path in rl_curves(rows, out).items():
            written[f"rl_curves {env}"] = path
    return RLTables("".join(text), written, rows, tests)
