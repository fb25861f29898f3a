"""Planning jobs: a task + a model (oracle, random or a checkpoint) + an optimizer -> results.

:func:`plan` (a :class:`PlanJob`) is what ``gatelord plan`` and a sweep cell's plan stage run:
:func:`plan_task` and, if asked, the results written as JSON. The results dict (schema version,
task, model, checkpoint hash, seeds, per-episode records, success rate with a 95% Wilson
interval, ms per planning step) is what ``gatelord table`` aggregates.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from core import files
from core.files import file_sha256
from core.seeds import env_seeds
from environments.oracle import make_oracle
from planner import ENSEMBLE_COSTS, OPTIMIZERS, make_optimizer, run_episode, summarize
from tasks.base import Task, get_task

logger = logging.getLogger(__name__)

SCHEMA_VERSION = 1
MODEL_KEYWORDS = ("oracle", "random")
PLANNER_CHOICES = tuple(sorted(OPTIMIZERS))


def load_planning_model(
    spec: str, task: Task, env, sim_workers: int | None = None, fast_tanh: bool = False
) -> tuple[Any, dict[str, Any]]:
    """The model for ``spec``: ``oracle``, ``random`` or a checkpoint path.

    ``sim_workers`` goes to a MuJoCo oracle (:func:`environments.oracle.make_oracle`);
    ``fast_tanh`` turns on the checkpoint's fast tanh (:func:`use_fast_tanh`).

    Returns:
        (model implementing the rollout protocol, description dict for the results). An
        ensemble file also gives ``ensemble``: ``{"members": K, "member_sha256": [...],
        "member_seeds": [...]}``; ``fast_tanh`` adds ``"fast_tanh": True``.

    Raises:
        ValueError: a missing file, or ``fast_tanh`` for a model without it.
    """
    if spec in MODEL_KEYWORDS:
        if fast_tanh:
            raise ValueError(f"fast_tanh applies to a checkpoint model, not to {spec!r}")
        oracle = make_oracle(env, workers=sim_workers)
        return oracle, {"model": spec, "checkpoint": None, "checkpoint_sha256": None}
    path = Path(spec)
    if not path.exists():
        raise ValueError(
            f"--model must be 'oracle', 'random' or a checkpoint file; {spec!r} does not exist"
        )
    from world_models.checkpoint import load_checkpoint

    model, meta = load_checkpoint(path, task=task.name, obs_dim=task.obs_dim, act_dim=task.act_dim)
    model.eval()
    info = {
        "model": model.config.model_type,
        "checkpoint": str(path),
        "checkpoint_sha256": file_sha256(path),
        "checkpoint_summary": meta.get("summary", {}),
    }
    if meta.get("kind") == "ensemble":
        info["ensemble"] = {
            "members": len(meta["members"]),
            "member_sha256": [m["sha256"] for m in meta["members"]],
            "member_seeds": [m["summary"].get("seed") for m in meta["members"]],
        }
    if fast_tanh:
        use_fast_tanh(model, info)
    return model, info


def use_fast_tanh(model, info: dict[str, Any]) -> None:
    """Turns on the model's fast tanh and records it in ``info`` (the results' model section).

    Sets ``model.fast_tanh`` and ``info["fast_tanh"] = True`` (:func:`default_label` then ends
    in ``-fasttanh``). The rollouts' tanh is then a rational approximation within 4.1e-7 of tanh
    (:func:`world_models.fused_steps.fast_tanh_`), on the fused paths of GateL0RD, GRU, LSTM
    and Elman (single models and ensembles).

    Raises:
        ValueError: the model has no fast tanh (no fused rollout: the Clockwork RNN,
            ``impl="reference"``, an oracle).
    """
    if not getattr(model, "has_fast_tanh", False):
        config = getattr(model, "config", None)
        what = (f"model_type {config.model_type!r} with impl {config.impl!r}" if config
                else type(model).__name__)
        raise ValueError(f"fast_tanh: no fused rollout for {what} (GateL0RD, GRU, LSTM or "
                         f"Elman with impl 'fused' have one)")
    model.fast_tanh = True
    info["fast_tanh"] = True


def ensemble_settings(model_info: dict[str, Any], ensemble_cost: str, kappa: float) -> dict:
    """The results' ``ensemble`` entry: the file's members plus the cost aggregation.

    Empty (nothing added to the results) for a single model or a keyword model.
    """
    if "ensemble" not in model_info:
        return {}
    settings = {**model_info["ensemble"], "cost": ensemble_cost}
    if ensemble_cost == "pessimistic":
        settings["kappa"] = kappa
    return {"ensemble": settings}


def default_label(model_info: dict[str, Any], ensemble_cost: str) -> str:
    """The model's name in tables: its type or keyword; an ensemble's ``TYPE-ensK[-COST]``.

    E.g. ``gatelord-ens3`` (mean cost) or ``gatelord-ens3-pessimistic``, so that ensembles
    and single models of one type get rows of their own; with the fast tanh
    (``model_info["fast_tanh"]``) ``-fasttanh`` is appended (``gatelord-fasttanh``).
    """
    suffix = "-fasttanh" if model_info.get("fast_tanh") else ""
    ensemble = model_info.get("ensemble")
    if ensemble is None:
        return model_info["model"] + suffix
    cost = "" if ensemble_cost == "mean" else f"-{ensemble_cost}"
    return f"{model_info['model']}-ens{ensemble['members']}{cost}{suffix}"


def check_ensemble_cost(ensemble_cost: str, kappa: float) -> None:
    """Raises ValueError for an unknown aggregation or a kappa that is not a finite number."""
    if ensemble_cost not in ENSEMBLE_COSTS:
        raise ValueError(f"ensemble cost must be one of {', '.join(ENSEMBLE_COSTS)}, "
                         f"got {ensemble_cost!r}")
    if not isinstance(kappa, int | float) or not abs(kappa) < float("inf"):
        raise ValueError(f"kappa must be a finite number, got {kappa!r}")


def planner_overrides(
    planner: str,
    population: int | None,
    iterations: int | None,
    elites: int | None,
    defaults: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Optimizer config fields from the ``plan`` / ``diagnose`` options (None keeps the default).

    Args:
        planner: optimizer name; only iCEM and CEM take ``iterations``.
        population: candidates per iteration (``num_samples``), or None.
        iterations: optimizer iterations (``num_iterations``), or None.
        elites: number of elites (``num_elites``), or None.
        defaults: the task's documented budget (``Task.planner_defaults``, e.g. Fetch's 40
            candidates), which the options override.

    Raises:
        ValueError: if the population is smaller than the number of elites (iCEM, CEM).
    """
    overrides: dict[str, Any] = dict(defaults or {})
    if population is not None:
        overrides["num_samples"] = population
    if elites is not None:
        overrides["num_elites"] = elites
    if iterations is not None and planner in ("icem", "cem"):
        overrides["num_iterations"] = iterations
    n, e = overrides.get("num_samples", 256), overrides.get("num_elites", 10)
    if planner in ("icem", "cem") and n < e:
        raise ValueError(f"population ({n}) must be >= the number of elites ({e})")
    return overrides


