"""Diagnosing planning failures: is it the model or the planner? (``gatelord diagnose``).

:func:`diagnose_task` plans episodes exactly as ``gatelord plan`` does (the same MPC loop,
:func:`planner.run_episode`, the same model, optimizer, planner budget - the task's
``planner_defaults`` under the command-line options - and seeds) and checks every MPC step.
Tasks: Robot Remote Control (``rrc``) and Shepherd (``shepherd``) on their batched torch
simulators, and Fetch Pick&Place (``fetch``) on MuJoCo (``FetchSimulator`` of
:mod:`environments.fetch`, a state being an exact copy of the ``MjData``; the goal, hidden from
the observations, is bound per episode with :meth:`tasks.base.Task.for_episode`, for these
checks as for the MPC loop):

1. **Replay.** The best sequence of the step's plan (the one whose first action is executed)
   is replayed in the ground-truth simulator from the *true* env state before that step (a
   batch-1 rollout of ``env.simulator()`` from ``env.get_state()``).
2. **Costs.** ``imagined_cost`` is ``task.cost`` of the model's predicted observations for that
   sequence, ``real_cost`` is ``task.cost`` of the simulator's observations for the same
   actions, both over the whole horizon H.
3. **Success.** The imagined plan succeeds if the predicted observations show success
   (:meth:`tasks.base.Task.predicts_success`); the real plan succeeds if the simulator state
   says so (:meth:`tasks.base.Task.true_success`, what the env's ``info`` reports). Only the
   plan steps that the episode still has count (``h < episode_steps - t``): a success after
   the time limit would not be one.
4. **Divergence.** ``diverge_step`` is the first plan step ``h`` (0-based: the prediction of
   ``o_{t+h+1}``) where ``max |predicted - real|`` over the observation dims exceeds
   ``threshold`` (default :data:`DIVERGENCE_THRESHOLD` = 0.05 observation units; one step
   moves the agent by up to 0.1 arena units, in Shepherd 0.05 observation units in x; Fetch
   observations are metres, and 0.05 m is its success radius), and ``diverge_part`` the
   observation part with the largest difference at that step (``task.obs_parts``: Shepherd
   agent / sheep / cage / wall, RRC agent / robot, Fetch gripper / object / relative /
   fingers). A masked (hidden) sheep against a visible one always diverges.

The planner-error test re-plans with the **oracle** (:func:`environments.oracle.make_oracle`)
at two steps of every failed episode, ``start`` (t = 0) and ``lowest imagined cost`` (the step
whose best plan had the lowest imagined cost; once if that is t = 0): a fresh optimizer of the
same kind and budget (population, iterations, elites, horizon) makes one cold-start ``plan()``
call from the true state with the episode's seed - at t = 0 exactly what the MPC loop's first
call is - and its best sequence is replayed as above. The oracle's plan is also scored with
the model's eyes (``model_cost``: ``task.cost`` of the model's prediction for it from the
model's state at that step): ``model_prefers_oracle_plan`` (``model_cost <=`` the model's own
best imagined cost) says that the optimizer missed a plan its own objective prefers - the
planner's fault; where it is False the model rates a really succeeding plan worse than its own
failing one, so even a perfect optimizer of the model's objective would not pick it - the
model's fault.

Verdicts (:func:`verdict`), for an episode that did not succeed:

* **model error** - the model's predictions mislead the planner, in one of two ways:
  *optimistic* - at some step the model's imagined best plan succeeds, the same plan really
  fails, and imagined and real observations diverge at or before the imagined success (so the
  model's prediction, not the success test, is what was wrong); or *pessimistic* - at a
  re-planned step the oracle's plan really succeeds, the model's imagined best does not look
  like success, and the model rates the oracle's plan worse than its own best;
* **planner error** - at a re-planned step the oracle's plan really succeeds while the model's
  imagined best plan at that step does not look like success either, and the model itself
  rates the oracle's plan at least as good as its own best (the optimizer, with the same
  budget, missed a plan that its own objective prefers). With this preference test, a failure
  is blamed on the planner only where a better optimizer of the same model would have found
  the real solution;
* **both** - both of the above hold (at different steps);
* **unclear** - neither holds: the model never imagined a success that really failed, and the
  oracle did not find a succeeding plan at the checked steps (the failure may come from
  steps not re-planned, from the oracle's budget, or from an imagined success that really
  fails without the observations diverging).

An episode that succeeded gets **success**. With ``--model oracle`` imagined and real
observations are equal, so no episode can be a model error.

Symbols: H = horizon, A = act_dim, D = obs_dim.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch

from core.seeds import env_seeds
from environments.oracle import make_oracle
from jobs.planning import (
    build_optimizer,
    check_ensemble_cost,
    ensemble_settings,
    load_planning_model,
    planner_overrides,
    use_fast_tanh,
)
from jobs.recording import member_disagreement
from planner import OPTIMIZERS, run_episode, summarize
from planner.mpc import StepRecord
from tasks.base import Task, get_task

__all__ = [
    "DIVERGENCE_THRESHOLD",
    "OracleCheck",
    "PLANNER_CHOICES",
    "PlanCheck",
    "SCHEMA_VERSION",
    "VERDICTS",
    "check_step",
    "diagnose_task",
    "first_divergence",
    "is_misjudged",
    "is_model_error",
    "is_planner_error",
    "oracle_check",
    "oracle_steps",
    "replay",
    "summarize_diagnosis",
    "summary_line",
    "verdict",
    "verdict_table",
]

logger = logging.getLogger(__name__)

SCHEMA_VERSION = 1
DIVERGENCE_THRESHOLD = 0.05  # observation units (one step moves the agent <= 0.1 arena units)
VERDICTS = ("success", "model error", "planner error", "both", "unclear")
PLANNER_CHOICES = tuple(sorted(name for name in OPTIMIZERS if name != "random"))


@dataclasses.dataclass(frozen=True, kw_only=True)
class PlanCheck:
    """One MPC step's best plan, imagined by the model and replayed on the ground truth."""

    t: int
    """MPC step index."""
    planned_cost: float
    """The optimizer's best cost (as in ``gatelord plan``'s ``costs``)."""
    imagined_cost: float
    """``task.cost`` of the model's predicted observations of the best sequence."""
    real_cost: float
    """``task.cost`` of the simulator's observations of the same sequence."""
    imagined_success_step: int | None
    """First plan step whose predicted observations show success, or None."""
    real_success_step: int | None
    """First plan step at which the replay really succeeds, or None."""
    diverge_step: int | None
    """First plan step where predicted and real observations differ by > threshold, or None."""
    diverge_part: str | None
    """The observation part with the largest difference at ``diverge_step``, or None."""
    max_abs_diff: float
    """Largest ``|predicted - real|`` over the plan and all observation dims."""

    @property
    def imagined_success(self) -> bool:
        """The model's imagined best plan reaches success within the episode."""
        return self.imagined_success_step is not None

    @property
    def real_success(self) -> bool:
        """The same plan really reaches success within the episode."""
        return self.real_success_step is not None

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict; non-finite floats become None."""
        return _finite(dataclasses.asdict(self))


@dataclasses.dataclass(frozen=True, kw_only=True)
class OracleCheck:
    """The oracle's plan from the true state of one MPC step, with the same budget."""

    t: int
    """MPC step index."""
    why: str
    """``"start"`` or ``"lowest imagined cost"``."""
    oracle_cost: float
    """``task.cost`` of the simulator's observations of the oracle's best sequence."""
    oracle_success_step: int | None
    """First plan step at which the oracle's best plan really succeeds, or None."""
    imagined_success: bool
    """Whether the model's imagined best plan of this step looked like success."""
    model_cost: float
    """``task.cost`` of the model's prediction for the oracle's plan (from its state at t)."""
    model_best_cost: float
    """The model's imagined cost of its own best plan of this step (``PlanCheck``)."""

    @property
    def model_prefers_oracle_plan(self) -> bool:
        """The model rates the oracle's plan at least as good as its own best one."""
        return self.model_cost <= self.model_best_cost

    @property
    def oracle_success(self) -> bool:
        """The oracle's plan really reaches success within the episode."""
        return self.oracle_success_step is not None

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (with ``model_prefers_oracle_plan``); non-finite floats become None."""
        out = _finite(dataclasses.asdict(self))
        out["model_prefers_oracle_plan"] = self.model_prefers_oracle_plan
        return out


# --- the verdict ----------------------------------------------------------------------------
def is_model_error(check: PlanCheck) -> bool:
    """Imagined success, real failure, and the observations diverge by the imagined success."""
    return (
        check.imagined_success
        and not check.real_success
        and check.diverge_step is not None
        and check.diverge_step <= check.imagined_success_step
    )


def _oracle_finds_what_model_misses(check: OracleCheck) -> bool:
    return check.oracle_success and not check.imagined_success


def is_planner_error(check: OracleCheck) -> bool:
    """The optimizer missed a real solution that the model itself rates at least as good.

    The oracle's plan really succeeds, the model's imagined best does not look like success,
    and the model's imagined cost of the oracle's plan is <= that of its own best.
    """
    return _oracle_finds_what_model_misses(check) and check.model_prefers_oracle_plan


def is_misjudged(check: OracleCheck) -> bool:
    """Pessimistic model error: the model rates a real solution worse than its failing plan.

    The oracle's plan really succeeds, the model's imagined best does not look like success,
    and the model's imagined cost of the oracle's plan is above that of its own best.
    """
    return _oracle_finds_what_model_misses(check) and not check.model_prefers_oracle_plan


def verdict(
    success: bool, checks: Sequence[PlanCheck], oracle_checks: Sequence[OracleCheck]
) -> str:
    """The episode's verdict, one of :data:`VERDICTS` (defined in the module docstring).

    Args:
        success: whether the episode succeeded.
        checks: one :class:`PlanCheck` per MPC step.
        oracle_checks: the :class:`OracleCheck` of the re-planned steps.
    """
    if success:
        return "success"
    model = any(is_model_error(c) for c in checks) or any(is_misjudged(c) for c in oracle_checks)
    planner = any(is_planner_error(c) for c in oracle_checks)
    if model and planner:
        return "both"
    if model:
        return "model error"
    if planner:
        return "planner error"
    return "unclear"


# --- replay and comparison ------------------------------------------------------------------
class _TrueStates(gym.Wrapper):
    """Pass-through wrapper that keeps the env's full state before every step.

    ``states[t]`` is the true state from which the plan of MPC step ``t`` was made.
    """

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self.states = [self.env.unwrapped.get_state()]
        return out

    def step(self, action):
        out = self.env.step(action)
        self.states.append(self.env.unwrapped.get_state())
        return out


def replay(
    task: Task, simulator: Any, state: Any, action_seqs: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Step the ground-truth simulator from ``state`` through ``action_seqs`` ``[N, H, A]``.

    Returns:
        ``(obs [N, H, D], success [N, H] bool)``: observations and true success after each step.
    """
    actions = action_seqs.to(torch.float32)
    obs, success = [], []
    for h in range(actions.shape[1]):
        state = simulator.step(state, actions[:, h])
        obs.append(simulator.observe(state))
        success.append(task.true_success(simulator, state))
    return torch.stack(obs, dim=1), torch.stack(success, dim=1)


