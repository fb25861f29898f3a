"""GateL0RD as a recurrent core, and its fast path over whole sequences (``impl="fused"``).

Symbols: T = time steps, B = batch, D = obs_dim, A = act_dim, I = input size of the cell (output
of f_pre), H = latent size, O = output size of the cell (= H here), nO = 2 O (p and o; O without
output gate), c = ``residual_scale``, out_l = width of g/r layer l (2^(L-1-l) H for L layers,
:func:`~world_models.cell.gr_widths`; the last one is H), G_l = 2 out_l (g and r stacked).

The fast path unrolls f_pre -> :class:`~world_models.cell.GateL0RDCell` -> f_post with scheduled
sampling, on the same parameters as the reference path, and is equivalent to the reference loop
of :meth:`world_models.model.WorldModel._unroll` (``impl="reference"``)::

    for t in range(T):
        o_in = o_hat if own[t] else obs[t]                  # scheduled sampling
        x = f_pre(cat([o_in, act[t]]))
        y, h, gate[t] = cell(x, h, noise=noise[t])
        o_hat = o_in + c * f_post(y)

tests/world_models/test_cell.py checks outputs and all gradients against it in float64.
Training cannot batch over time (predictions are fed back), so the cost is the number of small
operations per step. What keeps it low:

- g and r, and p and o, run as one matrix product each (the cell stores them stacked:
  ``gr_weights[l]`` is ``[2, out_l, in_l]`` = ``[G_l, in_l]``); deeper g/r layers use the
  block-diagonal ``[G_l, G_{l-1}]``. The last layer's output is z = [s; r] (``2H`` rows).
  o = sigmoid(z) is computed as (1 + tanh(z / 2)) / 2 so that one tanh covers p and o.
- The pre-activations of the first g/r layer and of p/o share one buffer, step after step
  (``_Workspace.xin``: ``[z_t; po_t]``, then ``[z_{t+1}; po_{t+1}]``): x_t enters z_t and po_t,
  h_t enters po_t and z_{t+1}, and both pairs are adjacent in memory, so each is one product
  per step (and one product per weight gradient).
- Every buffer is pre-filled before the loop with what does not depend on the recurrence (biases,
  the gate noise, the action part of f_pre, the fed-back part of f_post's bias); the loop only
  adds products in place. With real inputs only (teacher forcing, ``observe``) f_pre and every
  input projection run for all T at once, and so does everything after h_t but the products
  with h_t.
- Training uses a hand-written backward through time (:class:`_Sequence`): local derivatives
  for all steps at once, then about 13 small in-place operations per step, then each weight
  gradient as one batched product over the T steps.
- Activations are stored feature-major, ``[T, W, B]``, so that the g and r halves (and p and o)
  of a fused product are contiguous blocks for the elementwise work.
- The buffers and their per-step views live in a per-core pool of workspaces and are reused by
  the next call of the same shape (fresh large tensors cost page faults; views cost time).
  A workspace belongs to one forward until its backward has run, so interleaved forwards are
  safe. The loops run under ``torch.inference_mode``; eval mode draws no noise.

- The time loops themselves (about 15 small operations per step forward with scheduled sampling,
  13 backward) are :mod:`world_models.fused_steps`: Python, and the same operations compiled
  (C++, built on first use), which saves the interpreter's share of each operation; their
  dispatch cost is the floor of this design (benchmarks/bench_world_models.py measures it).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from world_models.cell import GateL0RDCell, gr_widths
from world_models.fused_steps import HEAVISIDE, MIXED, OWN, REAL, RETANH, SIGMOID, loops
from world_models.heads import TanhMLP
from world_models.rnn import CoreStep, RecurrentCore, WorkspacePool, feed_mode

_FEEDS = {"real": REAL, "mixed": MIXED, "own": OWN}
_GATES = {"retanh": RETANH, "sigmoid": SIGMOID, "heaviside": HEAVISIDE}


class GateL0RDCore(RecurrentCore):
    """The GateL0RD cell as a core: state = latent = h ``[B, H]``, y = cell output ``[B, H]``.

    Args:
        input_size: I.
        hidden_size: H (the output size is H too).
        **cell_kwargs: ``gate_layers``, ``gate_noise_std``, ``gate``, ``output_gate`` of
            :class:`~world_models.cell.GateL0RDCell`.
    """

    def __init__(self, input_size: int, hidden_size: int, **cell_kwargs) -> None:
        super().__init__()
        self.cell = GateL0RDCell(input_size, hidden_size, hidden_size, **cell_kwargs)
        self.state_size = self.output_size = self.latent_size = self.noise_size = hidden_size
        self._pool = WorkspacePool()

    def step(self, x: Tensor, state: tuple[Tensor, ...], t: int,
             noise: Tensor | None = None) -> CoreStep:
        """One reference cell step (see :class:`~world_models.cell.GateL0RDCell`)."""
        y, h, gate = self.cell(x, state[0], noise=noise)
        return CoreStep(y, (h,), h, gate)


class _Spec(NamedTuple):
    feed: str  # "real": o_in = obs; "mixed": own prediction where own[t]; "own": after step 0
    gate: str
    output_gate: bool
    scale: float  # c
    hidden: int  # H
    n_pre: int  # f_pre layers
    n_gr: int  # g/r layers

    @property
    def gr_widths(self) -> tuple[int, ...]:
        """out_l of each g/r layer (the cell's ``gr_widths``); the last one is H."""
        return gr_widths(self.hidden, self.n_gr)

    @property
    def post_scale(self) -> float:
        """Scale of f_post on the stored y (2 y with output gate, see _Workspace.y)."""
        return self.scale / 2 if self.output_gate else self.scale


def _flat_params(f_pre: TanhMLP, cell: GateL0RDCell, f_post: nn.Linear) -> list[Tensor]:
    out = [t for m in f_pre.linears for t in (m.weight, m.bias)]
    out += [t for pair in zip(cell.gr_weights, cell.gr_biases, strict=True) for t in pair]
    return out + [cell.po_weight, cell.po_bias, f_post.weight, f_post.bias]


class _Weights(NamedTuple):
    """Working forms of the parameters for one call; activations are feature-major ``[W, B]``."""

    w1o: Tensor  # [W1, D] observation part of f_pre's first layer
    w1a: Tensor  # [W1, A] action part
    b1: Tensor  # [W1, 1]
    pre: list[tuple[Tensor, Tensor]]  # f_pre layers 2..: weight [out, in], bias [out, 1]
    wx: Tensor  # [G_0 + nO, I] input part of the first g/r layer (g rows, r rows) and of p/o
    w0h: Tensor  # [G_0, H] first g/r layer, latent part (for h_0; see wh)
    gr: list[Tensor]  # deeper g/r layers l = 1..: block-diagonal [G_l, G_{l-1}]
    biases: list[Tensor]  # [G_l, 1] bias of each g/r layer
    wh: Tensor  # [nO + G_0, H] latent parts of p/o (o rows halved) and of the first g/r layer
    bpo: Tensor  # [nO, 1]
    halve: Tensor  # [nh] 1 for the p rows, 1/2 for the o rows
    cw: Tensor  # [D, O] f_post weight times post_scale
    cb: Tensor  # [D, 1] f_post bias times c


def _weights(spec: _Spec, params: Sequence[Tensor], obs_dim: int) -> _Weights:
    it = iter(params)
    w1, b1 = next(it), next(it)
    pre = [(w, b[:, None]) for w, b in [(next(it), next(it)) for _ in range(spec.n_pre - 1)]]
    gr = [(next(it), next(it)) for _ in range(spec.n_gr)]
    po_w, po_b, post_w, post_b = (next(it) for _ in range(4))
    w0 = gr[0][0].flatten(0, 1)  # [G_0, I + H], a view
    inp = w0.shape[1] - spec.hidden
    halve = po_b.new_tensor([1.0, 0.5][: po_b.shape[0]])
    wpo = (po_w * halve[:, None, None]).flatten(0, 1)  # [nO, I + H]
    bpo = (po_b * halve[:, None]).flatten()[:, None]
    return _Weights(
        w1[:, :obs_dim], w1[:, obs_dim:], b1[:, None], pre,
        torch.cat([w0[:, :inp], wpo[:, :inp]]), w0[:, inp:],
        [torch.block_diag(w[0], w[1]) for w, _ in gr[1:]], [b.flatten()[:, None] for _, b in gr],
        torch.cat([wpo[:, inp:], w0[:, inp:]]), bpo, halve,
        spec.post_scale * post_w, spec.scale * post_b[:, None])


class _Workspace:
    """Feature-major buffers ``[T, W, B]`` for one call shape, with per-step views made once.

    Feature-major, the g and r halves (and p and o) of a fused product are contiguous blocks.
    The backward buffers are made on the first backward, so inference-only shapes stay small.
    """

    def __init__(self, spec: _Spec, steps: int, batch: int, widths: list[int], obs_dim: int,
                 like: Tensor) -> None:
        hid, two = spec.hidden, 2 * spec.hidden  # O = H
        self.gr_rows = gr_rows = [2 * n for n in spec.gr_widths]  # G_l; G_{L-1} = 2H
        self.spec, self.widths, self.like = spec, widths, like.new_zeros(())
        self.steps, self.batch, self.obs_dim = steps, batch, obs_dim
        new = self._new
        self.n_po = n_po = two if spec.output_gate else hid
        self.obs, self.e = new(obs_dim), new(obs_dim)  # real and fed ("mixed") observations
        self.pre = [new(w) for w in widths]  # f_pre activations
        # [first g/r layer; p/o] per step, T + 1 rows: x_t enters the first g/r layer and p/o at
        # t, h_t enters p/o at t and the first g/r layer at t + 1 - both pairs are adjacent in
        # memory ("xin" and "hz" views), so each is one product per step; row T is scratch
        g0 = gr_rows[0]
        self.xin = new(g0 + n_po, steps + 1)
        first, self.po = self.xin[:steps, :g0], self.xin[:steps, g0:]  # po: [p; q]
        if spec.n_gr == 1:  # the first g/r layer is the last one (G_0 = 2H)
            self.mid, self.z = [], first
        else:  # hidden g/r activations (G_l rows), the first one in xin; z: the last layer
            self.mid, self.z = [first, *(new(n) for n in gr_rows[1:-1])], new(two)
        # z = [tanh(s) (retanh) or s; r]
        self.y = new(hid) if spec.output_gate else self.po  # p (1 + q) = 2 y; p without o
        self.pred = new(obs_dim)  # o_hat_{t+1}
        self.h = new(hid, steps + 1)  # h_0 .. h_T
        self.lam = new(hid)  # Lambda_t
        self.views: dict = {}
        self._add_views(("e", "xin", "z", "po", "y", "pred", "h", "lam"), ("pre", "mid"))
        v = self.views
        v["s"], v["r"] = self.z[:, :hid].unbind(0), self.z[:, hid:].unbind(0)
        v["p"], v["q"] = self.po[:, :hid].unbind(0), self.po[:, hid:].unbind(0)
        v["hz"] = _shifted(self.xin, g0).unbind(0)
        self.has_backward = False

    def _new(self, width: int, steps: int | None = None) -> Tensor:
        return self.like.new_zeros(steps or self.steps, width, self.batch)

    def _add_views(self, names: Sequence[str], list_names: Sequence[str]) -> None:
        for name in names:
            self.views[name] = getattr(self, name).unbind(0)
        for name in list_names:
            self.views[name] = [x.unbind(0) for x in getattr(self, name)]

    def ensure_backward(self) -> None:
        """Makes the buffers of the backward pass: local derivatives and gradients."""
        if self.has_backward:
            return
        new, two, hid = self._new, 2 * self.spec.hidden, self.spec.hidden
        g0 = self.gr_rows[0]
        self.d_gate = new(hid)
        self.k_gr, self.g_gr, self.keep_old, self.g_lat = (new(two) for _ in range(4))
        self.d_po = new(self.n_po)
        self.d_mid = [new(n) for n in self.gr_rows[:-1]]  # the layout of mid
        self.d_pre, self.dz_pre = [new(w) for w in self.widths], [new(w) for w in self.widths]
        self.dxin = new(g0 + self.n_po, self.steps + 1)  # gradients in the layout of xin
        self.dz_po = self.dxin[: self.steps, g0:]
        self.dz_gr = [self.dxin[: self.steps, :g0], *(new(n) for n in self.gr_rows[1:])]
        self.d_o = new(self.obs_dim)
        self.dh = self.like.new_zeros(two, self.batch)  # dL/dh carried as [dh; dh]
        self.d_oin = self.like.new_zeros(self.obs_dim, self.batch)
        self.one = self.like.new_ones(())
        self._add_views(("k_gr", "g_gr", "keep_old", "g_lat", "d_po", "dxin", "dz_po", "d_o"),
                        ("d_mid", "d_pre", "dz_pre", "dz_gr"))
        self.views["dhz"] = _shifted(self.dxin, g0).unbind(0)
        self.has_backward = True


def _shifted(buf: Tensor, offset: int) -> Tensor:
    """``[T, W, B]`` view whose step t is ``cat([buf[t, offset:], buf[t + 1, :offset]])``.

    ``buf`` is a contiguous ``[T + 1, W, B]`` buffer; the pair is adjacent in its memory.
    """
    rows, width, batch = buf.shape
    flat = buf.view(-1)[offset * batch : (offset + (rows - 1) * width) * batch]
    return flat.view(rows - 1, width, batch)


def _fm(x: Tensor) -> Tensor:
    return x.transpose(-1, -2)  # [T, B, W] <-> [T, W, B] (feature-major), a view


def _bmm_(out: Tensor, weight: Tensor, x: Tensor) -> Tensor:
    return out.baddbmm_(weight.expand(x.shape[0], -1, -1), x)  # out[t] += weight @ x[t]


def _forward(spec: _Spec, w: _Weights, ws: _Workspace, obs: Tensor, keep: Tensor | None,
             act: Tensor, h0: Tensor, noise: Tensor | None, fast_tanh: bool = False) -> None:
    """Runs the unrolled model (module docstring), writing every activation into ``ws``.

    ``fast_tanh``: the time loop's tanh is :func:`~world_models.fused_steps.fast_tanh_` (no
    gradients flow through it: for rollouts only).
    """
    hid, real, mixed = spec.hidden, spec.feed == "real", spec.feed == "mixed"
    steps = act.shape[0]
    # pre-fill everything that does not depend on the recurrence
    ws.obs[: obs.shape[0]].copy_(_fm(obs))
    _bmm_(ws.pre[0].copy_(w.b1), w.w1a, _fm(act))
    for buf, (_, b) in zip(ws.pre[1:], w.pre, strict=True):
        buf.copy_(b)
    for buf, b in zip([*ws.mid, ws.z], w.biases, strict=True):
        buf.copy_(b)
    if noise is not None:
        ws.z[:, :hid].add_(_fm(noise))
    ws.po.copy_(w.bpo)
    ws.xin[steps].zero_()
    ws.h[0].copy_(h0.t())
    if mixed:  # e_t = (1 - keep_t) o_t + keep_t o_hat_t, with c b (f_post's bias) pre-added
        keep = keep.view(steps, 1, -1)  # [T, 1, B]
        torch.mul(ws.obs, 1 - keep, out=ws.e).addcmul_(keep, w.cb)
    else:
        ws.pred.copy_(w.cb)
    if real:  # f_pre and the input projections for all steps at once
        _bmm_(ws.pre[0], w.w1o, ws.obs).tanh_()
        for layer, (w_l, _) in enumerate(w.pre):
            _bmm_(ws.pre[layer + 1], w_l, ws.pre[layer]).tanh_()
        _bmm_(ws.xin[:steps], w.wx, ws.pre[-1])
    v = ws.views
    gr_v = [*v["mid"], v["z"]]
    gr_v[0][0].addmm_(w.w0h, ws.h[0])  # h_0 enters the first g/r layer at t = 0
    loops().forward_steps(
        _FEEDS[spec.feed], _GATES[spec.gate], spec.output_gate,
        ws.like if keep is None else keep, ws.obs[0], w.w1o, [w_l for w_l, _ in w.pre], w.wx,
        w.gr, w.wh, w.cw, v["e"], v["pre"], v["xin"], gr_v, v["s"], v["r"], v["lam"], v["h"],
        v["hz"], v["po"], v["p"], v["q"], v["y"], v["pred"], fast_tanh)
    if mixed:
        ws.pred.add_(w.cb)
    if real:  # nothing after h_t feeds back: the outputs for all steps at once
        ws.po.tanh_()
        if spec.output_gate:
            torch.addcmul(ws.po[:, :hid], ws.po[:, :hid], ws.po[:, hid:], out=ws.y)
        _bmm_(ws.pred.add_(ws.obs), w.cw, ws.y)


def _one_minus_square(ws: _Workspace, a: Tensor, out: Tensor) -> Tensor:
    return torch.addcmul(ws.one, a, a, value=-1, out=out)  # 1 - a^2


def _local_derivatives(spec: _Spec, ws: _Workspace, g_lat: Tensor | None,
                       g_gates: Tensor | None) -> None:
    """Fills the derivatives of every activation, for all steps at once."""
    hid, one_minus_sq = spec.hidden, _one_minus_square
    lam, ts, r = ws.lam, ws.z[:, :hid], ws.z[:, hid:]
    if spec.gate == "retanh":
        one_minus_sq(ws, ts, ws.d_gate).mul_(ts >= 0)
    elif spec.gate == "sigmoid":
        torch.addcmul(lam, lam, lam, value=-1, out=ws.d_gate)  # Lambda (1 - Lambda)
    else:
        ws.d_gate.fill_(1.0)  # straight-through
    # dL/dh_t is carried duplicated, [dh; dh]: one product with k_gr gives [ds; dr]
    torch.sub(r, ws.h[:-1], out=ws.k_gr[:, :hid]).mul_(ws.d_gate)
    one_minus_sq(ws, r, ws.k_gr[:, hid:]).mul_(lam)
    if g_gates is None:  # gate_reg (and gates) gradient on s; the r half stays zero
        ws.g_gr.zero_()
    else:
        torch.mul(_fm(g_gates), ws.d_gate, out=ws.g_gr[:, :hid])
    torch.sub(1, lam, out=ws.keep_old[:, :hid])
    ws.keep_old[:, hid:] = ws.keep_old[:, :hid]
    if g_lat is None:
        ws.g_lat.zero_()
    else:
        ws.g_lat[:, :hid] = _fm(g_lat)
        ws.g_lat[:, hid:] = _fm(g_lat)
    if spec.output_gate:  # y2 = p (1 + q): dy2/dz_p = (1 + q)(1 - p^2), dy2/dz_q = p (1 - q^2)
        p, q = ws.po[:, :hid], ws.po[:, hid:]
        dp = one_minus_sq(ws, p, ws.d_po[:, :hid])
        dp.addcmul_(dp, q)
        one_minus_sq(ws, q, ws.d_po[:, hid:]).mul_(p)
    else:
        one_minus_sq(ws, ws.po, ws.d_po)
    for a, d in zip([*ws.mid, *ws.pre], [*ws.d_mid, *ws.d_pre], strict=True):
        one_minus_sq(ws, a, d)


def _backward(spec: _Spec, w: _Weights, ws: _Workspace, keep: Tensor | None,
              g_pred: Tensor | None, g_lat: Tensor | None, g_gates: Tensor | None) -> None:
    """Backward through time: gradients of every pre-activation into ``ws``."""
    real, mixed = spec.feed == "real", spec.feed == "mixed"
    ws.ensure_backward()
    _local_derivatives(spec, ws, g_lat, g_gates)

    def twice_t(x: Tensor) -> Tensor:  # [x, x]^T, for dL/dh carried as [dh; dh]
        return torch.cat([x, x], dim=1).t()

    heads = w.halve.shape[0]
    # transposed weights are views: the matrix products read them as transposed operands
    cw2_t = twice_t(w.cw) if heads == 2 else w.cw.t()  # [nO, D]: dL/d[p; q] from dL/do_hat
    wh2_t, w0h2_t = twice_t(w.wh), twice_t(w.w0h)
    wx_t, w1o_t = w.wx.t(), w.w1o.t()
    gr_t, pre_t = [w_l.t() for w_l in w.gr], [w_l.t() for w_l, _ in w.pre]
    if g_pred is None:
        ws.d_o.zero_()
    else:
        ws.d_o.copy_(_fm(g_pred))
    v = ws.views
    if real:
        _bmm_(ws.dz_po.zero_(), cw2_t, ws.d_o).mul_(ws.d_po)
    ws.dxin[-1].zero_()  # the first g/r layer's gradient at t = T
    ws.dh.copy_(v["g_lat"][-1])
    keep = keep.view(keep.shape[0], 1, -1) if mixed else ws.like  # [T, 1, B]
    loops().backward_steps(
        _FEEDS[spec.feed], keep, cw2_t, wh2_t, gr_t, wx_t, pre_t, w1o_t, ws.dh, ws.d_oin,
        v["d_o"], v["dz_po"], v["d_po"], v["dhz"], v["g_gr"], v["k_gr"], v["dz_gr"], v["d_mid"],
        v["g_lat"], v["keep_old"], v["dxin"], v["dz_pre"], v["d_pre"])
    ws.dh.addmm_(w0h2_t, ws.dz_gr[0][0])  # dL/dh_0
    if real:  # f_pre backward for all steps at once
        _bmm_(ws.dz_pre[-1].zero_(), wx_t, ws.dxin[:-1]).mul_(ws.d_pre[-1])
        for layer in range(len(pre_t) - 1, -1, -1):
            _bmm_(ws.dz_pre[layer].zero_(), pre_t[layer], ws.dz_pre[layer + 1])
            ws.dz_pre[layer].mul_(ws.d_pre[layer])


def _outer(dz: Tensor, a: Tensor) -> Tensor:
    return torch.bmm(dz, a.transpose(1, 2)).sum(0)  # sum_t dz[t] @ a[t]^T: [out, in]


def _param_grads(spec: _Spec, w: _Weights, ws: _Workspace, act: Tensor) -> list[Tensor]:
    """Gradients of the parameters in ``_flat_params`` order (outside inference mode)."""
    hid, heads = spec.hidden, w.halve.shape[0]
    if spec.feed == "mixed":
        o_in = ws.e
    elif spec.feed == "real":
        o_in = ws.obs
    else:
        o_in = torch.cat([ws.obs[:1], ws.pred[:-1]])
    x, h = ws.pre[-1], ws.h[1:]

    def bias(d: Tensor) -> Tensor:
        return d.sum((0, 2))

    d0 = ws.dz_pre[0]
    out = [_outer(d0, torch.cat([o_in, _fm(act)], dim=1)), bias(d0)]  # [W1, D + A]
    for d, a in zip(ws.dz_pre[1:], ws.pre[:-1], strict=True):
        out += [_outer(d, a), bias(d)]
    # the first g/r layer and p/o in their interleaved layout (_Workspace.xin): one product for
    # their x parts; one for their h parts (h_t meets p/o at t and the g/r layer at t + 1)
    outs = spec.gr_widths
    g0 = 2 * outs[0]
    dxin = ws.dxin[:-1]
    g_x, b_xin = _outer(dxin, x), bias(dxin)  # [G_0 + nO, I], [G_0 + nO]
    g_h = _outer(_shifted(ws.dxin, g0), h)  # [nO + G_0, H]: p/o rows, then g/r rows
    g_h0 = torch.mm(ws.dz_gr[0][0], ws.h[0].t())  # the g/r layer at t = 0 meets h_0
    out += [torch.cat([g_x[:g0], g_h[-g0:] + g_h0], dim=1).view(2, outs[0], -1),
            b_xin[:g0].view(2, outs[0])]
    # deeper layers: the diagonal blocks of block_diag, [out_l, out_{l-1}] each
    for d, a, n, m in zip(ws.dz_gr[1:], ws.mid, outs[1:], outs[:-1], strict=True):
        out += [torch.stack([_outer(d[:, :n], a[:, :m]), _outer(d[:, n:], a[:, m:])]),
                bias(d).view(2, n)]
    g_po = torch.cat([g_x[g0:], g_h[:-g0]], dim=1).view(heads, hid, -1)
    out += [g_po.mul_(w.halve[:, None, None]), b_xin[g0:].view(heads, hid).mul_(w.halve[:, None])]
    out += [_outer(ws.d_o, ws.y).mul_(spec.post_scale), bias(ws.d_o).mul_(spec.scale)]
    return out


def _from_fm(x: Tensor, batch_first: bool = False) -> Tensor:
    """``[T, W, B]`` -> new ``[T, B, W]``, or new ``[B, T, W]`` with ``batch_first``."""
    view = x.permute(2, 0, 1) if batch_first else _fm(x)
    return view.clone(memory_format=torch.contiguous_format)


class _Sequence(torch.autograd.Function):
    """Forward and hand-written backward through time of the unrolled model (module docstring)."""

    @staticmethod
    def forward(ctx, spec: _Spec, pool: WorkspacePool, obs: Tensor, keep: Tensor | None,
                act: Tensor, h0: Tensor, noise: Tensor | None, *params: Tensor):
        ctx.set_materialize_grads(False)
        with torch.inference_mode():
            w = _weights(spec, params, obs.shape[-1])
            key, ws = pool.take_for(spec, params, obs, act, _Workspace)
            _forward(spec, w, ws, obs, keep, act, h0, noise)
        ctx.spec, ctx.pool, ctx.key, ctx.ws, ctx.w = spec, pool, key, ws, w
        ctx.save_for_backward(keep, act)
        return _from_fm(ws.pred), _from_fm(ws.h[1:]), _from_fm(ws.lam)

    @staticmethod
    def backward(ctx, g_pred: Tensor | None, g_lat: Tensor | None, g_gates: Tensor | None):
        if ctx.ws is None:
            raise RuntimeError("GateL0RD fused path: a second backward through the same forward "
                               "is not supported; use impl='reference' for that")
        spec, ws, w = ctx.spec, ctx.ws, ctx.w
        keep, act = ctx.saved_tensors
        with torch.inference_mode():
            _backward(spec, w, ws, keep, g_pred, g_lat, g_gates)
        grads = _param_grads(spec, w, ws, act)
        dh0 = ws.dh[: spec.hidden].t().clone()
        ctx.pool.give(ctx.key, ws)
        ctx.ws = ctx.w = None
        return None, None, None, None, None, dh0, None, *grads


def fused_unroll(core: GateL0RDCore, f_pre: TanhMLP, f_post: nn.Linear, scale: float,
                 h0: Tensor, obs: Tensor, act: Tensor, own: Tensor | bool | None,
                 noise: Tensor | None, batch_first: bool = False, latents: bool = True,
                 fast_tanh: bool = False) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """Fast path of the unrolled model, time-major; equivalent to the loop in the module doc.

    Args:
        core: the GateL0RD core whose cell parameters are used.
        f_pre: the wrapper's f_pre.
        f_post: the wrapper's read-out.
        scale: c, the residual scale.
        h0: ``[B, H]`` initial latent state.
        obs: ``[T, B, D]`` real observations o_0 .. o_{T-1} (only ``obs[0]`` is read when
            ``own is True``).
        act: ``[T, B, A]`` actions a_0 .. a_{T-1}.
        own: ``None``: always feed ``obs``; ``True``: feed the own prediction after step 0;
            bool ``[T, B, 1]``: feed the own prediction where True (never at t = 0).
        noise: ``[T, B, H]`` gate noise epsilon, or ``None``.
        batch_first: return the outputs batch-first, ``[B, T, *]`` (each one copy out of the
            workspace; the same numbers).
        latents: False returns ``None`` for latent and gates (without gradients only; no
            copies of them are made).
        fast_tanh: compute the time loop's tanh with
            :func:`~world_models.fused_steps.fast_tanh_` (without gradients only; the ReTanh
            gate opens where the exact one would for the same pre-activation).

    Returns:
        pred ``[T, B, D]`` (o_hat_1 .. o_hat_T), latent ``[T, B, H]``, gates ``[T, B, H]``
        (contiguous; ``[B, T, *]`` with ``batch_first``).

    Raises:
        ValueError: ``fast_tanh`` where gradients are needed.
    """
    cell = core.cell
    feed, keep, obs = feed_mode(own, obs)
    spec = _Spec(feed, cell.gate, cell.output_gate, float(scale), cell.hidden_size,
                 len(f_pre.linears), cell.gate_layers)
    params = _flat_params(f_pre, cell, f_post)
    if torch.is_grad_enabled() and (h0.requires_grad or any(p.requires_grad for p in params)):
        if fast_tanh:
            raise ValueError("fused_unroll: fast_tanh is for rollouts without gradients")
        outputs = _Sequence.apply(spec, core._pool, obs, keep, act, h0, noise, *params)
        if batch_first:
            return tuple(x.transpose(0, 1).contiguous() for x in outputs)
        return outputs
    with torch.inference_mode():
        w = _weights(spec, params, obs.shape[-1])
        key, ws = core._pool.take_for(spec, params, obs, act, _Workspace)
        _forward(spec, w, ws, obs, keep, act, h0, noise, fast_tanh)
    # copies: the workspace goes back to the pool (and these are normal tensors out here)
    pred = _from_fm(ws.pred, batch_first)
    latent, gates = ((_from_fm(ws.h[1:], batch_first), _from_fm(ws.lam, batch_first))
                     if latents else (None, None))
    core._pool.give(key, ws)
    return pred, latent, gates
