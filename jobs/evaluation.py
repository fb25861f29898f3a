"""The evaluation job: a checkpoint and dataset folders -> prediction and gate scores.

:func:`evaluate` is what ``gatelord evaluate`` and a sweep cell's evaluate stage run: the
autoregressive prediction MSE on the test split of the data (and of a generalisation dataset,
as the split ``generalization``), the gate openings against the onsets of the world's event
(supplement Table 2) and the latent dimensions used (:func:`world_models.evaluate.evaluate_model`);
optionally the scores as JSON, PNG plots and a Rerun recording. An ensemble checkpoint is
scored on its members' mean prediction (gates and latents: its first member's), and its
results also hold ``members``: each member's autoregressive MSE per split.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from jobs.data import load_sequences

logger = logging.getLogger(__name__)

__all__ = ["EvaluateJob", "evaluate"]


@dataclass(frozen=True, kw_only=True)
class EvaluateJob:
    """What to evaluate, and which files to write.

    Attributes:
        checkpoint: the checkpoint file (``gatelord train --out``).
        data: dataset folder; its test split is scored as ``test``.
        gen_data: generalisation dataset; its test split is scored as ``generalization``.
        world: the world the data must be for (None: the data's own, from ``meta.json``).
        size: score the first N sequences of each split (None: all).
        window: inputs after an event onset that still count a gate opening as a hit (None:
            the world's).
        lead: inputs before an event onset that count a gate opening as a hit (None: the
            world's).
        json: write the scores here as JSON.
        plots: folder for PNGs: ``latents.png`` (h_t - h_0 of example sequences),
            ``training.png`` (the checkpoint's training curves, when it has a history) and,
            for 2-D observations (Billiard), ``trajectory.png``.
        rerun: write a Rerun recording (.rrd) of example sequences (2-D observations only).
    """

    checkpoint: str | Path
    data: str | Path
    gen_data: str | Path | None = None
    world: str | None = None
    size: int | None = None
    window: int | None = None
    lead: int | None = None
    json: str | Path | None = None
    plots: str | Path | None = None
    rerun: str | Path | None = None


def evaluate(job: EvaluateJob) -> dict[str, Any]:
    """Scores the job's checkpoint and writes the files it asks for.

    Returns:
        The scores of :func:`world_models.evaluate.evaluate_model`, as written to ``json``:
        ``{schema_version, task, model_type, latent_dim, init_steps, checkpoint, event,
        window, lead, splits: {test, generalization?: {mse, ..., gates, latent}}}``.

    Raises:
        ValueError: data of another world than the checkpoint's, or ``rerun`` for a model
            whose observations are not 2-D (before any scoring).
    """
    from core.worlds import get_world
    from environments.datasets import load_meta
    from world_models.checkpoint import load_checkpoint
    from world_models.evaluate import evaluate_model

    world = get_world(job.world or load_meta(job.data)["task"])
    model, ckpt = load_checkpoint(job.checkpoint, task=world.name)
    model.eval()
    if job.rerun and model.config.obs_dim != 2:
        raise ValueError(f"--rerun draws 2D observations (Billiard Ball); task {world.name!r} "
                         f"has {model.config.obs_dim}")  # fmt: skip
    splits = {"test": load_sequences(job.data, "test", world.name, job.size)[0]}
    if job.gen_data:
        splits["generalization"] = load_sequences(job.gen_data, "test", world.name, job.size)[0]
    lead, window = world.event_window
    result = evaluate_model(
        model, splits, event=world.event, task=world.name, checkpoint=Path(job.checkpoint),
        window=window if job.window is None else job.window,
        lead=lead if job.lead is None else job.lead,
    )  # fmt: skip
    if ckpt.get("kind") == "ensemble":
        result["members"] = member_scores(model, ckpt, splits)
    if job.json:
        from core.files import write_json

        logger.info("wrote %s", write_json(job.json, result))
    if job.plots or job.rerun:
        _write_views(job, world.name, model, ckpt, splits, world.event)
    return result


def member_scores(model, ckpt: dict, splits: dict) -> list[dict]:
    """Each member's autoregressive MSE per split (an ensemble's own scores are its mean's).

    Returns:
        ``[{"source", "sha256", "seed", "mse": {split: mse}}]``, one entry per member.
    """
    from world_models.evaluate import autoregressive_scores

    return [
        {"source": info["source"], "sha256": info["sha256"], "seed": info["summary"].get("seed"),
         "mse": {name: autoregressive_scores(member, data)["mse"]
                 for name, data in splits.items()}}
        for member, info in zip(model.members, ckpt["members"], strict=True)
    ]  # fmt: skip


def _write_views(
    job: EvaluateJob, world: str, model, ckpt: dict, splits: dict, event: str
) -> None:
    """The PNG plots and the Rerun recording of example sequences."""
    from world_models.plots import example_sequences

    data = splits.get("generalization", splits["test"])
    examples = example_sequences(world, data, event)
    if job.plots:
        from world_models.plots import plot_latents, plot_training_curves, plot_trajectory

        plots = Path(job.plots)
        plots.mkdir(parents=True, exist_ok=True)
        path = plot_latents(model, data, examples[:3], plots / "latents.png", event=event)
        logger.info("wrote %s", path)
        if model.config.obs_dim == 2:
            path = plot_trajectory({model.config.model_type: model}, data, examples[0],
                                   plots / "trajectory.png")  # fmt: skip
            logger.info("wrote %s", path)
        history = ckpt.get("summary", {}).get("history")
        if history:
            logger.info("wrote %s", plot_training_curves(history, plots / "training.png"))
    if job.rerun:
        from jobs.prediction_view import record_predictions

        path = record_predictions(model, data, examples, job.rerun)
        logger.info("wrote %s (open it with: rerun %s)", path, path)
