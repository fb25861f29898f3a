"""The training job: a world, a model type and a dataset folder -> a best-validation checkpoint.

:func:`train` is what ``gatelord train`` and a sweep cell's train stage run. It reads the
dataset's train and val splits (and the val split of a generalisation dataset), builds the
model and training configs of the world (:func:`world_models.config.default_model_config`,
:func:`world_models.train.default_train_config`) unless the job gives them, seeds torch with
the job's seed, builds the model and trains it with :func:`world_models.train.train`, which
keeps the best checkpoint at ``out`` and writes ``metrics.jsonl`` and a resume file beside it.
With ``select`` (a :class:`jobs.selection.PlanSelection`) the kept checkpoint is the one that
plans a fixed set of validation episodes best instead (:func:`jobs.selection.planning_selector`).
"""

from __future__ import annotations

import dataclasses
import logging
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from jobs.data import load_sequences

logger = logging.getLogger(__name__)

__all__ = ["TrainJob", "resolve_configs", "train"]


@dataclass(frozen=True, kw_only=True)
class TrainJob:
    """What to train.

    Attributes:
        world: the world of the data (``rrc``, ``shepherd``, ``fetch``, ``billiard``).
        model: model type (``world_models.config.MODEL_TYPES``).
        data: dataset folder; its train split trains, its val split selects the checkpoint.
        out: checkpoint file to write (``metrics.jsonl`` and the resume file go beside it).
        gen_data: generalisation dataset; its val split is scored as ``gen_mse``.
        schedule: training schedule of the world (``short``, ``paper``, ``gap``, ``plan``).
        regime: ``scheduled`` (scheduled sampling) or ``teacher`` (teacher forcing).
        seed: seed of the weights (``torch.manual_seed``), batches and sampling.
        model_overrides: :class:`~world_models.config.ModelConfig` fields over the world's.
        train_overrides: :class:`~world_models.train.TrainConfig` fields over the schedule's
            (``epochs``, ``lr``, ``gate_lambda``, ``ss_decay``, ``snapshots``, ...).
        model_config: the model config itself (then ``model_overrides`` must be empty).
        train_config: the training config itself (then ``schedule``, ``regime``, ``seed``'s
            batch seed and ``train_overrides`` are not used for it).
        train_size: use the first N training sequences (None: all).
        val_size: use the first N validation (and generalisation) sequences (None: all).
        resume: True: continue an interrupted run from its resume file (an error without
            one); False: start over; ``"auto"``: continue when a resume file exists and start
            over when it cannot be resumed (another run's, damaged) before any epoch ran.
        select: keep the checkpoint that plans best (:class:`jobs.selection.PlanSelection`)
            instead of the one of lowest validation MSE; None: the lowest validation MSE.
    """

    world: str
    model: str
    data: str | Path
    out: str | Path
    gen_data: str | Path | None = None
    schedule: str = "short"
    regime: str = "scheduled"
    seed: int = 0
    model_overrides: dict[str, Any] = field(default_factory=dict)
    train_overrides: dict[str, Any] = field(default_factory=dict)
    model_config: Any = None
    train_config: Any = None
    train_size: int | None = None
    val_size: int | None = None
    resume: bool | Literal["auto"] = False
    select: Any = None


def resolve_configs(job: TrainJob, dataset: str | None) -> tuple[Any, Any]:
    """The (ModelConfig, TrainConfig) the job trains with, for data of kind ``dataset``.

    Raises:
        ValueError: for an unknown world, model type, schedule or config field, or a
            ``model_config`` of another model type.
    """
    from world_models.config import default_model_config
    from world_models.train import default_train_config

    model_config = job.model_config
    if model_config is None:
        model_config = default_model_config(job.world, job.model, dataset, **job.model_overrides)
    elif job.model_overrides:
        raise ValueError("TrainJob: give model_config or model_overrides, not both")
    if model_config.model_type != job.model:
        raise ValueError(
            f"TrainJob: model_config is for {model_config.model_type!r}, not {job.model!r}"
        )
    train_config = job.train_config
    if train_config is None:
        train_config = default_train_config(
            job.world, job.model, job.schedule, dataset, job.regime, seed=job.seed,
            **job.train_overrides
        )  # fmt: skip
    return model_config, train_config


