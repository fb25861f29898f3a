"""The receding-horizon (MPC) loop and the statistics of its episodes.

Symbols: N = candidate sequences, H = horizon, T = steps taken so far, L = latent_dim,
A = act_dim, k = recorded sequences (the best plus a few elites).

The loop knows no model or task class by name; it relies only on the two protocols below
(docs/architecture.md, "Contracts"), which learned world models, the ground-truth ``oracle``
and the tasks implement. At every environment step ``t`` it

1. filters the real history: ``state = model.observe(obs_hist [T+1, obs_dim],
   act_hist [T, A])``. The oracle's ``observe`` reads the hidden state of the env it was built
   with, so the loop needs nothing special for it;
2. builds ``cost_fn(seqs [N, H, A]) = task.cost(model.rollout(o_t, seqs, state).obs)`` and calls
   ``optimizer.plan(cost_fn)`` once (the optimizer warm-starts itself inside ``plan``);
3. executes the plan's first action (float32 numpy) in the env and records the step;
4. stops early when ``task.success(info)`` holds or the env terminates or truncates.

An ensemble of models (the rollout protocol plus a ``members`` field on the prediction, whose
``obs`` is ``[K, N, H, obs_dim]``, one row per member) is planned with the task cost of every
member's trajectory, aggregated over the members by :func:`member_cost`: ``"mean"``,
``"pessimistic"`` (mean + kappa * std) or ``"fixed"`` (one member per candidate for the whole
horizon, candidate n on member n mod K: PETS' TS-inf). A prediction without ``members`` is
costed as ``task.cost(pred.obs)``, whatever the aggregation. For ``"fixed"``, a model with
``rollout_assigned(o_t, seqs, state, members [N])`` and ``size`` (K) is asked for each
candidate's own member only (the same costs, one rollout of N candidates instead of K).
A single model (no ``members`` attribute) with ``predict_obs(o_t, seqs, state)``, equal to
``rollout(o_t, seqs, state).obs``, is costed on that (the same costs, without the latent
outputs the cost does not read).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, Protocol

import numpy as np
import torch

from planner.base import Optimizer, PlanResult

__all__ = [
    "ENSEMBLE_COSTS",
    "DynamicsModel",
    "EpisodeRecord",
    "PlanningTask",
    "PredictedRollout",
    "Prediction",
    "StepRecord",
    "member_cost",
    "run_episode",
    "run_episodes",
    "summarize",
    "wilson_interval",
]

logger = logging.getLogger(__name__)

_NUM_RECORDED_ELITES = 3  # elites rolled out next to the best sequence when recording
_MAX_INFO_ARRAY = 64  # arrays in info with more entries than this are left out of final_info
_DROP = object()  # marker for values left out of final_info
ENSEMBLE_COSTS = ("mean", "pessimistic", "fixed")
"""How :func:`member_cost` aggregates an ensemble's per-member costs."""


class Prediction(Protocol):
    """What ``model.rollout`` returns."""

    obs: torch.Tensor
    """``[N, H, obs_dim]`` predicted observations ``o_{t+1} .. o_{t+H}``."""
    latent: torch.Tensor | None
    """``[N, H, L]`` latent states, or None for models without one."""
    gates: torch.Tensor | None
    """``[N, H, L]`` gate activations (GateL0RD only), else None."""
    # An ensemble's prediction also has ``members``: the same fields with a leading members
    # axis (``members.obs`` ``[K, N, H, obs_dim]``); ``obs`` is then the members' mean.


class DynamicsModel(Protocol):
    """A model the planner can roll out (the rollout protocol)."""

    def observe(self, obs_hist: torch.Tensor, act_hist: torch.Tensor) -> Any:
        """Filter the real past ``obs_hist [T+1, obs_dim]``, ``act_hist [T, A]`` into a state."""
        ...

    def rollout(
        self, o_t: torch.Tensor, action_seqs: torch.Tensor, state: Any = None
    ) -> Prediction:
        """Predict ``H`` steps from ``o_t [obs_dim]`` for ``action_seqs [N, H, A]``."""
        ...