def build_optimizer(env, planner: str, horizon: int, seed: int, overrides: dict[str, Any]):
    """A fresh optimizer for the env's action bounds, seeded with ``seed``."""
    low = torch.as_tensor(env.action_space.low, dtype=torch.float32)
    high = torch.as_tensor(env.action_space.high, dtype=torch.float32)
    return make_optimizer(
        planner, horizon=horizon, action_low=low, action_high=high,
        generator=torch.Generator().manual_seed(seed), **overrides,
    )  # fmt: skip


def plan_task(
    task_name: str,
    model_spec: str,
    *,
    planner: str = "icem",
    episodes: int = 20,
    seed: int = 0,
    population: int | None = None,
    horizon: int | None = None,
    iterations: int | None = None,
    elites: int | None = None,
    rerun: str | Path | None = None,
    on_episode: Callable[[Any], None] | None = None,
    label: str | None = None,
    ensemble_cost: str = "mean",
    kappa: float = 1.0,
    sim_workers: int | None = None,
    fast_tanh: bool = False,
) -> dict[str, Any]:
    """Plan ``episodes`` episodes of a task and return the results dict.

    Args:
        task_name: ``rrc``, ``shepherd`` or ``fetch``.
        model_spec: ``oracle``, ``random`` (random actions) or a checkpoint path.
        planner: optimizer name (``icem``, ``cem``, ``random_shooting``, ``random``).
        episodes: number of episodes (> 0); episode ``i`` uses env seed ``seed * 1000 + i``.
        seed: base seed.
        population: candidates per iteration N (default 256).
        horizon: planning horizon (default: the task's).
        iterations: optimizer iterations (iCEM/CEM; default 3).
        elites: number of elites (default 10).
        rerun: write a Rerun recording of every episode to this ``.rrd`` file.
        on_episode: called with each ``EpisodeRecord``.
        label: name of this model in tables (default: the model type, or the keyword; an
            ensemble's :func:`default_label`), e.g. to tell two checkpoints of the same type
            apart.
        ensemble_cost: for an ensemble file, how the member costs are aggregated
            (``planner.member_cost``: ``mean``, ``pessimistic``, ``fixed``); recorded in the
            results' ``ensemble`` entry.
        kappa: the std weight of ``pessimistic``.
        sim_workers: rollout threads of the MuJoCo oracle (``fetch`` with ``oracle``; None: its
            default); the results are bit-identical for every value.
        fast_tanh: plan with the checkpoint's fast tanh (:func:`use_fast_tanh`; other numbers,
            within 4.1e-7 per tanh); recorded as ``"fast_tanh": true`` in the results.

    Raises:
        ValueError: bad settings, before any episode runs.
    """
    task = get_task(task_name)
    if planner not in OPTIMIZERS:
        raise ValueError(f"unknown planner {planner!r}; choose one of {', '.join(PLANNER_CHOICES)}")
    if episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes}")
    horizon = task.horizon if horizon is None else horizon
    if horizon < 2:
        raise ValueError(f"horizon must be >= 2, got {horizon}")
    check_ensemble_cost(ensemble_cost, kappa)
    if sim_workers is not None and model_spec != "oracle":
        raise ValueError(f"sim_workers applies to the oracle, not to model {model_spec!r}")
    if model_spec == "random":
        planner = "random"
    overrides = {} if planner == "random" else planner_overrides(
        planner, population, iterations, elites, task.planner_defaults
    )
    env = task.make_env(planning=True)
    optimizer = build_optimizer(env, planner, horizon, seed, overrides)
    model, model_info = load_planning_model(model_spec, task, env, sim_workers, fast_tanh)
    seeds = env_seeds(seed, episodes)
    recorder = None
    if rerun is not None:
        from jobs.recording import EpisodeRecorder

        recorder = EpisodeRecorder(task, rerun)
    on_step = None if recorder is None else (lambda step: recorder.log_step(step, env))
    start = time.perf_counter()
    records = []
    try:
        for index, s in enumerate(seeds):
            if recorder is not None:
                # reset here only to draw the scene; run_episode resets with the same seed
                env.reset(seed=s)
                recorder.start_episode(index, s, env)
            record = run_episode(
                env, model, task, optimizer, seed=s, on_step=on_step,
                record_predictions=recorder is not None, ensemble_cost=ensemble_cost, kappa=kappa,
            )  # fmt: skip
            records.append(record)
            if recorder is not None:
                recorder.end_episode(record)
            if on_episode is not None:
                on_episode(record)
    finally:
        if recorder is not None:
            recorder.close()
    summary = summarize(records)
    results = {
        "schema_version": SCHEMA_VERSION,
        "kind": "plan",
        "task": task.name,
        **model_info,
        **ensemble_settings(model_info, ensemble_cost, kappa),
        "label": label or default_label(model_info, ensemble_cost),
        "planner": planner,
        "planner_config": {"horizon": horizon, **overrides},
        "seed": seed,
        "seeds": seeds,
        **summary,
        "wall_s": time.perf_counter() - start,
        "episodes": [r.to_dict() for r in records],
        "torch_threads": torch.get_num_threads(),
    }
    return results


