"""K members' rollouts in one call on the fast path: the members' weights stacked ``[K, ...]``.

Symbols: K = members, N = candidates, H = horizon (the steps T of the loops), D = obs_dim,
A = act_dim, S = flat state size, W = rows of a buffer.

The single-model fast paths (:mod:`world_models.gatel0rd`, :mod:`world_models.fused_rnn`) keep
their activations feature-major, ``[T, W, B]``. Here the batch is B = K N, member k's
candidates in columns ``k N .. (k + 1) N - 1``, so the single model's workspace (its buffers,
its per-step views, its pre-filled biases) serves K members unchanged. Each per-step view
``[W, K N]`` is also seen as ``[K, W, N]`` (member k's columns, a view with row stride K N):
every product of the time loop is one ``baddbmm_`` of those views with the members' weights
stacked ``[K, out, in]``, and every elementwise operation runs once on all members' columns.
The time loops are :func:`~world_models.fused_steps.members_forward_steps` (GateL0RD) and
:func:`~world_models.fused_steps.members_rnn_forward_steps` (GRU, LSTM, Elman), in Python and
compiled, the rollout's loops of the single model (own predictions fed back after step 0) with
``baddbmm_`` for ``addmm_``. Only the rollout (inference, eval semantics) runs here; the
numbers equal each member's own fast path to float rounding (the products are the same, the
summation order of a product may differ).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from world_models import fused_rnn, gatel0rd
from world_models.fused_steps import loops
from world_models.model import WorldModel
from world_models.rnn import WorkspacePool

FUSED_MEMBER_TYPES = ("gatelord", *fused_rnn.FUSED_KINDS)
"""Model types whose members roll out in one call here (the Clockwork RNN does not)."""


def supports(config) -> bool:
    """Whether members of ``config`` roll out here (fused impl, a fused model type)."""
    return config.impl == "fused" and config.model_type in FUSED_MEMBER_TYPES


def _members_view(x: Tensor, k: int) -> Tensor:
    """``[..., W, K N]`` -> ``[..., K, W, N]``, member k's columns (a view)."""
    return x.unflatten(-1, (k, x.shape[-1] // k)).movedim(-2, -3)


def _views(obj, k: int):
    """The members' views of every tensor in a nest of lists and tuples."""
    if isinstance(obj, Tensor):
        return _members_view(obj, k)
    return [_views(x, k) for x in obj]


def _stack(parts: Sequence):
    """Stacks the fields of K working forms (tensors, lists and tuples of them) along dim 0."""
    first = parts[0]
    if isinstance(first, Tensor):
        return torch.stack(list(parts))
    if isinstance(first, tuple) and not hasattr(first, "_fields"):
        return tuple(_stack(p) for p in zip(*parts, strict=True))
    if isinstance(first, list):
        return [_stack(p) for p in zip(*parts, strict=True)]
    return type(first)(*(_stack(p) for p in zip(*parts, strict=True)))


class _Members(NamedTuple):
    """What one call needs of the members: the spec of their fast path and stacked weights."""

    spec: tuple
    weights: tuple  # the _Weights of gatel0rd or fused_rnn, every tensor stacked [K, ...]
    params: list[Tensor]  # the first member's flat parameters (shapes, dtype, device)
    w1a_rows: Tensor  # [W_1 K, A] f_pre's action weights, rows (w, k): a buffer's (w, k, .)
    b1_rows: Tensor  # [W_1 K, 1] its bias, likewise


class _Work:
    """A workspace for K N columns, the members' views of its per-step views, and scratch."""

    def __init__(self, module, spec: tuple, steps: int, k: int, n: int, widths: list[int],
                 obs_dim: int, like: Tensor) -> None:
        self.ws = module._Workspace(spec, steps, k * n, widths, obs_dim, like)
        self.views = {name: _views(v, k) for name, v in self.ws.views.items()}


class StackedMembers:
    """The members' rollout in one call on their fast path (see the module docstring).

    Args:
        members: the K :class:`~world_models.model.WorldModel` of one config, for which
            :func:`supports` holds.

    The stacked weights are cached and made again when a member's tensors were replaced or
    changed in place (the key is each tensor's identity, version counter, storage, dtype and
    device).
    """

    def __init__(self, members: Sequence[WorldModel]) -> None:
        self.members = members
        config = members[0].config
        if not supports(config):
            raise ValueError(f"StackedMembers: no batched fast path for model_type "
                             f"{config.model_type!r} with impl {config.impl!r}")
        self.config = config
        self.gatelord = config.model_type == "gatelord"
        self._pool = WorkspacePool()
        self._cached: tuple[tuple, _Members] | None = None

    @property
    def module(self):
        """The single model's fast-path module: ``gatel0rd`` or ``fused_rnn``."""
        return gatel0rd if self.gatelord else fused_rnn

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_cached": None}  # copies and pickles stack again

    def _spec_and_params(self, member: WorldModel) -> tuple[tuple, list[Tensor]]:
        cfg, core = self.config, member.core
        n_pre = len(member.f_pre.linears)
        if self.gatelord:
            cell = core.cell
            spec = gatel0rd._Spec("own", cell.gate, cell.output_gate, float(cfg.residual_scale),
                                  cell.hidden_size, n_pre, cell.gate_layers)
            return spec, gatel0rd._flat_params(member.f_pre, cell, member.f_post)
        spec = fused_rnn._Spec(core.kind, "own", float(cfg.residual_scale), core.hidden_size,
                               core.num_layers, n_pre)
        return spec, fused_rnn._flat_params(member.f_pre, core, member.f_post)

    def _stacked(self) -> _Members:
        tensors = [t for m in self.members for t in (*m.parameters(), *m.buffers())]
        key = tuple((id(t), t._version, t.data_ptr()) for t in tensors)
        if self._cached is None or self._cached[0] != key:
            with torch.inference_mode():
                parts = [self._spec_and_params(m) for m in self.members]
                spec, obs_dim = parts[0][0], self.config.obs_dim
                weights = _stack([self.module._weights(spec, p, obs_dim) for _, p in parts])
                rows = (weights.w1a.transpose(0, 1).flatten(0, 1),
                        weights.b1.transpose(0, 1).flatten(0, 1))
            self._cached = (key, _Members(spec, weights, parts[0][1], *rows))
        return self._cached[1]

    def rollout(self, h0: Tensor, o_t: Tensor, action_seqs: Tensor,
                fast_tanh: bool = False) -> tuple[Tensor, Tensor, Tensor | None]:
        """Every member's H-step prediction from its state, own predictions fed back.

        Args:
            h0: ``[K, N, S]`` every member's flat state for every candidate.
            o_t: ``[N, D]`` current observation.
            action_seqs: ``[N, H, A]`` candidate actions.
            fast_tanh: the time loop's tanh is :func:`~world_models.fused_steps.fast_tanh_`.

        Returns:
            pred ``[K, N, H, D]``, latent ``[K, N, H, L]`` and gates ``[K, N, H, L]`` (GateL0RD,
            else ``None``), new tensors, as each member's :meth:`WorldModel.rollout`.
        """
        k, (n, steps) = len(self.members), action_seqs.shape[:2]
        with torch.inference_mode():
            stacked = self._stacked()
            spec, w = stacked.spec, stacked.weights
            act_fm = action_seqs.transpose(0, 1).transpose(1, 2)  # [H, A, N]
            key, work = self._pool.take_for(
                spec, stacked.params, o_t, o_t.new_empty(()).expand(steps, k * n),  # the shape
                lambda *a: _Work(self.module, spec, steps, k, n, a[3], a[4], a[5]))
            self._prefill(stacked, work, o_t, act_fm, h0)
            if self.gatelord:
                self._gatelord_loop(spec, w, work, fast_tanh)
                ws = work.ws
                outputs = (ws.pred, ws.h[1:], ws.lam)
            else:
                self._rnn_loop(spec, w, work, fast_tanh)
                ws = work.ws
                outputs = (ws.pred, (ws.c if spec.kind == "lstm" else ws.h)[1:], None)
            # [H, W, K N] -> new [K, N, H, W]
            out = tuple(None if x is None else x.unflatten(-1, (k, n)).permute(2, 3, 0, 1)
                        .clone(memory_format=torch.contiguous_format) for x in outputs)
            self._pool.give(key, work)
        return out

    def _prefill(self, stacked: _Members, work: _Work, o_t: Tensor, act_fm: Tensor,
                 h0: Tensor) -> None:
        """Everything that does not depend on the recurrence, as the single model's forward."""
        ws, k, spec, w = work.ws, len(self.members), stacked.spec, stacked.weights
        steps, _, n = act_fm.shape
        mv = _members_view
        mv(ws.obs[0], k).copy_(o_t.t())
        # f_pre's first layer: bias and action part, one product per step for all members (a
        # step's [W_1, K N] is [W_1 K, N] with rows (w, k))
        pre0 = ws.pre[0].view(steps, -1, n)
        pre0.baddbmm_(stacked.w1a_rows.expand(steps, -1, -1), act_fm, beta=0).add_(
            stacked.b1_rows)
        for buf, (_, b) in zip(ws.pre[1:], w.pre, strict=True):
            mv(buf, k).copy_(b)
        mv(ws.pred, k).copy_(w.cb)
        flat = h0.reshape(k * n, -1)  # [K N, S], member-major rows as the columns
        if self.gatelord:
            for buf, b in zip([*ws.mid, ws.z], w.biases, strict=True):
                mv(buf, k).copy_(b)
            mv(ws.po, k).copy_(w.bpo)
            ws.xin[steps].zero_()
            ws.h[0].copy_(flat.t())
            first = (work.views["mid"] or [work.views["z"]])[0]  # the first g/r layer
            first[0].baddbmm_(w.w0h, mv(ws.h[0], k))  # h_0 enters it at t = 0
            return
        for buf, b in zip(ws.a, w.bias, strict=True):
            mv(buf, k).copy_(b)
        h_fm, c_fm = fused_rnn._split_state(spec, flat)
        ws.h[0].copy_(h_fm)
        if c_fm is not None:
            ws.c[0].copy_(c_fm)

    def _gatelord_loop(self, spec: tuple, w: tuple, work: _Work, fast_tanh: bool) -> None:
        v = work.views
        loops().members_forward_steps(
            gatel0rd._GATES[spec.gate], spec.output_gate, _members_view(work.ws.obs[0],
                                                                        len(self.members)),
            w.w1o, [w_l for w_l, _ in w.pre], w.wx, w.gr, w.wh, w.cw, v["pre"], v["xin"],
            [*v["mid"], v["z"]], v["s"], v["r"], v["lam"], v["h"], v["hz"], v["po"], v["p"],
            v["q"], v["y"], v["pred"], fast_tanh)

    def _rnn_loop(self, spec: tuple, w: tuple, work: _Work, fast_tanh: bool) -> None:
        v = work.views
        loops().members_rnn_forward_steps(
            fused_rnn._KINDS[spec.kind], _members_view(work.ws.obs[0], len(self.members)),
            w.w1o, [w_l for w_l, _ in w.pre], w.wx, w.wh, w.cw, v["pre"], v["cell"], v["pred"],
            fast_tanh)
