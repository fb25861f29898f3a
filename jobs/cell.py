"""One sweep cell: train -> evaluate -> (plan) into its own folder, resumable and crash-safe.

Folder layout under the sweep folder ``OUT`` (``NAME`` = ``TASK-MODEL-VARIANT-sSEED``)::

    OUT/NAME/cell.json          done-record: settings, stage hashes, file SHA-256s, timings,
                                scores; a folder OUT/NAME exists only complete (see below)
    OUT/NAME/model.pt           best-validation checkpoint (``gatelord train --out``)
    OUT/NAME/metrics.jsonl      training history
    OUT/NAME/eval.json          ``gatelord evaluate --json`` output (test, generalization)
    OUT/NAME/plan.json          ``gatelord plan --json`` output (when plan_episodes > 0)
    OUT/.partial/NAME/          the cell while it runs: the same files as they are made,
                                ``stages.json`` (finished stages) and the training resume
                                file ``model.state.pt``
    OUT/logs/NAME.log           the cell's log, every attempt appended under a header line

An RL cell (:class:`jobs.rl_sweep.RLCell`, ``NAME`` = ``ENV-MODEL-VARIANT-sSEED``) has the
stages of :mod:`jobs.rl_sweep` instead: ``policy.pt`` and ``log.json`` (train; ``policy.pt``
is also what an interrupted training resumes from) and ``eval.json`` (evaluate), under the same
rules.

Rules:

* A cell is *done* when ``OUT/NAME/cell.json`` has the cell's current settings hash and every
  file it lists exists with its recorded SHA-256; a done cell is skipped.
* Everything is made in ``OUT/.partial/NAME``; ``cell.json`` is written last (atomically) and
  the folder is then renamed to ``OUT/NAME`` (an older ``OUT/NAME`` is moved away first), so
  a killed process never leaves a folder that counts as done.
* A rerun continues ``OUT/.partial/NAME``: finished stages whose hash still matches are kept,
  an interrupted training resumes from its resume file (bit for bit, see
  :func:`world_models.train.train`). A partial folder for other training settings is wiped.
* A cell whose settings changed (``cell.json`` with another hash) is redone stage by stage: a
  stage whose own hash is unchanged and whose files check out is copied from the old folder
  (e.g. raising ``plan_episodes`` plans again but keeps the trained model and its
  evaluation); an evaluation or plan is only reused on top of the very model file it used.
* A folder ``OUT/NAME`` without ``cell.json``, or with a file missing or changed, is redone
  the same way.

One sweep at a time per output folder (two drivers would share partial folders): the sweep
holds the folder's lock, :class:`core.locks.FolderLock`. :func:`reuse_cell` copies a cell that
is done in another sweep folder (same hashes) in as a done cell.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import socket
import time
import traceback
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from core.files import file_sha256, publish_folder, read_json, write_json
from jobs.grid import Cell

logger = logging.getLogger(__name__)

__all__ = [
    "CELL_FILE",
    "STAGE_FILES",
    "cell_dir",
    "cell_status",
    "log_path",
    "partial_dir",
    "read_record",
    "reusable",
    "reuse_cell",
    "run_cell",
]

CELL_FILE = "cell.json"
SCHEMA_VERSION = 1
STAGE_FILES = {
    "train": ("model.pt", "metrics.jsonl"),
    "evaluate": ("eval.json",),
    "plan": ("plan.json",),
}
_STAGES_FILE = "stages.json"
_LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def cell_dir(out: str | Path, cell: Cell) -> Path:
    """The finished cell's folder ``OUT/NAME``."""
    return Path(out) / cell.name


def partial_dir(out: str | Path, cell: Cell) -> Path:
    """The folder a cell is made in, ``OUT/.partial/NAME``."""
    return Path(out) / ".partial" / cell.name


def log_path(out: str | Path, cell: Cell) -> Path:
    """The cell's log file ``OUT/logs/NAME.log``."""
    return Path(out) / "logs" / f"{cell.name}.log"