class PlanningTask(Protocol):
    """A planning task (the planning-task protocol); only these members are used by the loop."""

    episode_steps: int
    """Maximum environment steps per episode."""
    horizon: int
    """Planning horizon H the optimizer should be built with."""

    def cost(self, pred_obs: torch.Tensor) -> torch.Tensor:
        """Map predicted observations ``[N, H, obs_dim]`` to costs ``[N]`` (lower is better)."""
        ...

    def success(self, info: dict[str, Any]) -> bool:
        """Whether the env's ``info`` after a step means the task is solved."""
        ...


class PredictedRollout(NamedTuple):
    """The model's prediction for the best sequence (row 0) and the best elites (rows 1..).

    Attributes:
        action_seqs: ``[k, H, A]`` the rolled-out sequences.
        obs: ``[k, H, obs_dim]`` predicted observations.
        latent: ``[k, H, L]`` latent states, or None.
        gates: ``[k, H, L]`` gate activations, or None.
        member_obs: ``[K, k, H, obs_dim]`` every member's prediction (ensembles), or None.
    """

    action_seqs: torch.Tensor
    obs: torch.Tensor
    latent: torch.Tensor | None
    gates: torch.Tensor | None
    member_obs: torch.Tensor | None = None


@dataclasses.dataclass(frozen=True, kw_only=True)
class StepRecord:
    """One MPC step, passed to ``on_step`` right after the env step."""

    t: int
    """Step index, starting at 0."""
    obs: np.ndarray
    """``[obs_dim]`` the observation the plan was made from (``o_t``)."""
    action: np.ndarray
    """``[A]`` float32 action executed."""
    next_obs: np.ndarray
    """``[obs_dim]`` observation after the step (``o_{t+1}``)."""
    reward: float
    """Env reward of the step (the planner does not use it)."""
    info: dict[str, Any]
    """The env's info dict after the step."""
    success: bool
    """``task.success(info)``."""
    plan: PlanResult
    """The optimizer's result for this step."""
    prediction: PredictedRollout | None
    """Predicted rollout of the best sequence and elites (only with ``record_predictions``)."""
    plan_ms: float
    """Wall time of ``model.observe`` plus ``optimizer.plan`` in milliseconds."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class EpisodeRecord:
    """Summary of one episode; :meth:`to_dict` is JSON-able."""

    seed: int
    """Seed passed to ``env.reset`` (and to ``optimizer.reset``)."""
    success: bool
    """Whether ``task.success`` held after some step."""
    steps: int
    """Environment steps taken."""
    ended_by: str
    """``"success"``, ``"terminated"``, ``"truncated"`` or ``"max_steps"``."""
    total_reward: float
    """Sum of env rewards."""
    ms_per_step: float
    """Mean planning time per step (``StepRecord.plan_ms``)."""
    costs: list[float]
    """Best planned cost per step (``nan`` for the random agent)."""
    final_info: dict[str, Any]
    """JSON-able subset of the last info dict."""

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict; non-finite floats become None."""
        out = dataclasses.asdict(self)
        out["costs"] = [c if math.isfinite(c) else None for c in self.costs]
        for key in ("total_reward", "ms_per_step"):
            out[key] = out[key] if math.isfinite(out[key]) else None
        return out