def first_divergence(
    task: Task, pred_obs: torch.Tensor, real_obs: torch.Tensor, threshold: float
) -> tuple[int | None, str | None, float]:
    """Where predicted and real observations ``[H, D]`` first differ by more than ``threshold``.

    Returns:
        ``(step, part, max_abs_diff)``: the first plan step with ``max |pred - real| >
        threshold`` (NaN counts as different), the ``task.obs_parts`` entry with the largest
        difference there (None, None if they never diverge), and the largest difference over
        the whole plan.
    """
    diff = torch.nan_to_num((pred_obs - real_obs).abs(), nan=math.inf)  # [H, D]
    names = list(task.obs_parts)
    per_part = torch.stack([diff[:, a:b].amax(dim=-1) for a, b in task.obs_parts.values()])
    worst = per_part.amax(dim=0)  # [H]
    over = (worst > threshold).nonzero().flatten()
    max_diff = float(worst.max()) if worst.numel() else 0.0
    if over.numel() == 0:
        return None, None, max_diff
    step = int(over[0])
    return step, names[int(per_part[:, step].argmax())], max_diff


def _first(flags: torch.Tensor, limit: int) -> int | None:
    """Index of the first True among ``flags[:limit]`` (``[H]`` bool), or None."""
    hits = flags[:limit].nonzero().flatten()
    return int(hits[0]) if hits.numel() else None


