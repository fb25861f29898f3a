"""``gatelord sweep``: a grid of train -> evaluate -> plan cells, locally or on Ray.

A grid is tasks x model types x seeds x named variants (:mod:`jobs.grid`); each cell trains a
world model, scores it and, with ``plan_episodes`` > 0, plans with it, into
``OUT/TASK-MODEL-VARIANT-sSEED/`` (layout and resume rules: :mod:`jobs.cell`), calling the same
jobs as the command line (:mod:`jobs.training`, :mod:`jobs.evaluation`, :mod:`jobs.planning`).
A grid of environments x cell types x seeds x variants holds RL cells instead, which train and
evaluate PPO agents (:mod:`jobs.rl_sweep`, :mod:`jobs.rl`) in the same way.
:func:`run_sweep` runs the cells in-process one after another (``local``) or as Ray core tasks
(``ray``: one CPU and one torch thread each, retried when a worker dies); errors a cell raises
are logged, counted as failed and listed at the end, not retried. Ctrl-C and SIGTERM cancel the
tasks and end the run with 130 / 143; a rerun of the same grid resumes it.

``OUT`` is locked while a sweep runs (:class:`core.locks.FolderLock`), so a second sweep on it
is refused. ``reuse`` folders are searched for cells finished there with the same settings
hashes, which are copied in before the run. The TOML format, the setting keys and cluster use
are documented in docs/sweeps.md.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from core.locks import FolderLock
from jobs.grid import (
    Cell,
    SweepError,
    SweepSpec,
    expand_grid,
)

logger = logging.getLogger("gatelord.sweep")

__all__ = [
    "SweepResult",
    "default_backend",
    "format_summary",
    "run_sweep",
    "sweep_command",
]

Runner = Callable[[Cell, Path], dict[str, Any]]
_SWEEP_FILE = "sweep.json"
_FAILURES_FILE = "failures.json"


def default_backend() -> str:
    """``"ray"`` when Ray is installed, else ``"local"``."""
    return "ray" if importlib.util.find_spec("ray") is not None else "local"


@dataclass
class SweepResult:
    """What :func:`run_sweep` did: outcomes of the cells it ran (see :func:`jobs.cell.run_cell`)."""

    total: int
    """Cells in the grid."""
    skipped: list[str] = field(default_factory=list)
    """Names of the cells that were done before (not run)."""
    done: list[dict[str, Any]] = field(default_factory=list)
    """Outcomes of the cells finished in this run."""
    failed: list[dict[str, Any]] = field(default_factory=list)
    """Outcomes of the failed cells (``error``, ``log``)."""
    interrupted: bool = False
    """Ctrl-C or SIGTERM stopped the run; the cells left resume on a rerun."""
    stopped_by: str = ""
    """What stopped an interrupted run: ``"Ctrl-C"`` or ``"SIGTERM"``."""
    reused: dict[str, int] = field(default_factory=dict)
    """Cells copied from other sweep folders (``reuse``) before the run, per folder; they
    are among the ``skipped`` ones."""
    seconds: float = 0.0
    """Wall time of the run."""


# --- backends -------------------------------------------------------------------------------
def _ray_entry(runner: Runner, cell: Cell, out: str) -> dict[str, Any]:
    """Ray task body: one torch thread, then the runner."""
    import torch

    torch.set_num_threads(1)
    return runner(cell, Path(out))


class _LocalBackend:
    """Runs the cells in this process, one per :meth:`wait`."""

    capacity = 1

    def __init__(self, runner: Runner, out: Path, on_progress: Callable[..., None] | None):
        self.runner, self.out, self.on_progress = runner, out, on_progress
        self.queue: list[Cell] = []

    def submit(self, cell: Cell) -> None:
        self.queue.append(cell)

    def pending(self) -> int:
        return len(self.queue)

    def running(self) -> int:
        return min(1, len(self.queue))

    def wait(self, timeout: float) -> list[tuple[Cell, dict[str, Any]]]:
        cell = self.queue.pop(0)
        if self.on_progress is None:
            return [(cell, self.runner(cell, self.out))]
        self.on_progress(cell, "start", {})
        report = self.on_progress

        def on_progress(stage: str, info: dict[str, Any]) -> None:
            report(cell, stage, info)

        return [(cell, self.runner(cell, self.out, on_progress=on_progress))]

    def cancel(self) -> None:
        self.queue.clear()

    def close(self) -> None:
        pass


class _RayBackend:
    """Runs the cells as Ray core tasks (one CPU each) on a local or a joined cluster."""

    def __init__(self, runner: Runner, out: Path, workers: int, address: str | None, retries: int):
        from core.cluster import start_ray

        try:
            self.started = start_ray(workers, address)
        except ConnectionError as err:
            raise SweepError(f"--address {address}: cannot join the Ray cluster ({err})") from None
        import ray

        self.ray, self.runner, self.out = ray, runner, str(out)
        self.capacity = max(1, int(ray.cluster_resources().get("CPU", workers)))
        self.task = ray.remote(num_cpus=1, max_retries=retries)(_ray_entry)
        self.refs: dict[Any, Cell] = {}

    def submit(self, cell: Cell) -> None:
        self.refs[self.task.remote(self.runner, cell, self.out)] = cell

    def pending(self) -> int:
        return len(self.refs)

    def running(self) -> int:
        return min(self.capacity, len(self.refs))

    def wait(self, timeout: float) -> list[tuple[Cell, dict[str, Any]]]:
        ready, _ = self.ray.wait(list(self.refs), num_returns=len(self.refs), timeout=timeout)
        done = []
        for ref in ready:
            cell = self.refs.pop(ref)
            try:
                outcome = self.ray.get(ref)
            except self.ray.exceptions.RayError as err:
                text = " ".join(str(err).split())
                outcome = {
                    "name": cell.name,
                    "status": "failed",
                    "error": f"{type(err).__name__}: {text}"[:500],
                }
            done.append((cell, outcome))
        return done

    def cancel(self) -> None:
        for ref in self.refs:
            self.ray.cancel(ref, force=True)
        self.refs.clear()

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()


# --- the driver -----------------------------------------------------------------------------
class SweepTerminated(KeyboardInterrupt):
    """SIGTERM reached the sweep: it stops as after Ctrl-C (a cell's ``KeyboardInterrupt`` path)."""


@dataclass
class _StopState:
    """What :func:`_sigterm_stops_cleanly` saw and what the driver is doing."""

    sigterm: bool = False
    """A SIGTERM came (``ray.wait`` re-raises its exception as a plain ``KeyboardInterrupt``,
    so this, not the exception type, tells it from Ctrl-C)."""
    cleaning_up: bool = False
    """Set when the clean-up starts: a SIGTERM then is logged and ignored, so that the Ray
    tasks are still cancelled and Ray shut down."""


@contextlib.contextmanager
def _sigterm_stops_cleanly():
    """Turns the first SIGTERM into :class:`SweepTerminated`; yields the :class:`_StopState`.

    Installed after ``ray.init``, whose own handler exits at once without cancelling the tasks;
    the previous handler comes back at the end. A no-op outside the main thread (signals go
    there only).
    """
    state = _StopState()
    if threading.current_thread() is not threading.main_thread():
        yield state
        return

    def on_sigterm(signum: int, frame: Any) -> None:
        if state.sigterm or state.cleaning_up:
            logger.warning("SIGTERM while stopping: ignored (SIGKILL stops at once)")
            return
        state.sigterm = True
        raise SweepTerminated("SIGTERM")

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        yield state
    finally:
        signal.signal(signal.SIGTERM, previous)


def _update_sweep_record(out: Path, cells: list[Cell], source: str) -> None:
    """``OUT/sweep.json``: every cell ever run here with its current settings hash."""
    from core.files import read_json, write_json

    path = out / _SWEEP_FILE
    record = read_json(path) or {}
    known = record.get("cells") if isinstance(record.get("cells"), dict) else {}
    for cell in cells:
        known[cell.name] = {**cell.to_dict(), "hash": cell.hashes()["cell"]}
    record = {
        "schema_version": 1,
        "kind": "sweep",
        "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "source": source,
        "variants": list(dict.fromkeys([*record.get("variants", []), *(c.variant for c in cells)])),
        "cells": known,
    }
    write_json(path, record)


def run_sweep(
    cells: list[Cell],
    out: str | Path,
    *,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    retries: int = 2,
    runner: Runner | None = None,
    show_progress: bool | None = None,
    source: str = "",
    reuse: Sequence[str | Path] = (),
) -> SweepResult:
    """Runs every cell that is not done, skips the done ones; never raises for a cell.

    The sweep folder is locked while this runs (:class:`~core.locks.FolderLock`, ``OUT/.lock``):
    a second sweep on it is refused with :class:`~core.locks.FolderLocked`.

    Args:
        cells: the grid (:func:`jobs.grid.expand_grid`).
        out: the sweep folder (created).
        backend: ``"local"`` (in this process, one after another) or ``"ray"``.
        workers: Ray CPUs of a local cluster (default: all cores).
        address: join this Ray cluster instead of starting one.
        retries: Ray ``max_retries`` of a cell whose worker dies.
        runner: ``runner(cell, out) -> outcome``, default :func:`jobs.cell.run_cell`; must be
            importable by Ray workers (tests pass wrappers that kill their worker).
        show_progress: tqdm bar on stderr (default: when stderr is a terminal).
        source: where the grid came from, recorded in ``OUT/sweep.json``.
        reuse: other sweep folders: a cell not done here but done there with the same
            settings hashes is copied in first (:func:`jobs.cell.reuse_cell`) and skipped.

    Returns:
        The :class:`SweepResult`; ``interrupted`` after Ctrl-C or SIGTERM (``stopped_by``
        says which; Ray tasks cancelled, a Ray started here shut down). Failures are also
        written to ``OUT/failures.json``.

    Raises:
        SweepError: bad backend options, a missing reuse folder, or a Ray cluster that cannot
            be joined.
        FolderLocked: another sweep is running on ``out``.
    """
    if backend not in ("local", "ray"):
        raise SweepError(f"--backend must be 'local' or 'ray', got {backend!r}")
    if backend == "local" and (address or (workers or 1) > 1):
        raise SweepError("--workers > 1 and --address need --backend ray")
    if workers is not None and workers < 1:
        raise SweepError(f"--workers must be >= 1, got {workers}")
    cell_names = [c.name for c in cells]
    if len(set(cell_names)) != len(cell_names):
        raise SweepError("the grid holds a cell twice (variants with the same name?)")
    out = Path(out).expanduser().resolve()
    sources = [Path(s).expanduser().resolve() for s in reuse]
    for folder in sources:
        if not folder.is_dir():
            raise SweepError(f"--reuse {folder}: no such sweep folder")
    out.mkdir(parents=True, exist_ok=True)
    with FolderLock(out, "gatelord sweep"):
        return _run_locked(
            cells, out, backend=backend, workers=workers, address=address, retries=retries,
            runner=runner, show_progress=show_progress, source=source,
            sources=[s for s in sources if s != out],
        )  # fmt: skip


def _reuse(cells: list[Cell], out: Path, sources: list[Path], result: SweepResult) -> None:
    """Copies the cells done in one of ``sources`` but not in ``out`` (``result.reused``)."""
    from jobs.cell import cell_status, reusable, reuse_cell

    for cell in cells:
        if not sources or cell_status(cell, out) == "done":
            continue
        source = reusable(cell, sources)
        if source is not None and reuse_cell(cell, out, source):
            result.reused[str(source)] = result.reused.get(str(source), 0) + 1
    for source, n in result.reused.items():
        logger.info("%d cells reused from %s", n, source)


def _run_locked(
    cells: list[Cell],
    out: Path,
    *,
    backend: str,
    workers: int | None,
    address: str | None,
    retries: int,
    runner: Runner | None,
    show_progress: bool | None,
    source: str,
    sources: list[Path],
) -> SweepResult:
    """:func:`run_sweep` once ``out`` is locked."""
    from tqdm import tqdm

    from core.files import write_json
    from jobs.cell import cell_status, log_path, run_cell

    runner = runner or run_cell
    start = time.perf_counter()
    result = SweepResult(total=len(cells))
    _reuse(cells, out, sources, result)
    todo, resumed = [], []
    for cell in cells:
        status = cell_status(cell, out)
        if status == "done":
            result.skipped.append(cell.name)
        else:  # cells an earlier run left partial go first: their work is half done
            (resumed if status == "partial" else todo).append(cell)
    todo = resumed + todo
    _update_sweep_record(out, cells, source)
    if result.skipped:
        logger.info("%d of %d cells are done already: skipped", len(result.skipped), len(cells))
    show = sys.stderr.isatty() if show_progress is None else show_progress
    bar = tqdm(total=len(todo), desc="sweep", unit="cell", disable=not show, file=sys.stderr)

    runner_state = {"running": 0}

    def on_progress(cell: Cell, stage: str, info: dict[str, Any]) -> None:
        where = f"epoch {info['epoch']}/{info['epochs']}" if "epoch" in info else stage
        if "budget" in info:  # an RL cell's training
            where = f"frames {info['frames']}/{info['budget']}"
        bar.set_postfix_str(f"{_counts(result, runner_state)} | {cell.name} {where}")

    def record(cell: Cell, outcome: dict[str, Any]) -> None:
        outcome.setdefault("log", str(log_path(out, cell)))
        if outcome.get("status") == "failed":
            result.failed.append(outcome)
            message = f"cell {cell.name} failed: {outcome.get('error')} (log {outcome['log']})"
            if show:
                bar.write(message, file=sys.stderr)
            else:
                logger.warning(message)
        else:
            result.done.append(outcome)
            if not show:
                logger.info(
                    "cell %s %s in %.1f s (%d/%d)",
                    cell.name,
                    outcome.get("status"),
                    outcome.get("seconds", 0.0),
                    len(result.done) + len(result.failed),
                    len(todo),
                )
        bar.update(1)

    if backend == "ray" and todo:
        executor: Any = _RayBackend(runner, out, workers or os.cpu_count() or 1, address, retries)
    else:
        executor = _LocalBackend(runner, out, on_progress if runner is run_cell else None)
    with _sigterm_stops_cleanly() as stop:
        try:
            for cell in todo:
                executor.submit(cell)
            runner_state["running"] = executor.running()
            bar.set_postfix_str(_counts(result, runner_state))
            while executor.pending():
                for cell, outcome in executor.wait(timeout=1.0):
                    record(cell, outcome)
                runner_state["running"] = executor.running()
                bar.set_postfix_str(_counts(result, runner_state))
        except KeyboardInterrupt:
            result.interrupted = True
            result.stopped_by = "SIGTERM" if stop.sigterm else "Ctrl-C"
        finally:
            stop.cleaning_up = True
            if result.interrupted:
                executor.cancel()
            executor.close()
            bar.close()
            result.seconds = time.perf_counter() - start
    with contextlib.suppress(OSError):
        (out / ".partial").rmdir()  # only when empty
    failures = out / _FAILURES_FILE
    if result.failed:
        write_json(failures, {"failed": result.failed})
    else:
        failures.unlink(missing_ok=True)
    return result


def _counts(result: SweepResult, state: dict[str, int]) -> str:
    return (
        f"done {len(result.done)}, running {state['running']}, failed {len(result.failed)}, "
        f"skipped {len(result.skipped)}"
    )


def format_summary(result: SweepResult, out: str | Path) -> str:
    """A few lines: counts, wall time, and every failed cell with its error and log."""
    lines = [
        f"sweep {out}: {result.total} cells, {len(result.skipped)} done before, "
        f"{len(result.done)} finished now, {len(result.failed)} failed in {result.seconds:.1f} s"
    ]
    lines.extend(f"{n} cells reused from {source}" for source, n in result.reused.items())
    retried = [o for o in result.done if (o.get("attempt") or 1) > 1]
    if retried:
        lines.append(
            "resumed after an earlier attempt: "
            + ", ".join(f"{o['name']} (attempt {o['attempt']})" for o in retried)
        )
    if result.interrupted:
        left = result.total - len(result.skipped) - len(result.done) - len(result.failed)
        by = f" by {result.stopped_by}" if result.stopped_by else ""
        lines.append(f"interrupted{by}: {left} cells left; rerun the same command to resume them")
    if result.failed:
        lines.append(f"failed cells (also in {Path(out) / _FAILURES_FILE}):")
        lines.extend(
            f"  {o['name']}: {o.get('error')}\n    log: {o.get('log')}" for o in result.failed
        )
    return "\n".join(lines)


# --- the command ---------------------------------------------------------------------------
def sweep_command(spec: SweepSpec, *, dry_run: bool = False, tables: bool = True) -> int:
    """``gatelord sweep`` on a grid: runs it and prints the summary (and the tables).

    Args:
        spec: the grid and its run options (``spec.run``: backend, workers, address, retries).
        dry_run: only list the cells and their state (done/stale/partial/new).
        tables: write and print ``OUT/tables`` at the end (unless interrupted).

    Returns:
        The exit code: 0 all done, 1 some failed, 130 after Ctrl-C, 143 after SIGTERM.

    Raises:
        SweepError: no sweep folder, or a bad grid or backend option.
    """
    if not spec.out:
        raise SweepError("no sweep folder: pass --out DIR (or [grid] out = ... in the TOML file)")
    cells = expand_grid(spec)
    out = Path(spec.out)
    run = spec.run
    if dry_run:
        from jobs.cell import cell_status

        states = [(cell, cell_status(cell, out)) for cell in cells]
        for cell, state in states:
            print(f"{state:8s} {cell.name}")
        counts = {s: sum(st == s for _, st in states) for s in ("done", "stale", "partial", "new")}
        print(f"{len(cells)} cells: " + ", ".join(f"{n} {s}" for s, n in counts.items()))
        if run.get("reuse"):
            from jobs.cell import reusable

            sources = [Path(s) for s in run["reuse"]]
            n = sum(st != "done" and reusable(c, sources) is not None for c, st in states)
            print(f"{n} of them would be reused from {', '.join(map(str, sources))}")
        return 0
    backend = run.get("backend") or default_backend()
    workers, address = run.get("workers"), run.get("address")
    with FolderLock(out, "gatelord sweep"):  # held until the tables are written too
        result = run_sweep(
            cells,
            out,
            backend=backend,
            workers=workers,
            address=address,
            retries=2 if run.get("retries") is None else int(run["retries"]),
            source=spec.source,
            reuse=run.get("reuse") or (),
        )
        print(format_summary(result, out))
        if tables and not result.interrupted:
            _write_tables(out)
    if result.interrupted:
        return 143 if result.stopped_by == "SIGTERM" else 130
    return 1 if result.failed else 0


def _write_tables(out: Path) -> None:
    """Writes and prints ``OUT/tables`` (a warning if the folder has nothing to tabulate)."""
    from jobs.aggregate import sweep_tables

    try:
        written = sweep_tables(out)
    except SweepError as err:
        logger.warning("no tables: %s", err)
        return
    print(written.markdown, end="")
    for path in written.written.values():
        logger.info("wrote %s", path)
