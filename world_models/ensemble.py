"""An ensemble of K world models of one world, behind the rollout protocol.

Symbols: K = members, N = candidates, H = horizon, D = obs_dim, A = act_dim, L = latent size,
S = flat state size of a member's core.

The members share one :class:`~world_models.config.ModelConfig` (they differ only in their
weights). :meth:`Ensemble.rollout` runs all K members in one batched call, on one of two paths:

- :meth:`Ensemble.rollout_fused`, the fast path (members with ``impl="fused"`` of GateL0RD,
  GRU, LSTM or Elman): the members' fast-path weights stacked ``[K, ...]`` and the K rollouts
  run in the single model's fused time loop, every product one batched product over the
  members (:mod:`world_models.fused_ensemble`);
- :meth:`Ensemble.rollout_vmap`, every other config (the Clockwork RNN, ``impl="reference"``):
  the members' parameters stacked (``torch.func.stack_module_state``) and the reference path
  of one member vectorised over them (``torch.func.vmap`` of ``torch.func.functional_call``).
  PyTorch's own LSTM/GRU/RNN cells have no batching rule, so the vmapped model has the
  baseline cells written as their equations (:func:`world_models.fused_rnn.lstm_step` and its
  siblings, the same operations as PyTorch's cells).

:meth:`Ensemble.rollout_loop` is the plain loop over members, each on its own configured path,
that both are tested against.

What the planner sees (the rollout protocol plus a members axis):

```
state = ens.observe(obs_hist [T+1, D], act_hist [T, A])   # every member filters the history
pred  = ens.rollout(o_t, action_seqs [N, H, A], state)
pred.obs              [N, H, D]      the members' mean prediction (for callers without ensembles)
pred.members.obs      [K, N, H, D]   every member's prediction
pred.members.latent   [K, N, H, L]
pred.members.gates    [K, N, H, L]   (GateL0RD only, else None)
```
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor, nn
from torch.func import functional_call, stack_module_state, vmap

from world_models.fused_ensemble import StackedMembers, supports
from world_models.fused_rnn import elman_step, gru_step, lstm_step
from world_models.model import (
    ModelState,
    Rollout,
    SequenceOutput,
    WorldModel,
    _check,
    check_rollout_inputs,
)

__all__ = ["Ensemble", "EnsembleRollout", "EnsembleState", "check_members"]


class EnsembleState(NamedTuple):
    """What :meth:`Ensemble.observe` inferred: one :class:`ModelState` per member, stacked."""

    h: Tensor | None
    """``[K, 1 or N, S]`` every member's flat core state, or ``None`` while T < k."""
    t: int
    """T, the number of real inputs consumed."""
    obs_window: Tensor | None
    """``[1, T + 1, D]`` real observations while T < k (shared by the members), else ``None``."""
    act_window: Tensor | None
    """``[1, T, A]`` real actions while T < k, else ``None``."""

    def member(self, index: int) -> ModelState:
        """The :class:`ModelState` of member ``index``."""
        return ModelState(None if self.h is None else self.h[index], self.t, self.obs_window,
                          self.act_window)


class EnsembleRollout(NamedTuple):
    """Result of :meth:`Ensemble.rollout`: the protocol's fields plus ``members``."""

    obs: Tensor
    """``[N, H, D]`` the members' mean predicted o_{t+1} .. o_{t+H}."""
    latent: Tensor | None
    """``[N, H, L]`` the first member's latent states (the mean of latents means nothing)."""
    gates: Tensor | None
    """``[N, H, L]`` the first member's gate activations (GateL0RD only, else ``None``)."""
    members: Rollout
    """Every member's :class:`~world_models.model.Rollout`, ``[K, N, H, *]``."""