def check_step(
    task: Task, simulator: Any, step: StepRecord, state: Any, *, threshold: float
) -> tuple[PlanCheck, torch.Tensor]:
    """Compare the imagined and the real future of one MPC step's best plan.

    Args:
        task: the task.
        simulator: the env's ground-truth simulator.
        step: the MPC step, recorded with ``record_predictions=True``.
        state: the true env state before the step (batch 1).
        threshold: see :func:`first_divergence`.

    Returns:
        ``(PlanCheck, real_obs [H, D])``.
    """
    seq = step.prediction.action_seqs[:1].detach().cpu().float()  # [1, H, A] the best sequence
    pred = step.prediction.obs[:1].detach().cpu().float()  # [1, H, D]
    real, real_success = replay(task, simulator, state, seq)
    remaining = int(task.episode_steps) - step.t
    diverge_step, part, max_diff = first_divergence(task, pred[0], real[0], threshold)
    check = PlanCheck(
        t=step.t,
        planned_cost=float(step.plan.best_cost),
        imagined_cost=float(task.cost(pred)[0]),
        real_cost=float(task.cost(real)[0]),
        imagined_success_step=_first(task.predicts_success(pred, seq)[0], remaining),
        real_success_step=_first(real_success[0], remaining),
        diverge_step=diverge_step,
        diverge_part=part,
        max_abs_diff=max_diff,
    )
    return check, real[0]


