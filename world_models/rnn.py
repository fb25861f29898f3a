"""Recurrent cores behind the shared wrapper: the interface and the baseline RNNs.

Symbols: B = batch, I = input size (output of f_pre), L = ``hidden_size`` (latent size per
layer), n = number of stacked layers, S = flat state size (f_init's output).

Scheduled sampling feeds predictions back as inputs, so the reference path steps every core one
time step at a time (:meth:`RecurrentCore.step`). The baselines are stacks of PyTorch's cells
(``nn.LSTMCell``, ``nn.GRUCell``, ``nn.RNNCell``); their fast path over whole sequences, on the
same parameters, is :mod:`world_models.fused_rnn`. The Clockwork RNN (Koutnik et al. 2014) is
written here. The GateL0RD core lives in :mod:`world_models.gatel0rd`.
"""

from __future__ import annotations

import math
import threading
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

_POOL_KEYS, _POOL_PER_KEY = 6, 2  # shapes kept (an MPC step with recording uses 5), per shape


def feed_mode(own: Tensor | bool | None, obs: Tensor) -> tuple[str, Tensor | None, Tensor]:
    """A fast path's input feed from ``own`` (see ``fused_unroll``): (feed, keep, obs).

    ``None``: "real" inputs only; ``True``: "own" predictions after step 0 (only ``obs[:1]``
    is kept); a bool ``[T, B, 1]``: "mixed", ``keep`` = ``own`` in the dtype of ``obs``.
    """
    if own is None:
        return "real", None, obs
    if own is True:
        return "own", None, obs[:1]
    return "mixed", own.to(obs.dtype), obs


class WorkspacePool:
    """Free workspaces of a core's fast path by call shape.

    A workspace in use belongs to its forward until its backward has run; copies and pickles of
    a model start with an empty pool. At most ``_POOL_KEYS`` shapes are kept: a new shape evicts
    the least recently returned one (an MPC step rolls out a few fixed population sizes and
    filters a history that grows by one step, so the rollout shapes stay).
    """

    def __init__(self) -> None:
        self._free: dict[tuple, list] = {}
        self._lock = threading.Lock()

    def take(self, key: tuple):
        """A free workspace for ``key``, or ``None``."""
        with self._lock:
            free = self._free.get(key)
            return free.pop() if free else None

    def take_for(self, spec, params, obs, act, make) -> tuple[tuple, Any]:
        """A free workspace for this call shape, or ``make(spec, steps, batch, widths, D, obs)``.

        The shape is the spec, the steps and batch of ``act`` ``[T, B, A]``, obs_dim, the
        f_pre widths (from the weights ``params[0], params[2], ...`` of its ``spec.n_pre``
        layers), dtype and device. Returns ``(key, workspace)``; give it back with ``key``.
        """
        widths = [params[i].shape[0] for i in range(0, 2 * spec.n_pre, 2)]
        steps, batch = act.shape[:2]
        key = (spec, steps, batch, obs.shape[-1], tuple(widths), obs.dtype, obs.device)
        ws = self.take(key)
        if ws is None:
            ws = make(spec, steps, batch, widths, obs.shape[-1], obs)
        return key, ws

    def give(self, key: tuple, ws) -> None:
        """Returns ``ws`` (made for ``key``) to the pool."""
        with self._lock:
            free = self._free.pop(key, None)
            if free is None:
                free = []
                if len(self._free) >= _POOL_KEYS:  # evict the least recently returned shape
                    del self._free[next(iter(self._free))]
            self._free[key] = free  # last in order: the most recently returned
            if len(free) < _POOL_PER_KEY:
                free.append(ws)

    def __reduce__(self) -> tuple:
        return WorkspacePool, ()


class CoreStep(NamedTuple):
    """Result of one :meth:`RecurrentCore.step`."""

    y: Tensor
    """``[B, O]`` output, fed to f_post."""
    state: tuple[Tensor, ...]
    """New recurrent state (the parts :meth:`RecurrentCore.split_state` returns)."""
    latent: Tensor
    """``[B, latent_size]`` latent state reported to callers."""
    gate: Tensor | None
    """``[B, L]`` gate activation Lambda (GateL0RD only)."""