def read_record(folder: str | Path) -> dict[str, Any] | None:
    """The ``cell.json`` of a cell folder, None if missing or unreadable."""
    record = read_json(Path(folder) / CELL_FILE)
    if record is None or record.get("kind") != "sweep-cell" or "hashes" not in record:
        return None
    return record


def _stage_ok(folder: Path, stage: dict[str, Any] | None, expected: str | None) -> bool:
    """Whether a stage record has the expected hash and all its files check out."""
    if not stage or expected is None or stage.get("hash") != expected:
        return False
    files = stage.get("files") or {}
    return bool(files) and all(
        (folder / name).is_file() and file_sha256(folder / name) == sha
        for name, sha in files.items()
    )


def _is_done(folder: Path, hashes: dict[str, str | None]) -> bool:
    record = read_record(folder)
    if record is None or record["hashes"].get("cell") != hashes["cell"]:
        return False
    stages = record.get("stages", {})
    return all(
        _stage_ok(folder, stages.get(name), expected)
        for name, expected in hashes.items()
        if name != "cell" and expected is not None
    )


def _stages_of(cell: Cell) -> tuple[dict[str, tuple[str, ...]], dict[str, Callable], Callable]:
    """The stages of ``cell``'s kind: their files, their functions (in order), the summary.

    The summary function makes the ``cell.json`` summary of the stage records.
    """
    if getattr(cell, "kind", None) == "rl":
        from jobs import rl_sweep

        return rl_sweep.STAGE_FILES, rl_sweep.STAGES, rl_sweep.summary
    return STAGE_FILES, {"train": _train, "evaluate": _evaluate, "plan": _plan}, _summary


def cell_status(cell: Cell, out: str | Path) -> str:
    """The cell's state in the sweep folder ``out``.

    Returns:
        ``"done"`` (skipped on a run), ``"stale"`` (finished with other settings),
        ``"partial"`` (an attempt's files or a damaged result: redone) or ``"new"``.
    """
    hashes = cell.hashes()
    final = cell_dir(out, cell)
    if _is_done(final, hashes):
        return "done"
    record = read_record(final)
    if record is not None and record["hashes"].get("cell") != hashes["cell"]:
        return "stale"
    if final.exists() or partial_dir(out, cell).exists():
        return "partial"
    return "new"


def reusable(cell: Cell, sources: list[Path]) -> Path | None:
    """The first of the sweep folders ``sources`` where ``cell`` is done, None if none is."""
    hashes = cell.hashes()
    return next((s for s in sources if _is_done(cell_dir(s, cell), hashes)), None)


def reuse_cell(cell: Cell, out: str | Path, source: str | Path) -> bool:
    """Copies ``cell``, done in the sweep folder ``source``, into ``out`` as a done cell.

    The copy is made in ``OUT/.partial``, checked (settings hash, every file's SHA-256) and
    published by a rename like a cell that ran here; an older ``OUT/NAME`` and an earlier
    attempt's partial folder are replaced. Only finished cells are copied, never a partial one.

    Returns:
        Whether the cell was copied (False: not done in ``source``, or it changed while copied).
    """
    out, hashes = Path(out), cell.hashes()
    src = cell_dir(source, cell)
    if not _is_done(src, hashes):
        return False
    stage = out / ".partial" / f"{cell.name}.reuse-{uuid.uuid4().hex[:8]}"
    stage.parent.mkdir(parents=True, exist_ok=True)
    for old in stage.parent.glob(f"{cell.name}.reuse-*"):  # a copy a killed run left
        shutil.rmtree(old, ignore_errors=True)
    try:
        shutil.copytree(src, stage)
        if not _is_done(stage, hashes):
            logger.warning("cell %s changed in %s while it was copied; not reused", cell.name,
                           source)  # fmt: skip
            return False
        trash = stage.parent / f"{cell.name}.old-{uuid.uuid4().hex[:8]}"
        publish_folder(stage, cell_dir(out, cell), trash=trash)
    except OSError as err:
        logger.warning("cell %s: cannot copy it from %s (%s); it runs here", cell.name, source,
                       err)  # fmt: skip
        return False
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    shutil.rmtree(partial_dir(out, cell), ignore_errors=True)  # an attempt it supersedes
    return True