def oracle_steps(checks: Sequence[PlanCheck]) -> dict[int, str]:
    """The steps to re-plan with the oracle: ``{0: "start", t*: "lowest imagined cost"}``."""
    chosen = {0: "start"}
    finite = [c for c in checks if math.isfinite(c.imagined_cost)]
    if finite:
        best = min(finite, key=lambda c: c.imagined_cost).t
        chosen.setdefault(best, "lowest imagined cost")
    return chosen


def oracle_check(
    task: Task,
    oracle: Any,
    optimizer: Any,
    state: Any,
    check: PlanCheck,
    *,
    why: str,
    seed: int,
    imagine: Callable[[torch.Tensor], torch.Tensor],
) -> OracleCheck:
    """One cold-start oracle ``plan()`` from the true ``state`` of ``check.t``, replayed.

    Args:
        task: the task.
        oracle: the ground-truth model of the env (:func:`environments.oracle.make_oracle`:
            ``.sim`` its simulator, ``rollout(o_t, seqs, state)`` from a simulator state).
        optimizer: a fresh optimizer of the MPC loop's kind and budget (reset here).
        state: the true env state before step ``check.t`` (batch 1).
        check: the step's :class:`PlanCheck`.
        why: why this step is re-planned (``"start"``, ``"lowest imagined cost"``).
        seed: reseeds the optimizer (the episode's seed).
        imagine: ``action_seqs [1, H, A] -> [1, H, D]`` the model's prediction from its state
            at ``check.t``, to score the oracle's plan with the model's eyes.
    """
    o_t = oracle.sim.observe(state)[0]  # [D]
    optimizer.reset(seed=seed)

    def cost_fn(seqs: torch.Tensor) -> torch.Tensor:
        return task.cost(oracle.rollout(o_t, seqs, state).obs)  # [N]

    with torch.no_grad():
        result = optimizer.plan(cost_fn)
    seq = result.best_seq[None].detach().cpu().float()  # [1, H, A]
    real, real_success = replay(task, oracle.sim, state, seq)
    return OracleCheck(
        t=check.t,
        why=why,
        oracle_cost=float(task.cost(real)[0]),
        oracle_success_step=_first(real_success[0], int(task.episode_steps) - check.t),
        imagined_success=check.imagined_success,
        model_cost=float(task.cost(imagine(seq).detach().cpu().float())[0]),
        model_best_cost=check.imagined_cost,
    )


class _History:
    """The real observations and actions of an episode, to re-create the model's state."""

    def __init__(self) -> None:
        self.obs: list[torch.Tensor] = []
        self.act: list[torch.Tensor] = []

    def add(self, step: StepRecord) -> None:
        self.obs.append(torch.as_tensor(step.obs, dtype=torch.float32))
        self.act.append(torch.as_tensor(step.action, dtype=torch.float32))

    def imagine(
        self, model: Any, env: _TrueStates, t: int
    ) -> Callable[[torch.Tensor], torch.Tensor]:
        """``seqs [1, H, A] -> [1, H, D]``: the model's prediction from its state at step ``t``.

        The env is put back into its true state of step ``t`` first, so that a model that
        reads the env in ``observe`` (the oracle) sees what it saw then.
        """
        env.unwrapped.set_state(env.states[t])
        obs_hist = torch.stack(self.obs[: t + 1])  # [t+1, D]
        act_hist = torch.stack(self.act[:t]) if t else obs_hist.new_zeros(0, len(self.act[0]))
        with torch.no_grad():
            state = model.observe(obs_hist, act_hist)
        return lambda seqs: model.rollout(obs_hist[t], seqs, state).obs


