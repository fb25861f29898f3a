"""Experiment jobs: how an experiment runs, on top of the task definitions in :mod:`tasks`.

``jobs`` sits at the downstream end of the data flow (docs/architecture.md): it imports
``environments``, ``world_models``, ``planner``, ``tasks`` and ``rl``; nothing there imports it
(only ``cli``). A reader finds "what a task is" in :mod:`tasks` and "how an experiment runs" here.
Modules:

    :mod:`jobs.generation` ``gatelord generate``: a world + a dataset kind -> a dataset folder.
    :mod:`jobs.training`   ``gatelord train``: a world + a model type + data -> a checkpoint.
    :mod:`jobs.evaluation` ``gatelord evaluate``: a checkpoint + data -> prediction and gate
                           scores (JSON, plots).
    :mod:`jobs.data`       the dataset splits those jobs read, checked against the world.
    :mod:`jobs.planning`   ``gatelord plan``: a task + a model (oracle, random or a checkpoint)
                           + an optimizer -> the planning results JSON.
    :mod:`jobs.ensemble`   ``gatelord ensemble``: K checkpoints of one world (files, or sweep
                           cells trained on the way) -> one ensemble checkpoint.
    :mod:`jobs.recording`  Rerun recordings of planning episodes (``--rerun OUT.rrd``).
    :mod:`jobs.diagnose`   ``gatelord diagnose``: model error or planner error, per episode.
    :mod:`jobs.refine`     ``gatelord refine``: fine-tune a model on the planner's own episodes,
                           replayed on the ground truth (beyond the paper).
    :mod:`jobs.tables`     ``gatelord table RESULTS.json...``: planning success tables.
    :mod:`jobs.grid`       the grid (tasks x models x seeds x named variants) from the command
                           line or a TOML file (presets: ``sweeps/*.toml``), its cells and their
                           settings hashes.
    :mod:`jobs.cell`       one cell: train -> evaluate -> plan into its own folder, resumable.
    :mod:`jobs.sweep`      ``gatelord sweep``: run the cells locally or as Ray tasks.
    :mod:`jobs.aggregate`  ``gatelord table SWEEP_FOLDER``: evaluation and planning tables.
    :mod:`jobs.rl_sweep`   RL cells of a sweep (a grid of MiniGrid environments): their
                           settings, hashes and stages (``rl train``, ``rl evaluate``).
    :mod:`jobs.rl_tables`  the RL cells' tables: frames to a success rate, final success,
                           zero-shot success, Mann-Whitney tests, learning curves.
    :mod:`jobs.fetch_policy`  ``gatelord fetch-policy``: distil the Fetch data policy from
                           the guided expert of :mod:`jobs.fetch_expert` (which is also a
                           data source of the Fetch datasets).
    :mod:`jobs.rl`         ``gatelord rl train | evaluate | plot``: PPO agents in MiniGrid.

The names below are imported lazily, so ``import jobs`` does not import torch or Ray.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Cell": "jobs.grid",
    "SweepError": "jobs.grid",
    "SweepSpec": "jobs.grid",
    "expand_grid": "jobs.grid",
    "load_sweep_file": "jobs.grid",
    "cell_status": "jobs.cell",
    "run_cell": "jobs.cell",
    "SweepResult": "jobs.sweep",
    "run_sweep": "jobs.sweep",
    "sweep_command": "jobs.sweep",
    "GenerateJob": "jobs.generation",
    "generate": "jobs.generation",
    "TrainJob": "jobs.training",
    "train": "jobs.training",
    "EvaluateJob": "jobs.evaluation",
    "evaluate": "jobs.evaluation",
    "PlanJob": "jobs.planning",
    "plan": "jobs.planning",
    "EnsembleJob": "jobs.ensemble",
    "build_ensemble": "jobs.ensemble",
    "is_sweep_folder": "jobs.aggregate",
    "sweep_tables": "jobs.aggregate",
    "table_command": "jobs.aggregate",
    "RLTrainJob": "jobs.rl",
    "train_rl": "jobs.rl",
    "RLEvaluateJob": "jobs.rl",
    "evaluate_rl": "jobs.rl",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'jobs' has no attribute {name!r}")