def run_episode(
    env: Any,
    model: DynamicsModel,
    task: PlanningTask,
    optimizer: Optimizer,
    *,
    seed: int,
    on_step: Callable[[StepRecord], None] | None = None,
    record_predictions: bool = False,
    ensemble_cost: str = "mean",
    kappa: float = 1.0,
) -> EpisodeRecord:
    """Run one receding-horizon episode (see the module docstring).

    Args:
        env: A built gymnasium env with a flat Box observation and ``[A]`` Box actions.
        model: Implements :class:`DynamicsModel`.
        task: Implements :class:`PlanningTask`; ``task.episode_steps`` bounds the episode.
        optimizer: Built for this task's horizon and the env's action bounds.
        seed: ``env.reset(seed=seed)`` and ``optimizer.reset(seed=seed)``, so an episode depends
            only on its seed.
        on_step: Called with a :class:`StepRecord` after every env step.
        record_predictions: Roll out the best sequence and a few elites once more per step and
            put the prediction into the :class:`StepRecord` (for plots and Rerun logs).
        ensemble_cost: How an ensemble's member costs are aggregated (:func:`member_cost`);
            unused for a single model.
        kappa: The std weight of ``"pessimistic"``.

    Returns:
        The :class:`EpisodeRecord`.

    Raises:
        ValueError: If the observation is not 1-D, the action sizes of env and optimizer
            disagree or ``ensemble_cost`` is unknown.
    """
    _check_ensemble_cost(ensemble_cost, kappa)
    assigned = ensemble_cost == "fixed" and hasattr(model, "rollout_assigned")
    predict_obs = None if hasattr(model, "members") else getattr(model, "predict_obs", None)
    episode_steps = int(task.episode_steps)
    act_dim = optimizer.act_dim
    space_shape = getattr(getattr(env, "action_space", None), "shape", None)
    if space_shape is not None and tuple(space_shape) != (act_dim,):
        raise ValueError(
            f"run_episode: env.action_space has shape {tuple(space_shape)} but the optimizer "
            f"plans [act_dim={act_dim}] actions"
        )
    obs, info = env.reset(seed=int(seed))
    if hasattr(task, "for_episode"):  # tasks with a per-episode goal bind it here
        task = task.for_episode(info)
    obs = np.asarray(obs, dtype=np.float32)
    if obs.ndim != 1:
        raise ValueError(f"run_episode: observations must be [obs_dim], got {obs.shape}")
    optimizer.reset(seed=int(seed))
    device, dtype = optimizer.device, optimizer.dtype
    obs_hist = torch.zeros(episode_steps + 1, obs.shape[0], device=device, dtype=dtype)
    act_hist = torch.zeros(episode_steps, act_dim, device=device, dtype=dtype)
    obs_hist[0] = torch.as_tensor(obs, device=device, dtype=dtype)

    success, ended_by, total_reward, t = False, "max_steps", 0.0, 0
    plan_ms: list[float] = []
    costs: list[float] = []
    for t in range(episode_steps):
        o_t = obs_hist[t]  # [obs_dim]
        with torch.no_grad():
            start = time.perf_counter()
            state = model.observe(obs_hist[: t + 1], act_hist[:t])

            def cost_fn(seqs: torch.Tensor, o_t: torch.Tensor = o_t, state: Any = state):
                if assigned:  # each candidate on its own member only
                    rows = torch.arange(seqs.shape[0], device=seqs.device)
                    pred = model.rollout_assigned(o_t, seqs, state, rows % model.size)
                    return task.cost(pred.obs)
                if predict_obs is not None:  # a single model: the observations only
                    return task.cost(predict_obs(o_t, seqs, state))
                pred = model.rollout(o_t, seqs, state)
                return member_cost(task.cost, pred, ensemble_cost, kappa)  # [N]

            result = optimizer.plan(cost_fn)
            elapsed_ms = (time.perf_counter() - start) * 1e3
            prediction = _predict(model, o_t, state, result) if record_predictions else None
        action = result.action.detach().cpu().numpy().astype(np.float32)
        next_obs, reward, terminated, truncated, info = env.step(action)
        next_obs = np.asarray(next_obs, dtype=np.float32)
        obs_hist[t + 1] = torch.as_tensor(next_obs, device=device, dtype=dtype)
        act_hist[t] = result.action.to(device=device, dtype=dtype)
        total_reward += float(reward)
        plan_ms.append(elapsed_ms)
        costs.append(float(result.best_cost))
        success = bool(task.success(info))
        if on_step is not None:
            on_step(
                StepRecord(
                    t=t,
                    obs=obs,
                    action=action,
                    next_obs=next_obs,
                    reward=float(reward),
                    info=info,
                    success=success,
                    plan=result,
                    prediction=prediction,
                    plan_ms=elapsed_ms,
                )
            )
        logger.debug("step %d: cost %.4g, %.1f ms", t, result.best_cost, elapsed_ms)
        obs = next_obs
        if success or terminated or truncated:
            ended_by = "success" if success else ("terminated" if terminated else "truncated")
            break
    steps = len(plan_ms)
    record = EpisodeRecord(
        seed=int(seed),
        success=success,
        steps=steps,
        ended_by=ended_by,
        total_reward=total_reward,
        ms_per_step=float(np.mean(plan_ms)) if plan_ms else math.nan,
        costs=costs,
        final_info=_jsonable(info) if isinstance(info, dict) else {},
    )
    logger.info(
        "episode seed=%d: success=%s after %d steps (%s), %.1f ms/step",
        record.seed,
        record.success,
        steps,
        ended_by,
        record.ms_per_step,
    )
    return record