# --- the job --------------------------------------------------------------------------------
def _validate(task_name: str, model_spec: str, planner: str, episodes: int, horizon, threshold):
    task = get_task(task_name)
    if model_spec == "random":
        raise ValueError(
            "diagnose: --model must be 'oracle' or a checkpoint file, got 'random' "
            "(random actions have no imagined plan)"
        )
    if planner not in PLANNER_CHOICES:
        raise ValueError(
            f"diagnose: unknown planner {planner!r}; choose one of {', '.join(PLANNER_CHOICES)}"
        )
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"diagnose: episodes must be a positive integer, got {episodes!r}")
    if horizon is not None and horizon < 2:
        raise ValueError(f"diagnose: horizon must be >= 2, got {horizon}")
    if not threshold > 0:
        raise ValueError(f"diagnose: threshold must be > 0, got {threshold}")
    return task


def _diagnose_episode(
    env: _TrueStates,
    model: Any,
    task: Task,
    optimizer: Any,
    oracle_optimizer: Any,
    *,
    index: int,
    seed: int,
    threshold: float,
    recorder: Any = None,
    ensemble_cost: str = "mean",
    kappa: float = 1.0,
) -> tuple[dict[str, Any], Any]:
    """Run one MPC episode, check every step, re-plan with the oracle if it failed.

    The MPC loop binds its own copy of the task to the episode's goal after ``env.reset``
    (:meth:`tasks.base.Task.for_episode`); the checks here use the same binding, from a reset
    with the same seed (deterministic per seed) before the episode runs.

    Returns:
        (the episode's JSON-able dict with its verdict, its ``planner.EpisodeRecord``).
    """
    _, info = env.reset(seed=seed)  # the episode's goal; run_episode resets with the same seed
    if recorder is not None:
        recorder.start_episode(index, seed, env)
    episode_task = task.for_episode(info)
    simulator = env.unwrapped.simulator()
    checks: list[PlanCheck] = []
    history = _History()

    disagreement: list[float] = []

    def on_step(step: StepRecord) -> None:
        history.add(step)
        if step.prediction.member_obs is not None:
            disagreement.append(member_disagreement(step.prediction.member_obs[:, 0]))
        check, real_obs = check_step(
            episode_task, simulator, step, env.states[step.t], threshold=threshold
        )
        checks.append(check)
        if recorder is not None:
            recorder.log_step(step, env)
            diverge = -1 if check.diverge_step is None else check.diverge_step
            scalars = {
                "imagined_cost": check.imagined_cost,
                "real_cost": check.real_cost,
                "diverge_step": diverge,
            }
            recorder.log_replay(step.t, step.obs, real_obs.numpy(), scalars)

    record = run_episode(
        env, model, task, optimizer, seed=seed, on_step=on_step, record_predictions=True,
        ensemble_cost=ensemble_cost, kappa=kappa,
    )  # fmt: skip
    oracle_checks: list[OracleCheck] = []
    if not record.success:
        oracle = make_oracle(env)
        for t, why in oracle_steps(checks).items():
            oracle_checks.append(
                oracle_check(
                    episode_task,
                    oracle,
                    oracle_optimizer,
                    env.states[t],
                    checks[t],
                    why=why,
                    seed=seed,
                    imagine=history.imagine(model, env, t),
                )  # fmt: skip
            )
    result = verdict(record.success, checks, oracle_checks)
    logger.info("episode seed=%d: %s", seed, result)
    members = {} if not disagreement else {
        "member_disagreement": [_or_none(d) for d in disagreement],
        "mean_member_disagreement": _or_none(_mean(disagreement)),
    }
    return {
        **members,
        **record.to_dict(),
        "verdict": result,
        "model_error_steps": [c.t for c in checks if is_model_error(c)],
        "misjudged_steps": [c.t for c in oracle_checks if is_misjudged(c)],
        "planner_error_steps": [c.t for c in oracle_checks if is_planner_error(c)],
        "plan_checks": [c.to_dict() for c in checks],
        "oracle_checks": [c.to_dict() for c in oracle_checks],
    }, record