class RecurrentCore(nn.Module):
    """Interface of a recurrent core; the wrapper knows cores only through it.

    Attributes:
        state_size: S, size of the flat state (what f_init produces).
        output_size: O, size of y_t.
        latent_size: size of the latent reported per step.
        noise_size: size of the per-step gate noise the core takes (0: none).
    """

    state_size: int
    output_size: int
    latent_size: int
    noise_size: int = 0

    def split_state(self, flat: Tensor) -> tuple[Tensor, ...]:
        """``[B, S]`` -> the state parts (views)."""
        return (flat,)

    def join_state(self, state: tuple[Tensor, ...]) -> Tensor:
        """The state parts -> ``[B, S]``."""
        return state[0] if len(state) == 1 else torch.cat(state, dim=-1)

    def latent_of(self, flat: Tensor) -> Tensor:
        """The reported latent ``[B, latent_size]`` of a flat state ``[B, S]``."""
        return flat

    def step(self, x: Tensor, state: tuple[Tensor, ...], t: int,
             noise: Tensor | None = None) -> CoreStep:
        """Consumes input ``x`` ``[B, I]`` at absolute time step ``t``."""
        raise NotImplementedError


def _module_sizes(hidden_size: int, modules: int) -> list[int]:
    """Splits ``hidden_size`` units into ``modules`` near-equal parts, larger ones first."""
    base, extra = divmod(hidden_size, modules)
    return [base + (i < extra) for i in range(modules)]


class ClockworkCell(nn.Module):
    r"""Clockwork RNN cell (Koutnik et al. 2014) with tanh units.

    The L units are split into modules, one per clock period T_i (sizes as equal as possible,
    earlier modules take the extra units). At time step t, module i updates if t mod T_i == 0:

    .. math::
        h^i_t = \tanh(W^i_I x_t + \sum_{j: T_j \ge T_i} W^{ij}_H h^j_{t-1} + b^i)

    and otherwise keeps h^i_{t-1}; it reads the hidden states of modules at least as slow as
    itself. At t = 0 all modules update.

    Args:
        input_size: I.
        hidden_size: L.
        periods: the clock periods, one module each. Default: ``(1, 4, 8)``.

    Attributes:
        weight_ih: ``[L, I]``; weight_hh: ``[L, L]`` (used through ``hh_mask``); bias: ``[L]``.
        All drawn from U(-1/sqrt(L), 1/sqrt(L)) as for ``nn.RNNCell``.
    """

    def __init__(self, input_size: int, hidden_size: int,
                 periods: tuple[int, ...] = (1, 4, 8)) -> None:
        super().__init__()
        if len(periods) > hidden_size or any(p < 1 for p in periods):
            raise ValueError(f"ClockworkCell: need 1 <= len(periods) <= hidden_size and periods "
                             f">= 1, got periods={periods}, hidden_size={hidden_size}")
        self.input_size, self.hidden_size, self.periods = input_size, hidden_size, tuple(periods)
        unit_period = torch.tensor([p for p, n in zip(periods, _module_sizes(
            hidden_size, len(periods)), strict=True) for _ in range(n)])  # [L]
        self.register_buffer("hh_mask", (unit_period[None, :] >= unit_period[:, None]).float(),
                             persistent=False)  # [L, L]: row unit reads column unit
        self.cycle = math.lcm(*periods)
        steps = torch.arange(self.cycle)[:, None]
        self.register_buffer("active", steps % unit_period[None, :] == 0,
                             persistent=False)  # [cycle, L]
        self.weight_ih = nn.Parameter(torch.empty(hidden_size, input_size))
        self.weight_hh = nn.Parameter(torch.empty(hidden_size, hidden_size))
        self.bias = nn.Parameter(torch.empty(hidden_size))
        bound = 1.0 / math.sqrt(hidden_size)
        for p in (self.weight_ih, self.weight_hh, self.bias):
            nn.init.uniform_(p, -bound, bound)

    def forward(self, x: Tensor, h: Tensor, t: int) -> Tensor:
        """``x`` ``[B, I]``, ``h`` ``[B, L]``, time step ``t`` -> ``[B, L]``."""
        candidate = torch.tanh(F.linear(x, self.weight_ih, self.bias)
                               + F.linear(h, self.weight_hh * self.hh_mask))
        return torch.where(self.active[t % self.cycle], candidate, h)