def run_episodes(
    env: Any,
    model: DynamicsModel,
    task: PlanningTask,
    optimizer: Optimizer,
    *,
    seeds: Sequence[int],
    on_episode: Callable[[EpisodeRecord], None] | None = None,
    on_step: Callable[[StepRecord], None] | None = None,
    record_predictions: bool = False,
    ensemble_cost: str = "mean",
    kappa: float = 1.0,
) -> list[EpisodeRecord]:
    """Run :func:`run_episode` once per seed, in order.

    Args:
        env: A built gymnasium env, reused (reset) for every episode.
        model: Implements :class:`DynamicsModel`.
        task: Implements :class:`PlanningTask`.
        optimizer: The optimizer, reset for every episode.
        seeds: One episode per seed.
        on_episode: Called with each :class:`EpisodeRecord` (e.g. a progress bar update).
        on_step: Passed to :func:`run_episode`.
        record_predictions: Passed to :func:`run_episode`.
        ensemble_cost: Passed to :func:`run_episode`.
        kappa: Passed to :func:`run_episode`.

    Returns:
        The records, in the order of ``seeds``.
    """
    records = []
    for seed in seeds:
        record = run_episode(
            env,
            model,
            task,
            optimizer,
            seed=seed,
            on_step=on_step,
            record_predictions=record_predictions,
            ensemble_cost=ensemble_cost,
            kappa=kappa,
        )
        records.append(record)
        if on_episode is not None:
            on_episode(record)
    return records


def _check_ensemble_cost(how: str, kappa: float) -> None:
    if how not in ENSEMBLE_COSTS:
        raise ValueError(f"ensemble_cost must be one of {', '.join(ENSEMBLE_COSTS)}, got {how!r}")
    if not math.isfinite(kappa):
        raise ValueError(f"kappa must be a finite number, got {kappa}")