def diagnose_task(
    task_name: str,
    model_spec: str,
    *,
    planner: str = "icem",
    episodes: int = 5,
    seed: int = 0,
    population: int | None = None,
    horizon: int | None = None,
    iterations: int | None = None,
    elites: int | None = None,
    threshold: float = DIVERGENCE_THRESHOLD,
    rerun: str | Path | None = None,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
    make_model: Callable[[gym.Env], Any] | None = None,
    ensemble_cost: str = "mean",
    kappa: float = 1.0,
    fast_tanh: bool = False,
) -> dict[str, Any]:
    """Plan and diagnose ``episodes`` episodes; returns the results dict.

    Args:
        task_name: ``rrc``, ``shepherd`` or ``fetch``.
        model_spec: ``oracle`` or a checkpoint path (as ``gatelord plan --model``).
        planner: ``icem``, ``cem`` or ``random_shooting``.
        episodes: number of episodes (>= 1); episode ``i`` uses env seed ``seed * 1000 + i``,
            as ``gatelord plan`` does, so the episodes are the ones ``plan`` ran.
        seed: base seed.
        population: candidates per iteration N (default: the task's ``planner_defaults``,
            else 256; Fetch 40).
        horizon: planning horizon (default: the task's).
        iterations: optimizer iterations (iCEM/CEM; default: the task's, else 3).
        elites: number of elites (default 10).
        threshold: divergence threshold in observation units (see :func:`first_divergence`).
        rerun: write a Rerun recording with imagined and real best plans to this ``.rrd`` file.
        on_episode: called with each episode's dict (with its ``verdict``).
        make_model: builds the model (rollout protocol) from the planning env, instead of
            loading ``model_spec`` (which then only names it), e.g. a wrapped oracle in tests.
        ensemble_cost: for an ensemble checkpoint, the aggregation of the member costs (as
            ``gatelord plan``); the episodes then also hold ``member_disagreement`` (per MPC
            step, :func:`jobs.recording.member_disagreement` of the members' predictions for
            the executed best plan) and ``mean_member_disagreement``, the summary its mean
            over all steps.
        kappa: the std weight of ``pessimistic``.
        fast_tanh: plan with the model's fast tanh (as ``gatelord plan --fast-tanh``; the
            results then hold ``"fast_tanh": true``); the oracle replays are unaffected.

    Returns:
        ``{"schema_version", "kind": "diagnose", "task", "model", "checkpoint", ...,
        "planner", "planner_config", "seed", "seeds", "divergence_threshold",
        "oracle_replan_steps", "summary", "episodes", "wall_s"}``; ``summary`` holds the
        success rate with its 95% interval, the verdict counts and mean imagined/real costs.

    Raises:
        ValueError: bad settings (unknown task or planner, ``episodes < 1``, ...), before any
            episode runs.
    """
    task = _validate(task_name, model_spec, planner, episodes, horizon, threshold)
    check_ensemble_cost(ensemble_cost, kappa)
    horizon = task.horizon if horizon is None else horizon
    # the task's budget under the command-line options, as gatelord plan
    overrides = planner_overrides(planner, population, iterations, elites, task.planner_defaults)
    env = _TrueStates(task.make_env(planning=True))
    optimizer = build_optimizer(env, planner, horizon, seed, overrides)
    oracle_optimizer = build_optimizer(env, planner, horizon, seed, overrides)
    if make_model is None:
        model, model_info = load_planning_model(model_spec, task, env, fast_tanh=fast_tanh)
    else:
        model = make_model(env)
        model_info = {"model": model_spec, "checkpoint": None, "checkpoint_sha256": None}
        if fast_tanh:
            use_fast_tanh(model, model_info)
    seeds = env_seeds(seed, episodes)
    recorder = None
    if rerun is not None:
        from jobs.recording import EpisodeRecorder

        recorder = EpisodeRecorder(task, rerun)
    start = time.perf_counter()
    episode_dicts, records = [], []
    try:
        for index, s in enumerate(seeds):
            out, record = _diagnose_episode(
                env, model, task, optimizer, oracle_optimizer,
                index=index, seed=s, threshold=threshold, recorder=recorder,
                ensemble_cost=ensemble_cost, kappa=kappa,
            )  # fmt: skip
            if recorder is not None:
                recorder.end_episode(record)
            episode_dicts.append(out)
            records.append(record)
            if on_episode is not None:
                on_episode(out)
    finally:
        if recorder is not None:
            recorder.close()
    return {
        "schema_version": SCHEMA_VERSION,
        "kind": "diagnose",
        "task": task.name,
        **model_info,
        **ensemble_settings(model_info, ensemble_cost, kappa),
        "planner": planner,
        "planner_config": {"horizon": horizon, **overrides},
        "seed": seed,
        "seeds": seeds,
        "divergence_threshold": threshold,
        "oracle_replan_steps": "start (t = 0) and the step with the lowest imagined cost, one "
        "cold-start plan() each with the same budget, in failed episodes only",
        "summary": summarize_diagnosis(records, episode_dicts),
        "wall_s": time.perf_counter() - start,
        "episodes": episode_dicts,
        "torch_threads": torch.get_num_threads(),
    }