@contextlib.contextmanager
def _cell_logging(path: Path) -> Iterator[None]:
    """Routes INFO and up to the cell's log file; other root handlers only see warnings."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, mode="a", encoding="utf-8")
    handler.setFormatter(logging.Formatter(_LOG_FORMAT))
    root = logging.getLogger()
    old_level, old_handlers = root.level, [(h, h.level) for h in root.handlers]
    for h, level in old_handlers:
        h.setLevel(max(level, logging.WARNING))
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    logging.captureWarnings(True)
    try:
        yield
    finally:
        logging.captureWarnings(False)
        root.removeHandler(handler)
        handler.close()
        root.setLevel(old_level)
        for h, level in old_handlers:
            h.setLevel(level)


@contextlib.contextmanager
def _one_thread() -> Iterator[None]:
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _outcome(cell: Cell, out: Path, status: str, **extra: Any) -> dict[str, Any]:
    return {"name": cell.name, "status": status, "log": str(log_path(out, cell)), **extra}


def run_cell(
    cell: Cell,
    out: str | Path,
    *,
    on_progress: Callable[[str, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Runs the stages of ``cell`` that are not done yet, into ``OUT/NAME`` (module rules).

    Errors are caught, logged with their traceback to the cell's log and returned as a
    ``"failed"`` outcome; ``KeyboardInterrupt`` propagates and leaves the partial folder to
    resume from.

    Args:
        cell: the cell (from :func:`jobs.grid.expand_grid`).
        out: the sweep folder.
        on_progress: called as ``on_progress(stage, info)``: ``("train", p)`` after every epoch
            with the dict of :func:`world_models.train.train`'s ``progress`` (an RL cell: after
            every update with its ``log.json`` row and ``budget``, the frames to train), and
            ``(stage, {})`` when a stage starts.

    Returns:
        ``{name, status ("done", "skipped" or "failed"), log, seconds, attempt, error (failed),
        summary (done: test_mse, gen_mse, best_epoch, success_rate; an RL cell: frames,
        success, return, eval_success, zero_shot)}``.
    """
    out = Path(out)
    hashes = cell.hashes()
    final = cell_dir(out, cell)
    if _is_done(final, hashes):
        return _outcome(cell, out, "skipped", seconds=0.0)
    work = partial_dir(out, cell)
    if _is_done(work, hashes):  # complete, but the process died before publishing it
        _publish(work, final)
        record = read_record(final) or {}
        return _outcome(
            cell,
            out,
            "done",
            seconds=0.0,
            attempt=record.get("attempts"),
            summary=record.get("summary"),
        )
    start = time.perf_counter()
    log = log_path(out, cell)
    with _cell_logging(log), _one_thread():
        attempt = 0
        try:
            work, attempt = _prepare(cell, out, hashes)
            logger.info(
                "=== cell %s attempt %d on %s pid %d (settings %s) ===",
                cell.name,
                attempt,
                socket.gethostname(),
                os.getpid(),
                hashes["cell"],
            )
            record = _run_stages(cell, out, work, hashes, on_progress)
            _publish(work, final)
        except KeyboardInterrupt:
            logger.warning("cell %s interrupted; rerun the sweep to resume it", cell.name)
            raise
        except Exception as err:  # noqa: BLE001 - one cell's failure is reported, not raised
            interrupt = _interrupt_behind(err)
            if interrupt is not None:
                logger.warning("cell %s interrupted; rerun the sweep to resume it", cell.name)
                raise interrupt from err
            logger.error("cell %s failed:\n%s", cell.name, traceback.format_exc())
            error = " ".join(f"{type(err).__name__}: {err}".split())
            return _outcome(
                cell,
                out,
                "failed",
                error=error[:500],
                attempt=attempt,
                seconds=time.perf_counter() - start,
            )
        logger.info("cell %s done in %.1f s -> %s", cell.name, time.perf_counter() - start, final)
    return _outcome(
        cell,
        out,
        "done",
        seconds=time.perf_counter() - start,
        attempt=attempt,
        summary=record["summary"],
    )


