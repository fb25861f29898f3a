"""Shared pieces of the action-sequence optimizers: the result type and the base class.

Symbols: N = candidate sequences per evaluation, H = horizon, A = act_dim, E = elites.

An optimizer sees only a cost function ``cost_fn(action_seqs [N, H, A]) -> costs [N]`` (lower is
better) plus box bounds on the actions; it knows nothing about models or tasks. Every
optimizer (:class:`~planner.icem.ICEM`, :class:`~planner.baselines.CEM`,
:class:`~planner.baselines.RandomShooting`, :class:`~planner.baselines.RandomActions`) has the
same interface:

* ``Cls(config, action_low [A], action_high [A], generator)`` builds it;
* ``reset(seed=None)`` starts a new episode (forgets the warm start; reseeds if asked);
* ``plan(cost_fn) -> PlanResult`` optimises for the current MPC step. The warm start (shift by
  one step in time) of the next call happens inside that next ``plan()``, so a receding-horizon
  loop calls ``plan()`` exactly once per environment step and nothing else.
"""

from __future__ import annotations

import abc
import logging
from collections.abc import Callable
from typing import NamedTuple

import torch

__all__ = ["CostFn", "Optimizer", "PlanResult"]

logger = logging.getLogger(__name__)

CostFn = Callable[[torch.Tensor], torch.Tensor]
"""Maps action sequences ``[N, H, A]`` to costs ``[N]``; lower is better."""


class PlanResult(NamedTuple):
    """Outcome of one ``plan()`` call.

    Attributes:
        action: ``[A]`` the action to execute now (first step of ``best_seq``).
        best_seq: ``[H, A]`` the lowest-cost sequence evaluated during this call.
        best_cost: Its cost; ``inf`` when no candidate had a finite cost, ``nan`` when the
            optimizer evaluates no cost (:class:`~planner.baselines.RandomActions`).
        elites: ``[E, H, A]`` the elites of the last iteration, best first.
        elite_costs: ``[E]`` their costs (non-finite costs appear as ``inf``).
        mean: ``[H, A]`` the sampling mean after the last update.
        num_evaluated: Number of sequences passed to ``cost_fn`` in this call.
    """

    action: torch.Tensor
    best_seq: torch.Tensor
    best_cost: float
    elites: torch.Tensor
    elite_costs: torch.Tensor
    mean: torch.Tensor
    num_evaluated: int


