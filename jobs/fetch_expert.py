"""The APEX-style guided expert of Fetch Pick&Place, and the expert as a Fetch data source.

APEX (Pinneri et al., ICLR 2021, "Extracting strong policies for robotics tasks from zero-order
trajectory optimizers") plans with iCEM on the ground-truth simulator, lets a policy propose
candidates to the planner and pulls the planner towards the policy with a guidance cost of
adaptive weight. Its code is not released; this module's choices are:

Guided expert (:class:`GuidedExpert`): each step snapshots the live env's MuJoCo data and runs
iCEM (:class:`planner.icem.ICEM`, colored noise beta 3) on
:class:`environments.fetch.FetchSimulator` with the planning cost of :mod:`tasks.fetch`
(:func:`tasks.fetch.goal_cost`, ``|object - goal| + 0.1 |gripper - object|`` per step, in
float64 on the simulator's observations, summed over the horizon: :func:`task_costs`) plus the
guidance cost ``lambda * sum_t ||a_t - pi(s_t)||^2`` along the *whole* candidate: the simulator
returns the exact 25-dim state of every step (:func:`environments.fetch.full_state`), so
``pi(s_t)`` is the policy at the state that the candidate itself reaches. Proposals join the
first iteration's population (the optional ``proposals`` hook of ``ICEM.plan``): the policy's
own sequence, rolled out closed-loop in the simulator for the horizon (its guidance cost is 0),
and ``num_noisy_proposals`` copies with Gaussian noise (std ``proposal_noise``). iCEM's warm
start (the shifted elites) runs on, so consecutive steps of one trajectory share a plan. Default
budget: N = 32, H = 12, 2 iterations, 8 elites (:class:`ExpertConfig`).

Adaptive guidance weight (:func:`update_guidance_weight`), after every plan, on the task costs
(guidance excluded): if the policy's proposal is nearly as good as the best candidate,
``c_pi <= c_best + tolerance * |c_best|`` (tolerance 0.1), ``lambda <- min(factor * lambda,
lambda_max)``, else ``lambda <- max(lambda / factor, lambda_min)``; factor 2, lambda in
[3e-3, 0.3], start 0.05. It carries over from step to step and episode to episode.

Labels (:func:`plan_labels`): the expert *executes* the first action of its best candidate;
each plan also gives the first action of iCEM's final sampling mean ``mu`` (``"mean"``) and the
elites' mean first action (``"elites"``), the labels that distillation may clone instead
(:mod:`jobs.fetch_policy`).

As a data source of the Fetch datasets (:mod:`environments.fetch_data`, which takes any source
spec with ``make_actor(env)``): :class:`ExpertSource` names the expert of a distilled policy
checkpoint; each worker process turns it into an :class:`ExpertActor`, reset and reseeded per
episode from its seed; :func:`policy_sources` gives the sources of ``gatelord generate --task
fetch`` (the distilled policy and a share of its expert).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import torch

from core.files import file_sha256
from environments import fetch
from environments.fetch import ACT_DIM, STATE_DIM
from environments.fetch_mlp import FetchPolicy
from environments.fetch_sources import (
    FetchDataError,
    PolicySource,
    load_cached_policy,
    source_from_path,
)
from planner.icem import ICEM, ICEMConfig
from tasks.fetch import goal_cost

LABELS = ("best", "mean", "elites")
EXPERT_STREAM = 3  # second seed word of ExpertActor's rng (fetch_data uses 1 and 2)

__all__ = [
    "LABELS",
    "ExpertActor",
    "ExpertConfig",
    "ExpertSource",
    "GuidedExpert",
    "plan_labels",
    "policy_sources",
    "task_costs",
    "update_guidance_weight",
]


def update_guidance_weight(
    weight: float,
    policy_cost: float,
    best_cost: float,
    *,
    tolerance: float = 0.1,
    factor: float = 2.0,
    low: float = 3e-3,
    high: float = 0.3,
) -> float:
    """The adaptive guidance weight after one plan (see the module docstring).

    Args:
        weight: lambda before the plan.
        policy_cost: Task cost of the policy's own proposal.
        best_cost: Lowest task cost of any evaluated candidate.
        tolerance: Relative margin within which the proposal counts as nearly as good.
        factor: Multiplicative step.
        low: Lower bound of lambda.
        high: Upper bound of lambda.

    Returns:
        ``min(factor * weight, high)`` if ``policy_cost <= best_cost + tolerance * |best_cost|``,
        else ``max(weight / factor, low)``.
    """
    if math.isfinite(policy_cost) and policy_cost <= best_cost + tolerance * abs(best_cost):
        return min(weight * factor, high)
    return max(weight / factor, low)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExpertConfig:
    """Budget and guidance settings of :class:`GuidedExpert`."""

    num_samples: int = 32
    horizon: int = 12
    num_iterations: int = 2
    num_elites: int = 8
    noise_beta: float = 3.0
    num_noisy_proposals: int = 3
    proposal_noise: float = 0.1
    guidance_init: float = 0.05
    guidance_min: float = 3e-3
    guidance_max: float = 0.3
    guidance_factor: float = 2.0
    guidance_tolerance: float = 0.1

    def icem(self) -> ICEMConfig:
        """The :class:`planner.icem.ICEMConfig` of this budget."""
        return ICEMConfig(
            horizon=self.horizon,
            num_samples=self.num_samples,
            num_iterations=self.num_iterations,
            num_elites=self.num_elites,
            noise_beta=self.noise_beta,
            noise_backend="torch",
        )


def task_costs(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """``[N]`` planning cost of observations ``[N, H, 11]``: :func:`tasks.fetch.goal_cost` summed.

    Float64 numpy in and out (the cost's numpy path), summed over H in numpy.
    """
    return goal_cost(obs, goal).sum(-1)


def plan_labels(result) -> dict[str, np.ndarray]:
    """The candidate expert labels ``[4]`` (float32, in [-1, 1]) of one iCEM ``PlanResult``.

    ``best``: the first action of the lowest-cost sequence (the one executed); ``mean``: the
    first action of iCEM's final sampling mean ``mu``; ``elites``: the mean of the last
    iteration's elites' first actions.
    """
    out = {
        "best": result.action,
        "mean": result.mean[0],
        "elites": result.elites[:, 0].mean(0),
    }
    return {k: np.clip(v.numpy(), -1.0, 1.0).astype(np.float32) for k, v in out.items()}


class GuidedExpert:
    """Policy-guided iCEM on the ground truth of a live ``FetchPickAndPlacePO-v0`` env.

    Args:
        env: The env (wrapped or not); the expert reads its MuJoCo data and goal, never steps it.
        policy: The guiding policy (anything with ``act(state, goal)`` as
            :meth:`environments.fetch_mlp.FetchPolicy.act`), or None for plain iCEM (no
            proposals, no guidance).
        config: Budget and guidance settings.
        seed: Seed of the planner's generator.
    """

    def __init__(
        self,
        env: gym.Env,
        policy: FetchPolicy | None = None,
        config: ExpertConfig | None = None,
        seed: int = 0,
    ):
        self.env = env.unwrapped
        self.policy = policy
        self.config = config or ExpertConfig()
        self.sim = fetch.FetchSimulator(self.env.mj_model)
        self._scratch = mujoco.MjData(self.env.mj_model)
        low = torch.as_tensor(self.env.action_space.low, dtype=torch.float32)
        high = torch.as_tensor(self.env.action_space.high, dtype=torch.float32)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.optimizer = ICEM(self.config.icem(), low, high, self.generator)
        self.weight = self.config.guidance_init
        self.last: dict[str, Any] = {}

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (forget iCEM's warm start; the guidance weight carries over)."""
        self.optimizer.reset(seed)

    def policy_rollout(
        self, snapshot: mujoco.MjData, goal: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The policy's closed-loop actions ``[H, 4]`` from ``snapshot``, and obs ``[H, 11]``."""
        m, d, ids, h = self.sim.model, self._scratch, self.sim.ids, self.config.horizon
        mujoco.mj_copyData(d, m, snapshot)
        acts = np.empty((h, ACT_DIM), np.float32)
        obs = np.empty((h, fetch.OBS_DIM))
        state = np.empty(STATE_DIM)
        for t in range(h):
            fetch.full_state(m, d, ids, state)
            acts[t] = self.policy.act(state, goal)
            fetch.step(m, d, ids, acts[t])
            fetch.observe(d, ids, obs[t])
        return acts, obs

    def plan(self) -> np.ndarray:
        """Plan from the env's present; returns the action ``[4]`` (float32) to execute now.

        ``self.last`` holds the step's diagnostics: task costs of the plan, the best candidate
        and the policy proposal, the guidance weight used, and the number of evaluated sequences.
        """
        cfg = self.config
        snapshot = self.sim.snapshot(self.env.mj_data)
        goal = self.env.goal
        state0 = fetch.full_state(self.sim.model, snapshot, self.sim.ids)
        weight = self.weight if self.policy is not None else 0.0
        record = {"best_task": math.inf, "plan_task": math.inf, "plan_total": math.inf}

        def cost_fn(seqs: torch.Tensor) -> torch.Tensor:
            actions = seqs.numpy()
            obs, states = self.sim.rollout(snapshot, actions, return_states=True)
            task = task_costs(obs, goal)
            total = task.copy()
            if weight > 0.0:
                before = np.concatenate(
                    [np.broadcast_to(state0, (len(actions), 1, STATE_DIM)), states[:, :-1]], 1
                )
                pi = self.policy.act(before.reshape(-1, STATE_DIM), goal)
                pi = pi.reshape(actions.shape)
                total += weight * ((np.clip(actions, -1, 1) - pi) ** 2).sum((1, 2))
            i = int(np.argmin(total))
            if total[i] < record["plan_total"]:
                record.update(plan_total=float(total[i]), plan_task=float(task[i]))
            record["best_task"] = min(record["best_task"], float(task.min()))
            return torch.from_numpy(total)

        proposals = None
        policy_task = math.nan
        if self.policy is not None:
            acts, obs = self.policy_rollout(snapshot, goal)
            policy_task = float(task_costs(obs[None], goal)[0])
            noisy = acts + cfg.proposal_noise * self.rng_normal(
                (cfg.num_noisy_proposals, *acts.shape)
            )
            proposals = torch.from_numpy(np.concatenate([acts[None], noisy]).astype(np.float32))
        result = self.optimizer.plan(cost_fn, proposals=proposals)
        if self.policy is not None:
            self.weight = update_guidance_weight(
                self.weight,
                policy_task,
                record["best_task"],
                tolerance=cfg.guidance_tolerance,
                factor=cfg.guidance_factor,
                low=cfg.guidance_min,
                high=cfg.guidance_max,
            )
        self.last = {
            "plan_task": record["plan_task"],
            "best_task": record["best_task"],
            "policy_task": policy_task,
            "plan_total": float(result.best_cost),
            "weight": weight,
            "num_evaluated": int(result.num_evaluated),
            "best_seq": result.best_seq.numpy().copy(),
            "labels": plan_labels(result),
        }
        return result.action.numpy().astype(np.float32)

    def rng_normal(self, shape: tuple[int, ...]) -> np.ndarray:
        """Standard normal samples from the planner's generator."""
        return torch.randn(shape, generator=self.generator, dtype=torch.float64).numpy()


# --- the expert as a data source -----------------------------------------------------------
@dataclass(frozen=True)
class ExpertSource:
    """The guided expert of a distilled policy as a Fetch data source (a picklable source spec).

    Use as ``PolicySource("expert", ExpertSource(path), weight=w)``. Each worker process turns
    it once into an :class:`ExpertActor`: ``GuidedExpert(env, policy, config, seed=0)`` on the
    process's env, ``policy`` loaded from ``policy_path``. Its fingerprint (in the settings hash
    and ``meta["sources"]``) holds the checkpoint's sha256 and the config.

    Attributes:
        policy_path: the guiding policy's :mod:`environments.fetch_mlp` checkpoint (made
            absolute).
        config: the expert's :class:`ExpertConfig`; None takes ``ExpertConfig()`` as it is when
            the spec is fingerprinted and resolved.
    """

    policy_path: str
    config: Any = None

    def __post_init__(self):
        object.__setattr__(self, "policy_path", str(Path(self.policy_path).resolve()))

    def expert_config(self) -> ExpertConfig:
        """The :class:`ExpertConfig` the expert runs with."""
        return ExpertConfig() if self.config is None else self.config

    @property
    def fingerprint(self) -> str:
        """``expert-v1 sha256:<checkpoint> config:<ExpertConfig as JSON>``."""
        path = Path(self.policy_path)
        if not path.is_file():
            raise FetchDataError(f"expert policy checkpoint {path} does not exist")
        config = json.dumps(dataclasses.asdict(self.expert_config()), sort_keys=True)
        return f"expert-v1 sha256:{file_sha256(path)} config:{config}"

    def make_actor(self, env) -> ExpertActor:
        """The expert on ``env`` (the worker's env, which the episodes step)."""
        policy = load_cached_policy(self.policy_path)
        return ExpertActor(GuidedExpert(env, policy, self.expert_config(), seed=0))


class ExpertActor:
    """A :class:`GuidedExpert` as a data policy whose episodes depend only on their seed.

    :meth:`begin_episode` (called by ``fetch_data.run_episode`` right after ``env.reset``)
    resets the guidance weight to ``config.guidance_init``, forgets iCEM's warm start and
    reseeds the planner's generator from ``np.random.default_rng([seed, 3])``; :meth:`act` plans
    from the env's live MuJoCo data, which ``env.step`` and ``fetch_data.FastFetchStep`` both
    advance. So an expert episode is fixed by its seed; its actions get the episode's colored
    noise like any source's (the expert replans from wherever the noise took it).

    Args:
        expert: the guided expert.
    """

    def __init__(self, expert: GuidedExpert):
        self.expert = expert

    def begin_episode(self, env, seed: int) -> None:
        """Start the episode of env seed ``seed`` (``env`` must be the expert's env)."""
        if env.unwrapped is not self.expert.env:
            raise FetchDataError("ExpertActor: the episode's env is not the one the expert reads")
        rng = np.random.default_rng([int(seed), EXPERT_STREAM])
        self.expert.weight = self.expert.config.guidance_init
        self.expert.reset(int(rng.integers(2**63)))

    def act(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """``[1, 4]`` the expert's action now (``state [1, 25]``, ``goal [1, 3]``: the env's)."""
        return self.expert.plan()[None]

    __call__ = act


def policy_sources(
    path: str | Path, expert_share: float = 0.0, expert: ExpertConfig | None = None
) -> tuple[PolicySource, ...]:
    """The sources of ``gatelord generate --task fetch``: the distilled policy and its expert.

    Args:
        path: the distilled policy's checkpoint.
        expert_share: share of expert episodes in [0, 1]
            (:data:`environments.fetch_sources.EXPERT_SHARE` has the defaults per dataset):
            ``distilled`` gets weight ``1 - expert_share``, ``expert`` (:class:`ExpertSource`
            of the same checkpoint) ``expert_share``; a source of weight 0 is left out, so 0
            gives exactly :func:`environments.fetch_sources.source_from_path`'s single source.
        expert: the expert's :class:`ExpertConfig` (None: the default).

    Raises:
        FetchDataError: If the share is outside [0, 1] or the checkpoint does not exist.
    """
    share = float(expert_share)
    if not 0.0 <= share <= 1.0:
        raise FetchDataError(f"expert_share must be in [0, 1], got {expert_share!r}")
    distilled = source_from_path(path)
    sources = [dataclasses.replace(distilled, weight=1.0 - share)] if share < 1.0 else []
    if share > 0.0:
        sources.append(PolicySource("expert", ExpertSource(distilled.policy, expert), share))
    return tuple(sources)