def _interrupt_behind(err: BaseException) -> KeyboardInterrupt | None:
    """The Ctrl-C or SIGTERM that ``err`` replaced, if any.

    A signal handler raises wherever the main thread is; inside a library's clean-up (say
    ``torch.save`` closing its zip file) the interrupt becomes the context of the error the
    clean-up raises. That cell was stopped, not failed: the interrupt is raised again.
    """
    seen: set[int] = set()
    link: BaseException | None = err
    while link is not None and id(link) not in seen:
        if isinstance(link, KeyboardInterrupt):
            return link
        seen.add(id(link))
        link = link.__cause__ or link.__context__
    return None


def _prepare(cell: Cell, out: Path, hashes: dict[str, str | None]) -> tuple[Path, int]:
    """The partial folder for this cell's training settings, and the attempt number."""
    work = partial_dir(out, cell)
    for old in work.parent.glob(f"{cell.name}.old-*"):  # left by a crash while publishing
        shutil.rmtree(old, ignore_errors=True)
    state = read_json(work / _STAGES_FILE)
    if work.exists() and (state is None or state.get("train_hash") != hashes["train"]):
        if state is not None or any(work.iterdir()):
            logger.info("wiping %s: made for other training settings or unreadable", work)
        shutil.rmtree(work)
        state = None
    work.mkdir(parents=True, exist_ok=True)
    if state is None:
        state = {"train_hash": hashes["train"], "attempts": 0, "stages": {}}
    state["attempts"] = int(state.get("attempts", 0)) + 1
    write_json(work / _STAGES_FILE, state)
    return work, state["attempts"]


