"""iCEM: the improved cross-entropy method with colored noise (Pinneri et al. 2020).

"Sample-efficient Cross-Entropy Method for Real-time Planning", CoRL 2020, used by GateL0RD
(NeurIPS 2021, Suppl. B.3) with its reference defaults, ``beta = 3`` and 256 samples.

Symbols: N = candidates per iteration, H = horizon, A = act_dim, E = num_elites,
K = kept elites ``int(keep_elites_fraction * E)``.

One ``plan()`` call (one MPC step), with mean ``mu [H, A]`` and std ``sigma [H, A]``:

1. warm start (every call but the first after ``reset()``): shift ``mu`` one step in time and
   fill its last step with the bounds' centre; shift the K best elites of the previous call the
   same way, filling their last step with a fresh Gaussian sample around that centre; reset
   ``sigma`` to ``init_std`` times the bounds' half-width;
2. for iteration ``i = 0 .. I-1``:

   * sample ``N_i = min(N, max(2 E, int(N / gamma**i)))`` sequences
     ``clip(mu + sigma * colored_noise(beta))``;
   * add the K best elites of iteration ``i - 1`` (for ``i = 0``: the shifted elites of the
     previous call) and, in the last iteration, the clipped mean ``mu`` itself;
   * evaluate the costs (NaN and +-inf count as ``+inf``, so they never win);
   * take the E lowest-cost candidates and update ``mu <- alpha mu + (1 - alpha) mean(elites)``,
     ``sigma <- alpha sigma + (1 - alpha) std(elites)``;
3. return the first action of the lowest-cost sequence seen in any iteration of this call.

``plan(cost_fn, proposals)`` optionally adds caller-made candidates ``[P, H, A]`` (e.g. a
policy's, as in APEX) to the first iteration's population; without them nothing changes.
"""

from __future__ import annotations

import dataclasses
import logging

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
from planner.noise import NOISE_BACKENDS, colored_noise

__all__ = ["ICEM", "ICEMConfig"]

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ICEMConfig:
    """Hyperparameters of :class:`ICEM` (defaults: Pinneri et al. 2020 / GateL0RD B.3)."""

    horizon: int
    """H, planned steps per sequence (GateL0RD: 50 for RRC, 100 for Shepherd); at least 2."""
    num_samples: int = 256
    """N, sequences sampled in the first iteration of a step."""
    num_iterations: int = 3
    """I, CEM iterations per MPC step."""
    num_elites: int = 10
    """E, lowest-cost candidates that update the sampling distribution."""
    alpha: float = 0.1
    """Momentum: weight of the old mean/std in each update, in [0, 1)."""
    population_decay: float = 1.25
    """gamma: iteration i samples about N / gamma**i sequences (never fewer than 2 E)."""
    keep_elites_fraction: float = 0.3
    """Fraction of the elites carried to the next iteration and (shifted) to the next step."""
    noise_beta: float = 3.0
    """Colored-noise exponent over time (0 white, 2 brown, 3 smoother still)."""
    init_std: float = 0.5
    """Initial sampling std per step, as a fraction of the bounds' half-width."""
    min_std: float = 0.0
    """Lower limit on the sampling std, as a fraction of the bounds' half-width."""
    add_mean_last_iter: bool = True
    """Evaluate the (clipped) mean itself as a candidate in the last iteration."""
    shift_elites: bool = True
    """Carry the kept elites, shifted one step, into the first iteration of the next step."""
    noise_backend: str = "colorednoise"
    """Colored-noise sampler: ``"colorednoise"`` (the library's numbers, bit for bit) or
    ``"torch"`` (the same spectrum and statistics, other numbers, about 2x faster on a CPU);
    see :mod:`core.noise`."""

    def __post_init__(self) -> None:
        owner = type(self).__name__
        _check_int(owner, "horizon", self.horizon, 2)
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
            owner, "population_decay", self.population_decay, 1.0, float("inf"), high_open=True
        )
        _check_real(owner, "keep_elites_fraction", self.keep_elites_fraction, 0.0, 1.0)
        _check_real(owner, "noise_beta", self.noise_beta, 0.0, float("inf"), high_open=True)
        _check_real(
            owner, "init_std", self.init_std, 0.0, float("inf"), low_open=True, high_open=True
        )
        _check_real(owner, "min_std", self.min_std, 0.0, float("inf"), high_open=True)
        if self.min_std > self.init_std:
            raise ValueError(
                f"{owner}: min_std ({self.min_std}) must be <= init_std ({self.init_std})"
            )
        _check_bool(owner, "add_mean_last_iter", self.add_mean_last_iter)
        _check_bool(owner, "shift_elites", self.shift_elites)
        if self.noise_backend not in NOISE_BACKENDS:
            raise ValueError(
                f"{owner}.noise_backend must be one of {NOISE_BACKENDS}, got {self.noise_backend!r}"
            )

    @property
    def population_sizes(self) -> tuple[int, ...]:
        """Fresh samples per iteration, ``min(N, max(2 E, int(N / gamma**i)))``."""
        n, e, gamma = self.num_samples, self.num_elites, self.population_decay
        return tuple(min(n, max(2 * e, int(n / gamma**i))) for i in range(self.num_iterations))

    @property
    def num_kept_elites(self) -> int:
        """K, elites carried between iterations and steps: ``int(keep_elites_fraction * E)``."""
        return int(self.keep_elites_fraction * self.num_elites)


