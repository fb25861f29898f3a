"""The ensemble job: K single-model checkpoints of one world -> one ensemble file.

:func:`build_ensemble` (an :class:`EnsembleJob`) is what ``gatelord ensemble`` runs. The
members are checkpoint files, or the cells of a sweep folder (one task x one model type x one
variant x K seeds, :func:`sweep_members`); with ``train`` those cells are run first by the sweep
machinery (:func:`jobs.sweep.sweep_command`: locally or on Ray, resumable, cells already done
skipped by their settings hashes). The file format is
:func:`world_models.checkpoint.save_ensemble`'s.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from jobs.grid import SweepError, SweepSpec, expand_grid

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class EnsembleJob:
    """What to build.

    Attributes:
        out: the ensemble file to write.
        members: member checkpoint files (single models of one world, one config).
        sweep: instead of (or after) ``members``: the members are the cells of ``spec`` in
            this sweep folder.
        spec: the grid of the members' cells (one task, model type and variant; K seeds).
        train: run the grid's cells into ``sweep`` first (done cells are skipped).
    """

    out: str | Path
    members: tuple[str | Path, ...] = ()
    sweep: str | Path | None = None
    spec: SweepSpec | None = None
    train: bool = False


def sweep_members(spec: SweepSpec, sweep: str | Path, *, train: bool = False) -> list[Path]:
    """The ``model.pt`` of every cell of ``spec`` in the sweep folder ``sweep``.

    Args:
        spec: a grid of one task, one model type and one variant (the seeds are the members).
        sweep: the sweep folder.
        train: run the cells first (:func:`jobs.sweep.sweep_command`; ``spec.run`` holds the
            backend options); the cells' plan stage runs only if ``plan_episodes`` is set.

    Raises:
        SweepError: a grid of several tasks / model types / variants, a failed or interrupted
            run, or a cell that is not done (naming it).
    """
    import dataclasses

    from jobs.cell import cell_dir, cell_status

    spec = dataclasses.replace(spec, out=str(sweep))
    cells = expand_grid(spec)
    kinds = sorted({(c.task, c.model, c.variant) for c in cells})
    if len(kinds) != 1:
        raise SweepError(f"an ensemble's cells must share one task, model type and variant; "
                         f"the grid has {', '.join('/'.join(k) for k in kinds)}")
    if train:
        from jobs.sweep import sweep_command

        code = sweep_command(spec, tables=False)
        if code:
            raise SweepError(f"training the members in {sweep} did not finish (exit code "
                             f"{code}); rerun to resume")
    missing = [c.name for c in cells if cell_status(c, sweep) != "done"]
    if missing:
        raise SweepError(f"cells not done in {sweep}: {', '.join(missing)} (pass --train to "
                         f"run them)")
    return [cell_dir(sweep, c) / "model.pt" for c in cells]


def build_ensemble(job: EnsembleJob) -> dict[str, Any]:
    """Writes the ensemble file of ``job``; returns what it holds.

    Returns:
        ``{"out", "task", "model_type", "members": [{"source", "sha256", "seed"}]}``.

    Raises:
        CheckpointError: members that cannot form an ensemble (naming the field and files).
        SweepError: see :func:`sweep_members`.
        ValueError: no members at all.
    """
    from world_models.checkpoint import load_checkpoint, save_ensemble

    members = [Path(m) for m in job.members]
    if job.sweep is not None:
        if job.spec is None:
            raise ValueError("an ensemble from a sweep folder needs the grid of its cells")
        members += sweep_members(job.spec, job.sweep, train=job.train)
    if not members:
        raise ValueError("an ensemble needs member checkpoints (files or a sweep's cells)")
    path = save_ensemble(job.out, members)
    _, info = load_checkpoint(path)
    logger.info("wrote %s: %d %s members of %s", path, len(members), info["model_type"],
                info["task"])
    return {
        "out": str(path),
        "task": info["task"],
        "model_type": info["model_type"],
        "members": [{"source": m["source"], "sha256": m["sha256"],
                     "seed": m["summary"].get("seed")} for m in info["members"]],
    }
