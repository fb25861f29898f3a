"""Baseline optimizers with the :class:`~planner.base.Optimizer` interface.

Symbols: N = candidates per iteration, H = horizon, A = act_dim, E = num_elites.

* :class:`CEM`: the plain cross-entropy method. Gaussian white noise around the mean, a fixed
  population, no elites carried between iterations or steps; the mean is warm-started by a
  one-step shift like iCEM's (``warm_start=False`` restarts it at the bounds' centre).
* :class:`RandomShooting`: N uniform sequences within the bounds, one evaluation, best wins.
* :class:`RandomActions`: ignores the cost and returns a uniform random action (the "random
  policy" baseline); it never calls ``cost_fn``.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import torch

from planner.base import (
    CostFn,
    Optimizer,
    PlanResult,
    _BestTracker,
    _check_bool,
    _check_int,
    _check_real,
    _select_elites,
)

__all__ = [
    "CEM",
    "CEMConfig",
    "RandomActions",
    "RandomActionsConfig",
    "RandomShooting",
    "RandomShootingConfig",
]

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, kw_only=True)
class CEMConfig:
    """Hyperparameters of :class:`CEM`."""

    horizon: int
    """H, planned steps per sequence; at least 1."""
    num_samples: int = 256
    """N, sequences sampled in every iteration."""
    num_iterations: int = 3
    """I, iterations per MPC step."""
    num_elites: int = 10
    """E, lowest-cost candidates that update the sampling distribution."""
    alpha: float = 0.1
    """Momentum: weight of the old mean/std in each update, in [0, 1)."""
    init_std: float = 0.5
    """Initial sampling std per step, as a fraction of the bounds' half-width."""
    min_std: float = 0.0
    """Lower limit on the sampling std, as a fraction of the bounds' half-width."""
    warm_start: bool = True
    """Start each step from the previous step's mean shifted by one step."""

    def __post_init__(self) -> None:
        owner = type(self).__name__
        _check_int(owner, "horizon", self.horizon, 1)
        _check_int(owner, "num_samples", self.num_samples, 1)
        _check_int(owner, "num_iterations", self.num_iterations, 1)
        _check_int(owner, "num_elites", self.num_elites, 1)
        if self.num_samples < self.num_elites:
            raise ValueError(
                f"{owner}: num_samples ({self.num_samples}) must be >= num_elites "
                f"({self.num_elites})"
            )
        _check_real(owner, "alpha", self.alpha, 0.0, 1.0, high_open=True)
        _check_real(
            owner, "init_std", self.init_std, 0.0, float("inf"), low_open=True, high_open=True
        )
        _check_real(owner, "min_std", self.min_std, 0.0, float("inf"), high_open=True)
        if self.min_std > self.init_std:
            raise ValueError(
                f"{owner}: min_std ({self.min_std}) must be <= init_std ({self.init_std})"
            )
        _check_bool(owner, "warm_start", self.warm_start)


class CEM(Optimizer):
    """Plain cross-entropy method with Gaussian white noise.

    Args:
        config: Hyperparameters.
        action_low: ``[A]`` lower action bounds.
        action_high: ``[A]`` upper action bounds.
        generator: The only source of randomness.
    """

    def __init__(
        self,
        config: CEMConfig,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        generator: torch.Generator,
    ) -> None:
        if not isinstance(config, CEMConfig):
            raise TypeError(f"CEM: config must be a CEMConfig, got {type(config).__name__}")
        super().__init__(config.horizon, action_low, action_high, generator)
        self.config = config
        shape = (self.horizon, self.act_dim)
        self._init_std = (config.init_std * self.half_width).expand(shape).clone()  # [H, A]
        self._min_std = (config.min_std * self.half_width).expand(shape).clone()  # [H, A]
        self._reset_state()

    def _reset_state(self) -> None:
        self._mean = self.center.expand(self.horizon, self.act_dim).clone()  # [H, A]
        self._planned = False

    def plan(self, cost_fn: CostFn) -> PlanResult:
        """Run the CEM iterations of one MPC step.

        Args:
            cost_fn: Maps ``[N, H, A]`` action sequences to ``[N]`` costs (lower is better).

        Returns:
            The :class:`~planner.base.PlanResult`; ``action`` is ``best_seq[0]``.

        Raises:
            ValueError: If ``cost_fn`` returns a tensor that is not ``[N]``.
        """
        cfg = self.config
        if self._planned and cfg.warm_start:
            self._mean = torch.cat([self._mean[1:], self.center[None]])  # [H, A]
        elif self._planned:
            self._mean = self.center.expand(self.horizon, self.act_dim).clone()
        std = self._init_std.clone()  # [H, A]
        best = _BestTracker()
        a = cfg.alpha
        for _ in range(cfg.num_iterations):
            noise = self._randn(cfg.num_samples, self.horizon, self.act_dim)  # [N, H, A]
            population = self._clip(self._mean + std * noise)  # [N, H, A]
            costs = self._evaluate(cost_fn, population)  # [N]
            best.update(population, costs)
            elites, elite_costs = _select_elites(population, costs, cfg.num_elites)
            self._mean = a * self._mean + (1 - a) * elites.mean(dim=0)
            std = torch.maximum(a * std + (1 - a) * elites.std(dim=0, correction=0), self._min_std)
        self._planned = True
        best_seq, best_cost = best.result(self._mean, "CEM")
        return PlanResult(
            action=best_seq[0].clone(),
            best_seq=best_seq,
            best_cost=best_cost,
            elites=elites.clone(),
            elite_costs=elite_costs.clone(),
            mean=self._mean.clone(),
            num_evaluated=cfg.num_samples * cfg.num_iterations,
        )