def member_cost(
    cost: Callable[[torch.Tensor], torch.Tensor],
    pred: Prediction,
    how: str = "mean",
    kappa: float = 1.0,
) -> torch.Tensor:
    """The planning cost ``[N]`` of a prediction, aggregated over an ensemble's members.

    Args:
        cost: The task cost, ``[M, H, obs_dim] -> [M]``, applied to each row independently.
        pred: A prediction; with ``members`` (``members.obs`` ``[K, N, H, obs_dim]``) the cost
            is computed per member trajectory, else it is ``cost(pred.obs)``.
        how: ``"mean"``: the mean over the members; ``"pessimistic"``: mean + ``kappa`` * std
            (the population std over the K members); ``"fixed"``: candidate n is costed on
            member n mod K only, for the whole horizon.
        kappa: The std weight of ``"pessimistic"``.

    Returns:
        ``[N]`` costs, lower is better.
    """
    members = getattr(pred, "members", None)
    if members is None:
        return cost(pred.obs)
    obs = members.obs  # [K, N, H, D]
    k, n = obs.shape[:2]
    if how == "fixed":
        rows = torch.arange(n, device=obs.device)
        return cost(obs[rows % k, rows])
    costs = cost(obs.reshape(k * n, *obs.shape[2:])).reshape(k, n)
    if how == "mean":
        return costs.mean(0)
    if how == "pessimistic":
        return costs.mean(0) + kappa * costs.std(0, correction=0)
    raise ValueError(f"ensemble_cost must be one of {', '.join(ENSEMBLE_COSTS)}, got {how!r}")


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion.

    Args:
        successes: Number of successes, ``0 <= successes <= n``.
        n: Number of trials, ``>= 1``.
        z: Standard-normal quantile (1.96 for 95%).

    Returns:
        ``(lo, hi)`` with ``0 <= lo <= successes / n <= hi <= 1``.

    Raises:
        ValueError: If ``n < 1``, ``successes`` is outside ``[0, n]`` or ``z <= 0``.
    """
    if n < 1:
        raise ValueError(f"wilson_interval: n must be >= 1, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: successes must be in [0, n={n}], got {successes}")
    if not z > 0:
        raise ValueError(f"wilson_interval: z must be > 0, got {z}")
    p = successes / n
    z2n = z * z / n
    denom = 1.0 + z2n
    center = (p + z2n / 2.0) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z2n / (4.0 * n))
    return max(0.0, center - half), min(1.0, center + half)


def summarize(records: Sequence[EpisodeRecord]) -> dict[str, Any]:
    """Aggregate episodes: success rate with a 95% Wilson interval and planning speed.

    Args:
        records: At least one :class:`EpisodeRecord`.

    Returns:
        ``{"num_episodes", "num_successes", "success_rate", "success_ci95": [lo, hi],
        "mean_steps", "ms_per_step"}``; ``ms_per_step`` is the mean over all steps.

    Raises:
        ValueError: If ``records`` is empty.
    """
    if not records:
        raise ValueError("summarize: records must contain at least one EpisodeRecord, got none")
    n = len(records)
    wins = sum(bool(r.success) for r in records)
    lo, hi = wilson_interval(wins, n)
    steps = sum(r.steps for r in records)
    timed = [(r.ms_per_step, r.steps) for r in records if r.steps and math.isfinite(r.ms_per_step)]
    ms = sum(m * s for m, s in timed) / sum(s for _, s in timed) if timed else None
    return {
        "num_episodes": n,
        "num_successes": wins,
        "success_rate": wins / n,
        "success_ci95": [lo, hi],
        "mean_steps": steps / n,
        "ms_per_step": ms,
    }


def _predict(model: DynamicsModel, o_t: torch.Tensor, state: Any, result: PlanResult):
    """One extra rollout of the best sequence and up to 3 elites ``[k, H, A]``."""
    seqs = torch.cat([result.best_seq[None], result.elites[:_NUM_RECORDED_ELITES]])
    pred = model.rollout(o_t, seqs, state)
    members = getattr(pred, "members", None)
    return PredictedRollout(
        action_seqs=seqs,
        obs=pred.obs,
        latent=getattr(pred, "latent", None),
        gates=getattr(pred, "gates", None),
        member_obs=None if members is None else members.obs,
    )


def _jsonable(value: Any) -> Any:
    """JSON-able copy of ``value``: scalars, small arrays, dicts, lists; the rest is dropped."""
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        if value.size > _MAX_INFO_ARRAY:
            return _DROP
        return _jsonable(value.tolist())
    if isinstance(value, dict):
        out = {str(k): _jsonable(v) for k, v in value.items()}
        return {k: v for k, v in out.items() if v is not _DROP}
    if isinstance(value, list | tuple):
        items = [_jsonable(v) for v in value]
        return _DROP if any(v is _DROP for v in items) else items
    return _DROP