def _run_stages(
    cell: Cell,
    out: Path,
    work: Path,
    hashes: dict[str, str | None],
    on_progress: Callable[[str, dict[str, Any]], None] | None,
) -> dict[str, Any]:
    final = cell_dir(out, cell)
    stage_files, runners, summarize = _stages_of(cell)
    state = read_json(work / _STAGES_FILE) or {}
    stages: dict[str, Any] = {
        name: record
        for name, record in (state.get("stages") or {}).items()
        if name in stage_files and _stage_ok(work, record, hashes[name])
    }
    if "train" not in stages:  # later stages only count on top of the training they used
        stages = {}
    old = read_record(final)
    old_stages = old.get("stages", {}) if old else {}

    model_file = stage_files["train"][0]  # what the later stages use

    def model_sha(records: dict[str, Any]) -> str | None:
        return ((records.get("train") or {}).get("files") or {}).get(model_file)

    def save() -> None:
        state["stages"] = stages
        write_json(work / _STAGES_FILE, state)

    save()
    for name, run in runners.items():
        if hashes[name] is None or name in stages:
            continue
        record = old_stages.get(name)
        same_model = name == "train" or model_sha(stages) == model_sha(old_stages)
        if same_model and _stage_ok(final, record, hashes[name]):
            # made by an earlier finished run of this cell, with the same settings and model
            for file in record["files"]:
                shutil.copyfile(final / file, work / file)
            stages[name] = {**record, "reused": True}
            save()
            logger.info("stage %s: reused from the earlier run in %s", name, final)
            continue
        if on_progress is not None:
            on_progress(name, {})
        t0 = time.perf_counter()
        logger.info("stage %s: starting", name)
        info = run(cell, work, final, on_progress)
        files = {file: file_sha256(work / file) for file in stage_files[name]}
        seconds = time.perf_counter() - t0
        stages[name] = {"hash": hashes[name], "files": files, "seconds": seconds, **info}
        save()
        logger.info("stage %s: done in %.1f s", name, seconds)
    if stage_files is STAGE_FILES:
        from world_models.train import resume_path

        resume_path(work / "model.pt").unlink(missing_ok=True)
    for name in stage_files:
        if hashes[name] is None:  # e.g. an old plan.json of a cell that no longer plans
            for file in stage_files[name]:
                (work / file).unlink(missing_ok=True)
            stages.pop(name, None)
    record = {
        "schema_version": SCHEMA_VERSION,
        "kind": "sweep-cell",
        **cell.to_dict(),
        "resolved": cell.stage_settings(),
        "hashes": hashes,
        "stages": stages,
        "summary": summarize(stages),
        "host": socket.gethostname(),
        "attempts": state.get("attempts"),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    write_json(work / CELL_FILE, record)  # the done-record, last
    (work / _STAGES_FILE).unlink(missing_ok=True)
    return record


def _summary(stages: dict[str, Any]) -> dict[str, Any]:
    keys = ("best_epoch", "val_mse", "test_mse", "gen_mse", "success_rate")
    merged = {k: v for record in stages.values() for k, v in record.items() if k in keys}
    return {k: merged.get(k) for k in keys}


def _publish(work: Path, final: Path) -> None:
    """Moves the complete partial folder to ``final`` (an older ``final`` is moved away)."""
    publish_folder(work, final, trash=work.parent / f"{final.name}.old-{uuid.uuid4().hex[:8]}")


# --- stages -------------------------------------------------------------------------------
def _train(cell: Cell, work: Path, final: Path, on_progress) -> dict[str, Any]:
    """:func:`jobs.training.train` on the cell's data and settings, resuming an interrupted run."""
    from jobs.training import TrainJob, train

    def progress(p: dict[str, Any]) -> None:
        if on_progress is not None:
            on_progress("train", p)

    job = TrainJob(
        world=cell.task, model=cell.model, data=cell.data, gen_data=cell.gen_data,
        out=work / "model.pt", seed=cell.seed, model_config=cell.model_config(),
        train_config=cell.train_config(), train_size=cell.settings.get("train_size"),
        val_size=cell.settings.get("val_size"), resume="auto", select=cell.selection(),
    )  # fmt: skip
    result = train(job, progress=progress)
    os.chmod(job.out, 0o644)
    keys = ("best_epoch", "val_mse", "epochs", "seconds_per_epoch", "resumed", "selection")
    return {key: result[key] for key in keys if key in result}


def _evaluate(cell: Cell, work: Path, final: Path, on_progress) -> dict[str, Any]:
    """:func:`jobs.evaluation.evaluate` of the cell's checkpoint (test and generalization)."""
    from jobs.evaluation import EvaluateJob, evaluate

    job = EvaluateJob(
        checkpoint=work / "model.pt", data=cell.data, gen_data=cell.gen_data or None,
        world=cell.task, size=cell.settings.get("eval_size"),
    )  # fmt: skip
    result = evaluate(job)
    result["checkpoint"]["path"] = str(final / "model.pt")
    result["sweep_cell"] = {"name": cell.name, "variant": cell.variant, "label": cell.label}
    write_json(work / "eval.json", result)
    gen = result["splits"].get("generalization")
    return {"test_mse": result["splits"]["test"]["mse"], "gen_mse": gen["mse"] if gen else None}


def _plan(cell: Cell, work: Path, final: Path, on_progress) -> dict[str, Any]:
    """:func:`jobs.planning.plan` with the cell's checkpoint."""
    from jobs.planning import PlanJob, plan

    results = plan(PlanJob(task=cell.task, model=work / "model.pt", **cell.plan_options()))
    results["checkpoint"] = str(final / "model.pt")
    results["sweep_cell"] = {"name": cell.name, "variant": cell.variant, "label": cell.label}
    write_json(work / "plan.json", results)
    return {"success_rate": results["success_rate"], "ms_per_step": results.get("ms_per_step")}