class ICEM(Optimizer):
    """iCEM optimizer over action sequences ``[H, A]`` within box bounds.

    Args:
        config: Hyperparameters.
        action_low: ``[A]`` lower action bounds.
        action_high: ``[A]`` upper action bounds.
        generator: The only source of randomness (noise seeds, fill-in samples).

    Example:
        >>> import torch
        >>> opt = ICEM(ICEMConfig(horizon=5, num_samples=32, num_elites=4),
        ...            -torch.ones(2), torch.ones(2), torch.Generator().manual_seed(0))
        >>> opt.reset()
        >>> res = opt.plan(lambda seqs: ((seqs - 0.3) ** 2).sum(dim=(1, 2)))
        >>> tuple(res.action.shape), tuple(res.best_seq.shape)
        ((2,), (5, 2))
    """

    def __init__(
        self,
        config: ICEMConfig,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        generator: torch.Generator,
    ) -> None:
        if not isinstance(config, ICEMConfig):
            raise TypeError(f"ICEM: config must be an ICEMConfig, got {type(config).__name__}")
        super().__init__(config.horizon, action_low, action_high, generator)
        self.config = config
        shape = (self.horizon, self.act_dim)
        self._init_std = (config.init_std * self.half_width).expand(shape).clone()  # [H, A]
        self._min_std = (config.min_std * self.half_width).expand(shape).clone()  # [H, A]
        self._reset_state()

    def _reset_state(self) -> None:
        self._mean = self.center.expand(self.horizon, self.act_dim).clone()  # [H, A]
        self._elites: torch.Tensor | None = None  # [E, H, A] of the last call, best first
        self._carried: torch.Tensor | None = None  # [K, H, A] shifted elites for iteration 0
        self._planned = False

    def _shift(self) -> None:
        """Warm start: move the mean and the kept elites one step forward in time."""
        self._mean = torch.cat([self._mean[1:], self.center[None]])  # [H, A]
        k = self.config.num_kept_elites
        self._carried = None
        if self.config.shift_elites and k > 0 and self._elites is not None:
            kept = self._elites[:k, 1:]  # [K, H-1, A]
            fill = self.center + self._init_std[-1] * self._randn(k, self.act_dim)  # [K, A]
            self._carried = self._clip(torch.cat([kept, fill[:, None]], dim=1))  # [K, H, A]

    def plan(self, cost_fn: CostFn, proposals: torch.Tensor | None = None) -> PlanResult:
        """Run the iCEM iterations of one MPC step (see the module docstring).

        Args:
            cost_fn: Maps ``[N, H, A]`` action sequences to ``[N]`` costs (lower is better).
            proposals: Optional ``[P, H, A]`` extra candidates (e.g. a policy's), clipped into
                the bounds and evaluated with the first iteration's population, so they can
                become elites and the best sequence. None (default) leaves iCEM unchanged; no
                random numbers are drawn for them.

        Returns:
            The :class:`~planner.base.PlanResult`; ``action`` is ``best_seq[0]``.

        Raises:
            ValueError: If ``cost_fn`` returns a tensor that is not ``[N]``, or ``proposals``
                is not ``[P, H, A]``.
        """
        cfg = self.config
        if proposals is not None:
            proposals = torch.as_tensor(proposals)
            if proposals.ndim != 3 or proposals.shape[1:] != (self.horizon, self.act_dim):
                raise ValueError(
                    f"ICEM.plan: proposals must be [P, H={self.horizon}, A={self.act_dim}], "
                    f"got {tuple(proposals.shape)}"
                )
            proposals = self._clip(proposals.to(device=self.device, dtype=self.dtype))
        if self._planned:
            self._shift()
        std = self._init_std.clone()  # [H, A]
        carried = self._carried  # [K, H, A] or None
        best = _BestTracker()
        num_evaluated = 0
        last = cfg.num_iterations - 1
        k = cfg.num_kept_elites
        for i, num in enumerate(cfg.population_sizes):
            noise = colored_noise(
                cfg.noise_beta,
                num,
                self.horizon,
                self.act_dim,
                self.generator,
                dtype=self.dtype,
                backend=cfg.noise_backend,
            ).to(self.device)  # [N_i, H, A]
            parts = [self._clip_(torch.addcmul(self._mean, std, noise))]
            if carried is not None:
                parts.append(carried)  # [K, H, A]
            if proposals is not None and i == 0:
                parts.append(proposals)  # [P, H, A]
            if cfg.add_mean_last_iter and i == last:
                parts.append(self._clip(self._mean)[None])  # [1, H, A]
            population = torch.cat(parts) if len(parts) > 1 else parts[0]  # [N_i (+K) (+1), H, A]
            costs = self._evaluate(cost_fn, population)  # [N_i (+K) (+1)]
            num_evaluated += population.shape[0]
            best.update(population, costs)
            elites, elite_costs = _select_elites(population, costs, cfg.num_elites)  # [E, H, A]
            a = cfg.alpha
            self._mean = a * self._mean + (1 - a) * elites.mean(dim=0)
            std = torch.maximum(a * std + (1 - a) * elites.std(dim=0, correction=0), self._min_std)
            carried = elites[:k] if k > 0 else None
        self._elites = elites
        self._carried = None
        self._planned = True
        best_seq, best_cost = best.result(self._clip(self._mean), "ICEM")
        return PlanResult(
            action=best_seq[0].clone(),
            best_seq=best_seq,
            best_cost=best_cost,
            elites=elites.clone(),
            elite_costs=elite_costs.clone(),
            mean=self._mean.clone(),
            num_evaluated=num_evaluated,
        )