def train(
    job: TrainJob, progress: Callable[[dict[str, Any]], None] | None = None
) -> dict[str, Any]:
    """Trains the job's model and keeps its best-validation checkpoint at ``job.out``.

    Args:
        job: what to train.
        progress: called after every epoch with the dict of
            :func:`world_models.train.train`'s ``progress`` (``epoch``, ``epochs``, ``loss``,
            ``val_mse``, ``gen_mse``, ``gate_open_rate``, ``teacher_prob``, ``epoch_s``).

    Returns:
        ``{world, model, dataset, checkpoint, metrics, best_epoch, val_mse, epochs,
        seconds_per_epoch, resumed, history, model_config, train_config}``: the checkpoint
        and ``metrics.jsonl`` paths, the best checkpoint's epoch and validation MSE, the epochs
        trained in total (across resumes), whether the run continued from a resume file, the
        evaluation records and both configs as dicts; with ``select`` also ``selection``, the
        checkpoint summary's record of it (:func:`world_models.train.train`: the selected
        epoch, its successes, the rounds, seconds planning and training).

    Raises:
        ValueError: bad settings or data of another world (before any training).
        FileNotFoundError: ``resume=True`` without a resume file.
    """
    import torch

    from world_models.model import build_model
    from world_models.train import resume_path
    from world_models.train import train as fit_model

    train_data, meta = load_sequences(job.data, "train", job.world, job.train_size)
    val_data, _ = load_sequences(job.data, "val", job.world, job.val_size)
    gen_data = None
    if job.gen_data:
        gen_data = load_sequences(job.gen_data, "val", job.world, job.val_size)[0]
    dataset = meta.get("dataset")
    model_config, train_config = resolve_configs(job, dataset)
    selector = None
    if job.select is not None:
        from jobs.selection import planning_selector

        selector = planning_selector(job.select, job.world, train_config, model_config)
    out = Path(job.out)
    logger.info(
        "training %s on %s (%s) -> %s; %s", job.model, job.data,
        meta.get("policy", dataset), out, dataclasses.asdict(train_config),
    )  # fmt: skip
    epochs_run = [0]

    def on_epoch(p: dict[str, Any]) -> None:
        epochs_run[0] += 1
        if progress is not None:
            progress(p)

    def fit(resume: bool):
        torch.manual_seed(job.seed)
        model = build_model(model_config)
        return fit_model(
            model, train_data, val_data, train_config, out=out, task=job.world,
            resume=resume, progress=on_epoch, gen_data=gen_data, selector=selector,
        )  # fmt: skip

    resume = resume_path(out).is_file() if job.resume == "auto" else bool(job.resume)
    try:
        result = fit(resume)
    except Exception:
        if job.resume != "auto" or not resume or epochs_run[0]:
            raise
        logger.warning("cannot resume from %s; training from the start", resume_path(out))
        logger.debug("resume error:\n%s", traceback.format_exc())
        resume_path(out).unlink(missing_ok=True)
        result = fit(False)
    selection = {} if result.selection is None else {"selection": result.selection}
    return {
        "world": job.world,
        "model": model_config.model_type,
        "dataset": dataset,
        "checkpoint": Path(result.checkpoint),
        "metrics": Path(result.metrics_path),
        "best_epoch": result.best_epoch,
        "val_mse": result.best_val_mse,
        "epochs": result.epochs_completed,
        "seconds_per_epoch": result.seconds_per_epoch,
        "resumed": resume,
        "history": result.history,
        "model_config": model_config.to_dict(),
        "train_config": train_config.to_dict(),
        **selection,
    }