@dataclass(frozen=True, kw_only=True)
class PlanJob:
    """What to plan: the arguments of :func:`plan_task`, and where to write the results.

    Attributes:
        task: the planning task (``rrc``, ``shepherd``, ``fetch``).
        model: ``oracle``, ``random`` (random actions) or a checkpoint path.
        planner: optimizer name (``icem``, ``cem``, ``random_shooting``, ``random``).
        episodes: number of episodes; episode ``i`` uses env seed ``seed * 1000 + i``.
        seed: base seed.
        population: candidates per iteration (None: the task's, 256 or Fetch's 40).
        horizon: planning horizon (None: the task's).
        iterations: optimizer iterations (None: 3).
        elites: number of elites (None: 10).
        label: name of the model in tables (None: its model type or keyword).
        json: write the results JSON here.
        rerun: write a Rerun recording of every episode to this ``.rrd`` file.
        ensemble_cost: for an ensemble file: ``mean``, ``pessimistic`` or ``fixed``.
        kappa: the std weight of ``pessimistic``.
        sim_workers: rollout threads of the MuJoCo oracle (None: its default).
        fast_tanh: plan with the checkpoint's fast tanh (``gatelord plan --fast-tanh``).
    """

    task: str
    model: str | Path
    planner: str = "icem"
    episodes: int = 20
    seed: int = 0
    population: int | None = None
    horizon: int | None = None
    iterations: int | None = None
    elites: int | None = None
    label: str | None = None
    json: str | Path | None = None
    rerun: str | Path | None = None
    ensemble_cost: str = "mean"
    kappa: float = 1.0
    sim_workers: int | None = None
    fast_tanh: bool = False


def plan(job: PlanJob, on_episode: Callable[[Any], None] | None = None) -> dict[str, Any]:
    """Runs :func:`plan_task` for the job and writes ``job.json``; returns the results dict.

    Args:
        job: what to plan.
        on_episode: called with each ``EpisodeRecord`` (``success``, ``steps``, ...).
    """
    results = plan_task(
        job.task, str(job.model), planner=job.planner, episodes=job.episodes, seed=job.seed,
        population=job.population, horizon=job.horizon, iterations=job.iterations,
        elites=job.elites, rerun=job.rerun, on_episode=on_episode, label=job.label,
        ensemble_cost=job.ensemble_cost, kappa=job.kappa, sim_workers=job.sim_workers,
        fast_tanh=job.fast_tanh,
    )  # fmt: skip
    if job.json:
        logger.info("results written to %s", files.write_json(job.json, results))
    return results