# ---------------------------------------------------------------- the baseline cells as equations
class _LSTMEquations(nn.LSTMCell):
    """``nn.LSTMCell`` with its step written out (vmappable; same parameters and operations)."""

    def forward(self, x: Tensor, hx: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:  # noqa: D102
        return lstm_step(x, hx[0], hx[1], self.weight_ih, self.weight_hh, self.bias_ih,
                         self.bias_hh)


class _GRUEquations(nn.GRUCell):
    """``nn.GRUCell`` with its step written out."""

    def forward(self, x: Tensor, h: Tensor) -> Tensor:  # noqa: D102
        return gru_step(x, h, self.weight_ih, self.weight_hh, self.bias_ih, self.bias_hh)


class _ElmanEquations(nn.RNNCell):
    """Tanh ``nn.RNNCell`` with its step written out."""

    def forward(self, x: Tensor, h: Tensor) -> Tensor:  # noqa: D102
        return elman_step(x, h, self.weight_ih, self.weight_hh, self.bias_ih, self.bias_hh)


_EQUATIONS = {nn.LSTMCell: _LSTMEquations, nn.GRUCell: _GRUEquations, nn.RNNCell: _ElmanEquations}


def _vmappable(model: WorldModel) -> WorldModel:
    """A parameter-free (meta) copy of ``model`` on the reference path with equation cells."""
    shell = WorldModel(dataclasses.replace(model.config, impl="reference"))
    cells = getattr(shell.core, "cells", None)
    if cells is not None:
        for cell in cells:
            cls = _EQUATIONS.get(type(cell))
            if cls is not None:
                cell.__class__ = cls  # same parameters, same names; only forward differs
    return shell.to("meta").eval()


class _Call(nn.Module):
    """``forward`` = one method of the wrapped model, so ``functional_call`` can reach it."""

    def __init__(self, model: WorldModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, o_t: Tensor, seqs: Tensor, h: Tensor | None, t: int,
                obs_w: Tensor | None, act_w: Tensor | None) -> tuple[Tensor, ...]:  # noqa: D102
        state = None if h is None and obs_w is None else ModelState(h, t, obs_w, act_w)
        pred = self.model.rollout(o_t, seqs, state)
        return tuple(x for x in pred if x is not None)


def check_members(configs: Sequence[dict], sources: Sequence[str | Path]) -> None:
    """Refuses members whose configs (as dicts) differ, naming the field and both files.

    Raises:
        ValueError: for fewer than one member or a differing field.
    """
    if not configs:
        raise ValueError("an ensemble needs at least one member, got none")
    first = configs[0]
    for config, source in zip(configs[1:], sources[1:], strict=True):
        for name in sorted(set(first) | set(config)):
            if first.get(name) != config.get(name):
                raise ValueError(
                    f"ensemble members differ in {name}: {first.get(name)!r} in {sources[0]}, "
                    f"{config.get(name)!r} in {source}; members must share one ModelConfig")


class Ensemble(nn.Module):
    """K world models of one world (same config, different weights) as one model.

    Args:
        members: the K :class:`~world_models.model.WorldModel` (eval mode is used for rollouts).
        sources: a name per member for error messages (e.g. its file). Default: ``member i``.
        batched: :meth:`rollout` runs the members in one batched call (True:
            :meth:`rollout_fused` where the config has it, else :meth:`rollout_vmap`) or as
            :meth:`rollout_loop` (False); all give the same numbers (to float rounding).

    Attributes:
        members: the members (an ``nn.ModuleList``).
        config: the members' shared config.
        batched: as the argument.
        fused: whether :meth:`rollout_fused` is available (members' config: ``impl="fused"``,
            GateL0RD, GRU, LSTM or Elman).

    Raises:
        ValueError: for no members or members whose configs differ (naming field and sources).
    """

    def __init__(self, members: Sequence[WorldModel],
                 sources: Sequence[str | Path] | None = None, *, batched: bool = True) -> None:
        super().__init__()
        sources = list(sources) if sources is not None else [
            f"member {i}" for i in range(len(members))]
        for member, source in zip(members, sources, strict=True):
            if not isinstance(member, WorldModel):
                raise TypeError(f"Ensemble: {source} is a {type(member).__name__}, "
                                f"not a WorldModel")
        check_members([m.config.to_dict() for m in members], sources)
        self.members = nn.ModuleList(members)
        self.config = members[0].config
        self._shell = (_Call(_vmappable(members[0])),)  # a tuple: not a registered submodule
        self._stacked: tuple[tuple, dict, dict] | None = None
        self.batched = bool(batched)
        self.fused = supports(self.config)
        # a tuple: the members are registered once, as self.members
        self._fused = (StackedMembers(self.members),) if self.fused else None

    @property
    def size(self) -> int:
        """K, the number of members."""
        return len(self.members)

    @property
    def has_gates(self) -> bool:
        """Whether the members report gate activations (GateL0RD)."""
        return self.members[0].has_gates

    @property
    def fast_tanh(self) -> bool:
        """The members' :attr:`WorldModel.fast_tanh` (setting it sets every member's).

        It applies to :meth:`rollout_fused`, :meth:`rollout_loop` and :meth:`rollout_assigned`
        (where :attr:`has_fast_tanh`), not to the reference path of :meth:`rollout_vmap`.
        """
        return all(m.fast_tanh for m in self.members)

    @fast_tanh.setter
    def fast_tanh(self, value: bool) -> None:
        for member in self.members:
            member.fast_tanh = bool(value)

    @property
    def has_fast_tanh(self) -> bool:
        """Whether :attr:`fast_tanh` applies (the members' :attr:`WorldModel.has_fast_tanh`)."""
        return self.members[0].has_fast_tanh

    def _stack(self) -> tuple[dict, dict]:
        """The members' parameters and buffers stacked along a leading K axis.

        Cached, and stacked again when a member's tensors were replaced or changed in place
        (e.g. ``load_state_dict``, ``.to()``, an optimizer step): the key is each tensor's
        identity, version counter, storage, dtype and device.
        """
        tensors = [*self.members.parameters(), *self.members.buffers()]
        key = tuple((id(t), t._version, t.data_ptr(), t.dtype, t.device) for t in tensors)
        if self._stacked is None or self._stacked[0] != key:
            params, buffers = stack_module_state([_Call(m) for m in self.members])
            self._stacked = (key, {k: v.detach() for k, v in params.items()}, buffers)
        return self._stacked[1], self._stacked[2]

    def _batched(self, *args: Tensor | int | None, dims: tuple) -> tuple:
        """``_Call(member)(*args)`` for every member at once.

        ``dims`` holds one entry per arg: a vmap in_dim (0: one per member, None: shared) or
        ``"const"`` (not a tensor, passed as is).
        """
        params, buffers = self._stack()

        def one(p: dict, b: dict, *tensors: Tensor | None) -> tuple[Tensor, ...]:
            full = iter(tensors)
            call_args = [next(full) if d != "const" else a for a, d in zip(args, dims,
                                                                            strict=True)]
            return functional_call(self._shell[0], (p, b), tuple(call_args))

        tensor_args = [a for a, d in zip(args, dims, strict=True) if d != "const"]
        in_dims = (0, 0, *[d for d in dims if d != "const"])
        with torch.no_grad():
            return vmap(one, in_dims=in_dims)(params, buffers, *tensor_args)

    # ------------------------------------------------------------------ the rollout protocol
    def observe(self, obs_hist: Tensor, act_hist: Tensor) -> EnsembleState:
        """Filters a real history with every member.

        A loop over the members on their own (fused) paths: a history is one sequence, where
        the vmapped reference path costs several times the K fused unrolls.

        Args:
            obs_hist: ``[T + 1, D]`` real observations o_0 .. o_T.
            act_hist: ``[T, A]`` real actions a_0 .. a_{T-1}.

        Returns:
            An :class:`EnsembleState` (``h`` ``[K, 1, S]``, or the shared window while T < k).
        """
        states = [m.observe(obs_hist, act_hist) for m in self.members]
        if states[0].h is None:
            return EnsembleState(None, states[0].t, states[0].obs_window, states[0].act_window)
        return EnsembleState(torch.stack([s.h for s in states]), states[0].t, None, None)

    def rollout(self, o_t: Tensor, action_seqs: Tensor,
                state: EnsembleState | None = None) -> EnsembleRollout:
        """Predicts H steps of every member for N candidates in one batched call.

        :meth:`rollout_fused` where :attr:`fused`, else :meth:`rollout_vmap` (or
        :meth:`rollout_loop` with ``batched=False``). Runs without gradients and without gate
        noise (eval semantics, whatever the mode).

        Args:
            o_t: ``[D]`` or ``[N, D]`` current observation.
            action_seqs: ``[N, H, A]`` candidate actions.
            state: from :meth:`observe`, or ``None`` at the episode start.

        Returns:
            An :class:`EnsembleRollout`: ``obs`` ``[N, H, D]`` the member mean, ``members``
            the per-member :class:`~world_models.model.Rollout` ``[K, N, H, *]``.
        """
        if not self.batched:
            return self.rollout_loop(o_t, action_seqs, state)
        if self.fused:
            return self.rollout_fused(o_t, action_seqs, state)
        return self.rollout_vmap(o_t, action_seqs, state)

    def _check_state(self, o_t: Tensor, action_seqs: Tensor,
                     state: EnsembleState | None) -> int:
        n = check_rollout_inputs(self.config, o_t, action_seqs)
        if state is not None and state.h is not None:
            _check("rollout", "state.h", state.h, f"[K={self.size}, 1 or N={n}, S]",
                   state.h.ndim == 3 and state.h.shape[0] == self.size
                   and state.h.shape[1] in (1, n))
        return n

    def rollout_fused(self, o_t: Tensor, action_seqs: Tensor,
                      state: EnsembleState | None = None) -> EnsembleRollout:
        """:meth:`rollout` on the members' fast path, all K in one fused time loop.

        While the f_init window is open (T < k: ``state`` is ``None`` or has no ``h``) every
        member first completes it on its own (:meth:`WorldModel.rollout` does the same), then
        the K rollouts run as one.

        Raises:
            ValueError: where :attr:`fused` is false (naming model type and impl).
        """
        if not self.fused:
            raise ValueError(f"Ensemble.rollout_fused: no batched fast path for model_type "
                             f"{self.config.model_type!r} with impl {self.config.impl!r}")
        n, cfg = self._check_state(o_t, action_seqs, state), self.config
        o_t = o_t.reshape(-1, cfg.obs_dim).expand(n, -1)
        if state is not None and state.h is not None:
            h0 = state.h.expand(-1, n, -1)
        else:
            window = ModelState(None, 0, o_t[:, None], o_t.new_zeros(n, 0, cfg.act_dim)) if (
                state is None) else state.member(0)
            with torch.inference_mode():
                h0 = torch.stack([m._open_window(window, action_seqs) for m in self.members])
        obs, latent, gates = self._fused[0].rollout(h0, o_t, action_seqs, self.fast_tanh)
        return EnsembleRollout(obs.mean(0), latent[0], None if gates is None else gates[0],
                               Rollout(obs, latent, gates))

    def rollout_vmap(self, o_t: Tensor, action_seqs: Tensor,
                     state: EnsembleState | None = None) -> EnsembleRollout:
        """:meth:`rollout` as one vmapped call of the reference path over the stacked members."""
        self._check_state(o_t, action_seqs, state)
        if state is None:
            h, t, obs_w, act_w = None, 0, None, None
        else:
            h, t, obs_w, act_w = state.h, state.t, state.obs_window, state.act_window
        dims = (None, None, 0 if h is not None else "const", "const",
                None if obs_w is not None else "const", None if act_w is not None else "const")
        out = self._batched(o_t, action_seqs, h, t, obs_w, act_w, dims=dims)
        gates = out[2] if self.has_gates else None
        members = Rollout(out[0], out[1], gates)
        return EnsembleRollout(out[0].mean(0), out[1][0], None if gates is None else gates[0],
                               members)

    def rollout_loop(self, o_t: Tensor, action_seqs: Tensor,
                     state: EnsembleState | None = None) -> EnsembleRollout:
        """:meth:`rollout` as a Python loop over the members, each on its own path."""
        preds = [m.rollout(o_t, action_seqs, None if state is None else state.member(i))
                 for i, m in enumerate(self.members)]
        obs = torch.stack([p.obs for p in preds])
        latent = torch.stack([p.latent for p in preds])
        gates = torch.stack([p.gates for p in preds]) if self.has_gates else None
        return EnsembleRollout(obs.mean(0), latent[0], None if gates is None else gates[0],
                               Rollout(obs, latent, gates))

    def rollout_assigned(self, o_t: Tensor, action_seqs: Tensor, state: EnsembleState | None,
                         assign: Tensor) -> Rollout:
        """Candidate n rolled out by member ``assign[n]`` only (PETS' TS-inf), on its fast path.

        Each member rolls out its own candidates, so the cost is about one model's rollout of
        the N candidates, whatever K.

        Args:
            o_t: ``[D]`` or ``[N, D]`` current observation.
            action_seqs: ``[N, H, A]`` candidate actions.
            state: from :meth:`observe`, or ``None`` at the episode start.
            assign: ``[N]`` member index in ``[0, K)`` of every candidate.

        Returns:
            A :class:`~world_models.model.Rollout` ``[N, H, *]``: row n is member
            ``assign[n]``'s prediction.
        """
        n, cfg = action_seqs.shape[0], self.config
        if assign.shape != (n,) or bool((assign < 0).any()) or bool((assign >= self.size).any()):
            raise ValueError(f"Ensemble.rollout_assigned: assign must be [N={n}] member indices "
                             f"in [0, {self.size}), got shape {tuple(assign.shape)}")
        o_t = o_t.reshape(-1, cfg.obs_dim).expand(n, -1)
        parts: list[tuple[Tensor, Rollout]] = []
        for k, member in enumerate(self.members):
            rows = (assign == k).nonzero().squeeze(1)
            if not rows.numel():
                continue
            sub = None
            if state is not None:
                sub = state.member(k)
                if sub.h is not None and sub.h.shape[0] == n:
                    sub = sub._replace(h=sub.h[rows])
            parts.append((rows, member.rollout(o_t[rows], action_seqs[rows], sub)))

        def gather(field: int) -> Tensor | None:
            first = parts[0][1][field]
            if first is None:
                return None
            out = first.new_empty((n, *first.shape[1:]))
            for rows, pred in parts:
                out[rows] = pred[field]
            return out

        return Rollout(gather(0), gather(1), gather(2))

    # ------------------------------------------------------------------ evaluation
    def forward(self, obs: Tensor, actions: Tensor, *, teacher_prob: float = 1.0,
                generator: torch.Generator | None = None) -> SequenceOutput:
        """The members' mean prediction of :meth:`WorldModel.forward` (a loop over members).

        ``latent`` and ``gates`` are the first member's; ``gate_reg`` the members' mean.
        """
        outs = [m(obs, actions, teacher_prob=teacher_prob, generator=generator)
                for m in self.members]
        pred = torch.stack([o.pred_obs for o in outs]).mean(0)
        gate_reg = torch.stack([o.gate_reg for o in outs]).mean()
        return SequenceOutput(pred, outs[0].latent, outs[0].gates, gate_reg)

    def initial_latent(self, obs: Tensor, actions: Tensor) -> Tensor:
        """The first member's h_0 (see :meth:`WorldModel.initial_latent`)."""
        return self.members[0].initial_latent(obs, actions)

    def member_copies(self) -> list[WorldModel]:
        """Independent copies of the members (e.g. to train one further)."""
        return [copy.deepcopy(m) for m in self.members]