class Optimizer(abc.ABC):
    """Base class: action bounds, the generator, cost evaluation and best-so-far tracking.

    Args:
        horizon: H, length of the planned sequences.
        action_low: ``[A]`` lower action bounds.
        action_high: ``[A]`` upper action bounds, strictly above ``action_low``.
        generator: The only source of randomness; samples are drawn on its device and moved to
            the bounds' device.

    Raises:
        ValueError: If the bounds are not finite 1-D tensors of equal shape with low < high.
        TypeError: If ``generator`` is not a ``torch.Generator``.
    """

    def __init__(
        self,
        horizon: int,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        generator: torch.Generator,
    ) -> None:
        name = type(self).__name__
        low = torch.as_tensor(action_low)
        high = torch.as_tensor(action_high, device=low.device)
        if low.ndim != 1 or low.shape != high.shape or low.numel() == 0:
            raise ValueError(
                f"{name}: action_low and action_high must be non-empty [act_dim] tensors of the "
                f"same shape, got {tuple(low.shape)} and {tuple(high.shape)}"
            )
        if not low.is_floating_point():
            low = low.float()
        high = high.to(low.dtype)
        if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
            raise ValueError(f"{name}: action bounds must be finite, got {low} and {high}")
        if not bool((high > low).all()):
            raise ValueError(
                f"{name}: action_high must be > action_low in every dim, got low={low.tolist()} "
                f"high={high.tolist()}"
            )
        if not isinstance(generator, torch.Generator):
            raise TypeError(f"{name}: generator must be a torch.Generator, got {type(generator)}")
        self.horizon = int(horizon)
        self.action_low = low  # [A]
        self.action_high = high  # [A]
        self.generator = generator
        self.center = (low + high) / 2  # [A]
        self.half_width = (high - low) / 2  # [A]
        # the same bounds in every dim: clip with scalars (the same numbers, a faster kernel)
        uniform = bool((low == low[0]).all() and (high == high[0]).all())
        self._scalar_bounds = (float(low[0]), float(high[0])) if uniform else None

    @property
    def act_dim(self) -> int:
        """A, the number of action dimensions."""
        return self.action_low.numel()

    @property
    def device(self) -> torch.device:
        """Device of the bounds and of all returned tensors."""
        return self.action_low.device

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of the bounds and of all returned tensors."""
        return self.action_low.dtype

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode: forget the warm start and, if ``seed`` is given, reseed.

        Args:
            seed: When not None, ``generator.manual_seed(seed)`` is called, so an episode's
                plans depend only on this seed and not on earlier episodes.
        """
        if seed is not None:
            self.generator.manual_seed(int(seed))
        self._reset_state()

    def _reset_state(self) -> None:  # noqa: B027 - optional hook, stateless by default
        """Forget whatever is carried from one ``plan()`` call to the next."""

    @abc.abstractmethod
    def plan(self, cost_fn: CostFn) -> PlanResult:
        """Optimise the action sequence for the current step.

        Args:
            cost_fn: Maps ``[N, H, A]`` action sequences to ``[N]`` costs (lower is better).

        Returns:
            The :class:`PlanResult` of this step.
        """

    # ----------------------------------------------------------------- helpers for subclasses

    def _clip(self, seqs: torch.Tensor) -> torch.Tensor:
        """Clip ``[..., A]`` actions into the bounds.

        Bounds that are the same in every dim clip with two scalars: the same numbers as the
        reference ``clamp(seqs, action_low, action_high)``, whose kernel is much slower for a
        small last dim (tests/planner/test_optimizers.py checks that both agree).
        """
        if self._scalar_bounds is not None:
            return torch.clamp(seqs, *self._scalar_bounds)
        return torch.clamp(seqs, self.action_low, self.action_high)

    def _clip_(self, seqs: torch.Tensor) -> torch.Tensor:
        """:meth:`_clip` in place."""
        if self._scalar_bounds is not None:
            return seqs.clamp_(*self._scalar_bounds)
        return seqs.clamp_(self.action_low, self.action_high)

    def _uniform(self, num: int) -> torch.Tensor:
        """Uniform samples ``[num, H, A]`` within the bounds."""
        shape = (num, self.horizon, self.act_dim)
        u = torch.rand(shape, generator=self.generator, device=self.generator.device)
        u = u.to(device=self.device, dtype=self.dtype)
        return self._clip(self.action_low + u * (self.action_high - self.action_low))

    def _randn(self, *shape: int) -> torch.Tensor:
        """Standard normal samples of ``shape`` on the bounds' device."""
        z = torch.randn(shape, generator=self.generator, device=self.generator.device)
        return z.to(device=self.device, dtype=self.dtype)

    def _evaluate(self, cost_fn: CostFn, seqs: torch.Tensor) -> torch.Tensor:
        """Evaluate ``seqs [N, H, A]``; returns ``[N]`` costs with NaN and +-inf set to ``+inf``.

        Raises:
            ValueError: If ``cost_fn`` does not return ``N`` costs.
        """
        costs = torch.as_tensor(cost_fn(seqs))
        if costs.shape != (seqs.shape[0],):
            raise ValueError(
                f"{type(self).__name__}.plan: cost_fn must return [N={seqs.shape[0]}] costs "
                f"for action_seqs of shape {tuple(seqs.shape)}, got {tuple(costs.shape)}"
            )
        costs = costs.to(device=self.device, dtype=self.dtype)
        inf = float("inf")
        return costs.nan_to_num(nan=inf, posinf=inf, neginf=inf)


class _BestTracker:
    """Keeps the lowest-cost sequence seen across the iterations of one ``plan()`` call."""

    def __init__(self) -> None:
        self.cost = float("inf")
        self.seq: torch.Tensor | None = None

    def update(self, seqs: torch.Tensor, costs: torch.Tensor) -> None:
        """Consider candidates ``seqs [N, H, A]`` with sanitised ``costs [N]``."""
        idx = int(torch.argmin(costs))
        cost = float(costs[idx])
        if self.seq is None or cost < self.cost:
            self.cost = cost
            self.seq = seqs[idx].clone()  # [H, A]

    def result(self, fallback: torch.Tensor, who: str) -> tuple[torch.Tensor, float]:
        """Best ``(seq [H, A], cost)``; ``fallback`` is used when no cost was finite."""
        if self.seq is None or self.cost == float("inf"):
            logger.warning("%s.plan: no candidate had a finite cost; using the mean", who)
            return fallback.clone(), float("inf")
        return self.seq, self.cost


def _select_elites(
    seqs: torch.Tensor, costs: torch.Tensor, num_elites: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Lowest-cost ``num_elites`` of ``seqs [N, H, A]``, best first: ``([E, H, A], [E])``."""
    elite_costs, idx = torch.topk(costs, num_elites, largest=False, sorted=True)
    return seqs[idx], elite_costs


def _check_int(owner: str, name: str, value: object, minimum: int) -> None:
    """Raise ValueError unless ``value`` is an int (not bool) ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{owner}.{name} must be an integer >= {minimum}, got {value!r}")


def _check_real(
    owner: str,
    name: str,
    value: object,
    low: float,
    high: float,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> None:
    """Raise ValueError unless ``value`` is a real number in the given interval."""
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if ok:
        v = float(value)
        ok = (v > low if low_open else v >= low) and (v < high if high_open else v <= high)
    if not ok:
        interval = f"{'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"
        raise ValueError(f"{owner}.{name} must be a number in {interval}, got {value!r}")


def _check_bool(owner: str, name: str, value: object) -> None:
    """Raise ValueError unless ``value`` is a bool."""
    if not isinstance(value, bool):
        raise ValueError(f"{owner}.{name} must be True or False, got {value!r}")