_TORCH_CELLS = {"lstm": nn.LSTMCell, "gru": nn.GRUCell, "elman": nn.RNNCell}


class CellStack(RecurrentCore):
    """A stack of ``num_layers`` baseline cells; layer l + 1 reads layer l's hidden state.

    The output y_t is the last layer's hidden state. The reported latent is the recurrent state
    of every layer, concatenated (``[B, n * L]``): the hidden state for GRU, Elman and Clockwork,
    the cell state c (the gated memory that the supplement calls the LSTM's latent) for the LSTM.
    The flat state is ``[h_1, ..., h_n]`` (LSTM: ``[h_1, c_1, ..., h_n, c_n]``).

    Args:
        kind: "lstm", "gru", "elman" (tanh ``nn.RNNCell``) or "crnn" (:class:`ClockworkCell`).
        input_size: I.
        hidden_size: L.
        num_layers: n. Default: ``1``.
        crnn_periods: clock periods for "crnn". Default: ``(1, 4, 8)``.
    """

    def __init__(self, kind: str, input_size: int, hidden_size: int, num_layers: int = 1,
                 crnn_periods: tuple[int, ...] = (1, 4, 8)) -> None:
        super().__init__()
        if kind not in (*_TORCH_CELLS, "crnn"):
            raise ValueError(f"CellStack: kind must be one of {(*_TORCH_CELLS, 'crnn')}, "
                             f"got {kind!r}")
        sizes = [input_size] + [hidden_size] * (num_layers - 1)
        if kind == "crnn":
            cells = [ClockworkCell(n, hidden_size, crnn_periods) for n in sizes]
        elif kind == "elman":
            cells = [nn.RNNCell(n, hidden_size, nonlinearity="tanh") for n in sizes]
        else:
            cells = [_TORCH_CELLS[kind](n, hidden_size) for n in sizes]
        self.cells = nn.ModuleList(cells)
        self.kind, self.hidden_size, self.num_layers = kind, hidden_size, num_layers
        parts = 2 if kind == "lstm" else 1
        self.state_size = parts * num_layers * hidden_size
        self.output_size = hidden_size
        self.latent_size = num_layers * hidden_size
        self._pool = WorkspacePool()  # the fast path's buffers (world_models.fused_rnn)

    def split_state(self, flat: Tensor) -> tuple[Tensor, ...]:
        """``[B, S]`` -> per-layer state parts (views)."""
        return tuple(flat.split(self.hidden_size, dim=-1))

    def latent_of(self, flat: Tensor) -> Tensor:
        """The recurrent state of every layer (LSTM: the cell states), concatenated."""
        if self.kind != "lstm":
            return flat
        return torch.cat(self.split_state(flat)[1::2], dim=-1)

    def step(self, x: Tensor, state: tuple[Tensor, ...], t: int,
             noise: Tensor | None = None) -> CoreStep:
        """Steps every layer once; see the class docstring for y and latent."""
        new: list[Tensor] = []
        inp = x
        if self.kind == "lstm":
            for layer, cell in enumerate(self.cells):
                inp, c = cell(inp, (state[2 * layer], state[2 * layer + 1]))
                new += [inp, c]
            memories = new[1::2]
        else:
            for cell, h in zip(self.cells, state, strict=True):
                inp = cell(inp, h, t) if self.kind == "crnn" else cell(inp, h)
                new.append(inp)
            memories = new
        latent = memories[0] if len(memories) == 1 else torch.cat(memories, dim=-1)
        return CoreStep(inp, tuple(new), latent, None)
