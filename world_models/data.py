"""Sequence datasets for training and evaluating world models.

A split of a dataset (docs/architecture.md, "Files") is a mapping of arrays;
:class:`SequenceData` holds it as tensors, and :func:`iter_batches` draws the minibatches of
one training epoch from it.

Symbols used in shapes:
    S: number of sequences in the split.
    T: number of actions per sequence (each sequence has T + 1 observations).
    B: batch size.
    obs_dim, act_dim: observation and action sizes.

Event arrays are per-step boolean flags aligned with the observations (``[S, T + 1]``), such as
``controlled`` in Robot Remote Control or ``gate_open`` in Shepherd. They are the hidden factors
of the tasks: models never see them, evaluation scores the gates against them.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = ["SequenceData", "iter_batches"]


@dataclass(frozen=True, eq=False)
class SequenceData:
    """One split of a sequence dataset as tensors.

    Attributes:
        obs: [S, T + 1, obs_dim] float32 observations o_0 .. o_T.
        actions: [S, T, act_dim] float32 actions a_0 .. a_{T-1}; a_t leads from o_t to o_{t+1}.
        events: name -> [S, T + 1] bool flags aligned with ``obs``.
    """

    obs: Tensor
    actions: Tensor
    events: dict[str, Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.obs.ndim != 3 or self.actions.ndim != 3:
            raise ValueError(
                "SequenceData: obs must be [S, T+1, obs_dim] and actions [S, T, act_dim], "
                f"got {tuple(self.obs.shape)} and {tuple(self.actions.shape)}"
            )
        num, steps = self.actions.shape[:2]
        if tuple(self.obs.shape[:2]) != (num, steps + 1):
            raise ValueError(
                f"SequenceData: obs must be [S={num}, T+1={steps + 1}, obs_dim] to match actions "
                f"{tuple(self.actions.shape)}, got {tuple(self.obs.shape)}"
            )
        if not (self.obs.is_floating_point() and self.actions.is_floating_point()):
            raise TypeError(
                f"SequenceData: obs and actions must be floating point, got {self.obs.dtype} "
                f"and {self.actions.dtype}"
            )
        for name, flags in self.events.items():
            if flags.dtype != torch.bool or tuple(flags.shape) != (num, steps + 1):
                raise ValueError(
                    f"SequenceData: event {name!r} must be bool [S={num}, T+1={steps + 1}], "
                    f"got {flags.dtype} {tuple(flags.shape)}"
                )

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any]) -> SequenceData:
        """Builds a split from a mapping of arrays (a loaded ``.npz`` split or a dict).

        Args:
            arrays: must hold ``obs`` [S, T + 1, obs_dim] and ``actions`` [S, T, act_dim]; every
                other entry of shape [S, T + 1] is taken as a boolean event array, anything else
                (metadata) is ignored.

        Returns:
            The split with float32 ``obs``/``actions`` and bool events (copied, CPU).

        Raises:
            KeyError: if ``obs`` or ``actions`` is missing.
            ValueError: if shapes disagree or values are not finite.
        """
        for key in ("obs", "actions"):
            if key not in arrays:
                raise KeyError(
                    f"SequenceData.from_arrays: missing array {key!r}, got {sorted(arrays)}"
                )
        obs = torch.as_tensor(np.asarray(arrays["obs"], dtype=np.float32)).clone()
        actions = torch.as_tensor(np.asarray(arrays["actions"], dtype=np.float32)).clone()
        for key, values in (("obs", obs), ("actions", actions)):
            if not bool(torch.isfinite(values).all()):
                raise ValueError(f"SequenceData.from_arrays: {key!r} holds non-finite values")
        events = {}
        for key in arrays:
            if key in ("obs", "actions"):
                continue
            values = np.asarray(arrays[key])
            if values.shape == tuple(obs.shape[:2]):
                events[key] = torch.as_tensor(values.astype(bool)).clone()
        return cls(obs=obs, actions=actions, events=events)

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def horizon(self) -> int:
        """T, the number of actions (predicted steps) per sequence."""
        return int(self.actions.shape[1])

    @property
    def obs_dim(self) -> int:
        """Observation size."""
        return int(self.obs.shape[2])

    @property
    def act_dim(self) -> int:
        """Action size."""
        return int(self.actions.shape[2])

    def subset(self, idx: Tensor | np.ndarray | list[int] | slice) -> SequenceData:
        """Returns the sequences selected by ``idx`` (indices, bool mask or slice)."""
        if not isinstance(idx, slice):
            idx = torch.as_tensor(idx)
        return SequenceData(
            obs=self.obs[idx],
            actions=self.actions[idx],
            events={name: flags[idx] for name, flags in self.events.items()},
        )

    def event(self, key: str) -> Tensor:
        """Returns the event flags ``key`` as [S, T + 1] bool, naming the known keys if absent."""
        if key not in self.events:
            raise KeyError(f"SequenceData: no event {key!r}, known events: {sorted(self.events)}")
        return self.events[key]

    def event_onsets(self, key: str) -> Tensor:
        """Inputs at which event ``key`` switches on: [S, T] bool.

        Input t (o_t, a_t) has the event when the flag is off at o_t and on at o_{t+1}.
        """
        flags = self.event(key)
        return flags[:, 1:] & ~flags[:, :-1]

    def has_event(self, key: str) -> Tensor:
        """Sequences in which event ``key`` is ever on: [S] bool."""
        return self.event(key).any(dim=1)


def _stream(group: Tensor, count: int, generator: torch.Generator) -> Tensor:
    """Draws ``count`` indices from ``group`` as consecutive shuffled passes over it."""
    passes = math.ceil(count / len(group))
    perms = [group[torch.randperm(len(group), generator=generator)] for _ in range(passes)]
    return torch.cat(perms)[:count]


def iter_batches(
    data: SequenceData,
    batch_size: int,
    generator: torch.Generator,
    balance_key: str | None = None,
) -> Iterator[Tensor]:
    """Yields the minibatch indices of one epoch.

    An epoch has ``ceil(S / batch_size)`` batches of ``batch_size`` sequences, the last one
    holding the remainder. Without ``balance_key`` it is a plain shuffled pass over the split.
    With ``balance_key`` every batch holds ``size // 2`` sequences in which the event is ever on
    and the rest from sequences in which it never is (as the paper balances RRC batches between
    control and no-control sequences); each half is drawn as a shuffled pass over its group,
    starting a new pass when the group runs out.

    Args:
        data: the split to draw from.
        batch_size: B, sequences per batch.
        generator: CPU torch generator for the shuffles (the only randomness used).
        balance_key: event name to balance on, or None.

    Yields:
        [B] int64 indices into ``data`` (the last batch may be smaller).

    Raises:
        ValueError: for a non-positive batch size, an empty split, or a balance key whose event
            never or always happens.
    """
    if batch_size < 1:
        raise ValueError(f"iter_batches: batch_size must be >= 1, got {batch_size}")
    num = len(data)
    if num == 0:
        raise ValueError("iter_batches: data holds no sequences")
    num_batches = math.ceil(num / batch_size)
    sizes = [batch_size] * (num_batches - 1) + [num - batch_size * (num_batches - 1)]
    if balance_key is None:
        order = torch.randperm(num, generator=generator)
        yield from torch.split(order, batch_size)
        return
    ever = data.has_event(balance_key)
    with_event = torch.nonzero(ever).flatten()
    without_event = torch.nonzero(~ever).flatten()
    if len(with_event) == 0 or len(without_event) == 0:
        raise ValueError(
            f"iter_batches: cannot balance on {balance_key!r}: {len(with_event)} sequences with "
            f"the event and {len(without_event)} without"
        )
    halves = [size // 2 for size in sizes]
    pos = _stream(with_event, sum(halves), generator)
    neg = _stream(without_event, num - sum(halves), generator)
    pos_start = neg_start = 0
    for size, half in zip(sizes, halves, strict=True):
        yield torch.cat(
            [pos[pos_start : pos_start + half], neg[neg_start : neg_start + size - half]]
        )
        pos_start += half
        neg_start += size - half
