"""Build an optimizer by name: ``make_optimizer("icem", horizon=50, ...)``.

The names are the keys of :data:`OPTIMIZERS`: ``"icem"``, ``"cem"``, ``"random_shooting"`` and
``"random"`` (the random-policy baseline that ignores the cost).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch

from planner.base import Optimizer
from planner.baselines import (
    CEM,
    CEMConfig,
    RandomActions,
    RandomActionsConfig,
    RandomShooting,
    RandomShootingConfig,
)
from planner.icem import ICEM, ICEMConfig

__all__ = ["OPTIMIZERS", "make_optimizer"]

OPTIMIZERS: dict[str, tuple[type[Optimizer], type]] = {
    "icem": (ICEM, ICEMConfig),
    "cem": (CEM, CEMConfig),
    "random_shooting": (RandomShooting, RandomShootingConfig),
    "random": (RandomActions, RandomActionsConfig),
}
"""Optimizer name -> (optimizer class, config class)."""


def make_optimizer(
    name: str,
    *,
    horizon: int,
    action_low: torch.Tensor,
    action_high: torch.Tensor,
    generator: torch.Generator,
    **config_fields: Any,
) -> Optimizer:
    """Build the optimizer called ``name`` with its config from ``horizon`` and overrides.

    Args:
        name: One of the keys of :data:`OPTIMIZERS`.
        horizon: H, planned steps per sequence.
        action_low: ``[A]`` lower action bounds.
        action_high: ``[A]`` upper action bounds.
        generator: The only source of randomness.
        **config_fields: Other fields of that optimizer's config, e.g. ``num_samples=128``.

    Returns:
        The optimizer, ready for ``reset()`` and ``plan()``.

    Raises:
        ValueError: For an unknown name, an unknown config field, or an invalid value.
    """
    if name not in OPTIMIZERS:
        raise ValueError(f"make_optimizer: name must be one of {sorted(OPTIMIZERS)}, got {name!r}")
    cls, config_cls = OPTIMIZERS[name]
    fields = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(config_fields) - fields)
    if unknown:
        raise ValueError(
            f"make_optimizer: unknown {config_cls.__name__} field(s) {unknown}; valid fields are "
            f"{sorted(fields)}"
        )
    config = config_cls(horizon=horizon, **config_fields)
    return cls(config, action_low, action_high, generator)