@dataclasses.dataclass(frozen=True, kw_only=True)
class RandomShootingConfig:
    """Hyperparameters of :class:`RandomShooting`."""

    horizon: int
    """H, planned steps per sequence; at least 1."""
    num_samples: int = 256
    """N, uniform sequences evaluated per MPC step."""
    num_elites: int = 10
    """E, lowest-cost sequences reported in the result (they influence nothing)."""

    def __post_init__(self) -> None:
        owner = type(self).__name__
        _check_int(owner, "horizon", self.horizon, 1)
        _check_int(owner, "num_samples", self.num_samples, 1)
        _check_int(owner, "num_elites", self.num_elites, 1)
        if self.num_samples < self.num_elites:
            raise ValueError(
                f"{owner}: num_samples ({self.num_samples}) must be >= num_elites "
                f"({self.num_elites})"
            )


class RandomShooting(Optimizer):
    """Random shooting: the best of N uniform sequences; no state between steps.

    Args:
        config: Hyperparameters.
        action_low: ``[A]`` lower action bounds.
        action_high: ``[A]`` upper action bounds.
        generator: The only source of randomness.
    """

    def __init__(
        self,
        config: RandomShootingConfig,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        generator: torch.Generator,
    ) -> None:
        if not isinstance(config, RandomShootingConfig):
            raise TypeError(
                f"RandomShooting: config must be a RandomShootingConfig, got "
                f"{type(config).__name__}"
            )
        super().__init__(config.horizon, action_low, action_high, generator)
        self.config = config

    def plan(self, cost_fn: CostFn) -> PlanResult:
        """Evaluate N uniform sequences and return the best.

        Args:
            cost_fn: Maps ``[N, H, A]`` action sequences to ``[N]`` costs (lower is better).

        Returns:
            The :class:`~planner.base.PlanResult`; ``mean`` is the elites' mean.

        Raises:
            ValueError: If ``cost_fn`` returns a tensor that is not ``[N]``.
        """
        population = self._uniform(self.config.num_samples)  # [N, H, A]
        costs = self._evaluate(cost_fn, population)  # [N]
        best = _BestTracker()
        best.update(population, costs)
        elites, elite_costs = _select_elites(population, costs, self.config.num_elites)
        mean = elites.mean(dim=0)  # [H, A]
        best_seq, best_cost = best.result(population[0], "RandomShooting")
        return PlanResult(
            action=best_seq[0].clone(),
            best_seq=best_seq,
            best_cost=best_cost,
            elites=elites,
            elite_costs=elite_costs,
            mean=mean,
            num_evaluated=self.config.num_samples,
        )


@dataclasses.dataclass(frozen=True, kw_only=True)
class RandomActionsConfig:
    """Settings of :class:`RandomActions`."""

    horizon: int = 1
    """H, length of the random sequence reported as ``best_seq`` (its first step is executed)."""

    def __post_init__(self) -> None:
        _check_int(type(self).__name__, "horizon", self.horizon, 1)


class RandomActions(Optimizer):
    """The random-policy baseline: a uniform random action; ``cost_fn`` is never called.

    ``best_cost`` is ``nan`` and ``elites`` is empty (``[0, H, A]``).

    Args:
        config: Settings.
        action_low: ``[A]`` lower action bounds.
        action_high: ``[A]`` upper action bounds.
        generator: The only source of randomness.
    """

    def __init__(
        self,
        config: RandomActionsConfig,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        generator: torch.Generator,
    ) -> None:
        if not isinstance(config, RandomActionsConfig):
            raise TypeError(
                f"RandomActions: config must be a RandomActionsConfig, got {type(config).__name__}"
            )
        super().__init__(config.horizon, action_low, action_high, generator)
        self.config = config

    def plan(self, cost_fn: CostFn) -> PlanResult:
        """Return a uniform random sequence without evaluating ``cost_fn``.

        Args:
            cost_fn: Ignored.

        Returns:
            The :class:`~planner.base.PlanResult` with ``num_evaluated == 0``.
        """
        seq = self._uniform(1)[0]  # [H, A]
        return PlanResult(
            action=seq[0].clone(),
            best_seq=seq,
            best_cost=math.nan,
            elites=seq.new_zeros(0, self.horizon, self.act_dim),
            elite_costs=seq.new_zeros(0),
            mean=self.center.expand(self.horizon, self.act_dim).clone(),
            num_evaluated=0,
        )