# --- summaries ------------------------------------------------------------------------------
def summarize_diagnosis(records: Sequence[Any], episodes: Sequence[dict]) -> dict[str, Any]:
    """Success rate (as ``gatelord plan``), verdict counts and per-step cost statistics.

    Args:
        records: the episodes' ``planner.EpisodeRecord``.
        episodes: the episodes' dicts from :func:`diagnose_task`.

    Returns:
        ``summarize(records)`` plus ``verdicts`` ({verdict: count} over :data:`VERDICTS`),
        ``mean_imagined_cost`` / ``mean_real_cost`` (over all MPC steps), ``steps_diverging``
        (fraction of steps whose best plan diverges), ``first_divergent_part`` ({part:
        steps}) and ``model_error_kinds`` (episodes with an optimistic / a pessimistic model
        error, see the module docstring; an episode may have both).
    """
    summary = summarize(records)
    summary["verdicts"] = {v: sum(e["verdict"] == v for e in episodes) for v in VERDICTS}
    steps = [c for e in episodes for c in e["plan_checks"]]
    for key in ("imagined_cost", "real_cost"):
        values = [c[key] for c in steps if c[key] is not None]
        summary[f"mean_{key}"] = sum(values) / len(values) if values else None
    summary["model_error_kinds"] = {
        "optimistic": sum(bool(e["model_error_steps"]) for e in episodes),
        "pessimistic": sum(bool(e["misjudged_steps"]) for e in episodes),
    }
    spread = [d for e in episodes for d in e.get("member_disagreement", []) if d is not None]
    if spread:
        summary["mean_member_disagreement"] = _mean(spread)
    parts = [c["diverge_part"] for c in steps if c["diverge_part"] is not None]
    summary["steps_diverging"] = len(parts) / len(steps) if steps else None
    summary["first_divergent_part"] = {p: parts.count(p) for p in sorted(set(parts))}
    return summary


def summary_line(results: dict[str, Any]) -> str:
    """One line: successes, verdict counts of the failures, mean imagined vs real cost."""
    s = results["summary"]
    v, pe = s["verdicts"], s["model_error_kinds"]
    failures = ", ".join(f"{name} {v[name]}" for name in VERDICTS[1:])

    def fmt(x):
        return "-" if x is None else f"{x:.1f}"

    return (
        f"{results['task']} {results['model']} ({results['planner']}): "
        f"{s['num_successes']}/{s['num_episodes']} episodes succeeded; failures: {failures} "
        f"(episodes with an optimistic model error: {pe['optimistic']}, pessimistic: "
        f"{pe['pessimistic']}); "
        f"mean cost per step imagined {fmt(s['mean_imagined_cost'])} vs real "
        f"{fmt(s['mean_real_cost'])}; best plans diverging in "
        f"{fmt(100 * s['steps_diverging'] if s['steps_diverging'] is not None else None)}% of "
        "steps"
        + (f"; member disagreement {s['mean_member_disagreement']:.4f} per step"
           if "mean_member_disagreement" in s else "")
    )  # fmt: skip


def verdict_table(results: dict[str, Any]) -> str:
    """Markdown table of the verdict counts (and shares) over the episodes."""
    s = results["summary"]
    n = s["num_episodes"]
    lines = ["| verdict | episodes | share |", "|---|---:|---:|"]
    for name in VERDICTS:
        count = s["verdicts"][name]
        lines.append(f"| {name} | {count} | {count / n:.2f} |")
    return "\n".join(lines) + "\n"


def _mean(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else math.nan


def _or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _finite(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}
