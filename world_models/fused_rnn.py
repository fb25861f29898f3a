"""The baselines' fast path over whole sequences (``impl="fused"``): GRU, LSTM and Elman stacks.

Symbols: T = time steps, B = batch, D = obs_dim, A = act_dim, I = input size of the first cell
(output of f_pre), H = hidden size per layer, n = layers, G = rows of a cell's pre-activation
a_t (GRU and LSTM 4H, Elman H), c = ``residual_scale``.

The fast path unrolls f_pre -> n stacked cells -> f_post with scheduled sampling, on the
parameters of the ``nn.GRUCell`` / ``nn.LSTMCell`` / ``nn.RNNCell`` modules of
:class:`~world_models.rnn.CellStack` (no copies: state_dicts and checkpoints are shared with the
reference path), and is equivalent to the reference loop of
:meth:`world_models.model.WorldModel._unroll` (``impl="reference"``)::

    for t in range(T):
        o_in = o_hat if own[t] else obs[t]                  # scheduled sampling
        x = f_pre(cat([o_in, act[t]]))
        for layer in range(n):
            x = state[layer] = cell[layer](x, state[layer])  # LSTM: (h, c); x = h
        o_hat = o_in + c * f_post(x)

with the cell equations of :func:`gru_step`, :func:`lstm_step` and :func:`elman_step` (the
equations PyTorch documents for its cells). tests/world_models/test_fused_baselines.py checks
outputs and every parameter gradient against the reference loop in float64. The design is
GateL0RD's (:mod:`world_models.gatel0rd`):

- a_t = W_ih x_t + W_hh h_t + b lives in one buffer per layer, pre-filled with the biases;
  the x and the h parts are added by one product each. Its rows are ordered so that every
  elementwise step covers one contiguous block: GRU ``[a_in; a_r; a_z; a_hn]`` (x enters the
  first 3H rows, h the last 3H; r and z are one sigmoid), LSTM ``[o; i; f; g]`` (one sigmoid,
  one tanh), Elman a_t is stored where h_{t+1} goes and turned into it by one tanh.
- With real inputs only (teacher forcing, ``observe``) f_pre and the input products run for all
  T at once, and the layers of a stack one after the other over the whole sequence.
- Training uses a hand-written backward through time (:class:`_Sequence`): the local
  derivatives for all steps at once (dL/da_t = dL/dh_{t+1} * K_t, row-stacked), then 3-5 small
  in-place operations per layer and step, then each weight gradient as one batched product.
  dL/dh is carried stacked as often as a_t has blocks (four times for GRU and LSTM), which the
  product with the stacked W_hh^T produces for free, so that dL/da_t is one multiplication.
- Buffers are feature-major ``[T, W, B]`` in a per-core pool of workspaces, as for GateL0RD;
  the time loops are :func:`~world_models.fused_steps.rnn_forward_steps` and
  :func:`~world_models.fused_steps.rnn_backward_steps`, in Python and compiled.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from world_models import fused_steps as fs
from world_models.fused_steps import MIXED, OWN, REAL, loops
from world_models.gatel0rd import _bmm_, _fm, _from_fm, _outer
from world_models.heads import TanhMLP
from world_models.rnn import CellStack, WorkspacePool, feed_mode

FUSED_KINDS = ("gru", "lstm", "elman")
_KINDS = {"gru": fs.GRU, "lstm": fs.LSTM, "elman": fs.ELMAN}
_FEEDS = {"real": REAL, "mixed": MIXED, "own": OWN}
_BLOCKS = {"gru": 4, "lstm": 4, "elman": 1}  # G / H: blocks of a_t, and copies of dL/dh carried


# ---------------------------------------------------------------- the cell equations
def gru_step(x: Tensor, h: Tensor, w_ih: Tensor, w_hh: Tensor, b_ih: Tensor,
             b_hh: Tensor) -> Tensor:
    """One ``nn.GRUCell`` step: ``x`` ``[B, In]``, ``h`` ``[B, H]`` -> h' ``[B, H]``.

    Weights ``[3H, In]``, ``[3H, H]`` and biases ``[3H]`` in PyTorch's row order (r, z, n).
    """
    x_r, x_z, x_n = F.linear(x, w_ih, b_ih).chunk(3, dim=-1)
    h_r, h_z, h_n = F.linear(h, w_hh, b_hh).chunk(3, dim=-1)
    r = torch.sigmoid(x_r + h_r)
    z = torch.sigmoid(x_z + h_z)
    n = torch.tanh(x_n + r * h_n)
    return (1 - z) * n + z * h


def lstm_step(x: Tensor, h: Tensor, c: Tensor, w_ih: Tensor, w_hh: Tensor, b_ih: Tensor,
              b_hh: Tensor) -> tuple[Tensor, Tensor]:
    """One ``nn.LSTMCell`` step: ``x`` ``[B, In]``, ``h``, ``c`` ``[B, H]`` -> (h', c').

    Weights ``[4H, In]``, ``[4H, H]`` and biases ``[4H]`` in PyTorch's row order (i, f, g, o).
    """
    a_i, a_f, a_g, a_o = (F.linear(x, w_ih, b_ih) + F.linear(h, w_hh, b_hh)).chunk(4, dim=-1)
    i, f, g, o = torch.sigmoid(a_i), torch.sigmoid(a_f), torch.tanh(a_g), torch.sigmoid(a_o)
    c_new = f * c + i * g
    return o * torch.tanh(c_new), c_new


def elman_step(x: Tensor, h: Tensor, w_ih: Tensor, w_hh: Tensor, b_ih: Tensor,
               b_hh: Tensor) -> Tensor:
    """One tanh ``nn.RNNCell`` step: ``x`` ``[B, In]``, ``h`` ``[B, H]`` -> h' ``[B, H]``."""
    return torch.tanh(F.linear(x, w_ih, b_ih) + F.linear(h, w_hh, b_hh))


# ---------------------------------------------------------------- working forms
class _Spec(NamedTuple):
    kind: str  # "gru", "lstm" or "elman"
    feed: str  # "real": o_in = obs; "mixed": own prediction where own[t]; "own": after step 0
    scale: float  # c
    hidden: int  # H
    layers: int  # n
    n_pre: int  # f_pre layers

    @property
    def rows(self) -> int:
        """G, the rows of a_t."""
        return _BLOCKS[self.kind] * self.hidden

    @property
    def x_rows(self) -> slice:
        """The rows of a_t that the input enters (GRU: a_in, a_r, a_z)."""
        return slice(0, 3 * self.hidden) if self.kind == "gru" else slice(0, self.rows)

    @property
    def h_rows(self) -> slice:
        """The rows of a_t that h enters (GRU: a_r, a_z, a_hn)."""
        return slice(self.hidden, self.rows) if self.kind == "gru" else slice(0, self.rows)

    def layer(self, layer: int) -> slice:
        """The rows of ``layer`` in the ``[n H]`` stacked states."""
        return slice(layer * self.hidden, (layer + 1) * self.hidden)


def _flat_params(f_pre: TanhMLP, stack: CellStack, f_post: nn.Linear) -> list[Tensor]:
    out = [t for m in f_pre.linears for t in (m.weight, m.bias)]
    out += [t for c in stack.cells for t in (c.weight_ih, c.weight_hh, c.bias_ih, c.bias_hh)]
    return out + [f_post.weight, f_post.bias]


def _to_internal(spec: _Spec, rows: Tensor, part: str) -> Tensor:
    """PyTorch's row order -> the order of a_t (see the module docstring), dim 0."""
    hid = spec.hidden
    if spec.kind == "gru":  # (r, z, n): x part -> (n, r, z); the h part keeps (r, z, n)
        return torch.cat([rows[2 * hid :], rows[: 2 * hid]]) if part == "x" else rows
    if spec.kind == "lstm":  # (i, f, g, o) -> (o, i, f, g)
        return torch.cat([rows[3 * hid :], rows[: 3 * hid]])
    return rows


def _to_torch(spec: _Spec, rows: Tensor, part: str) -> Tensor:
    """The order of a_t -> PyTorch's row order (the inverse of :func:`_to_internal`)."""
    hid = spec.hidden
    if spec.kind == "gru":
        return torch.cat([rows[hid:], rows[:hid]]) if part == "x" else rows
    if spec.kind == "lstm":
        return torch.cat([rows[hid:], rows[:hid]])
    return rows


class _Weights(NamedTuple):
    """Working forms of the parameters for one call; activations are feature-major ``[W, B]``."""

    w1o: Tensor  # [W1, D] observation part of f_pre's first layer
    w1a: Tensor  # [W1, A] action part
    b1: Tensor  # [W1, 1]
    pre: list[tuple[Tensor, Tensor]]  # f_pre layers 2..: weight [out, in], bias [out, 1]
    wx: list[Tensor]  # per layer: [x rows, In], the input weights in the order of a_t
    wh: list[Tensor]  # per layer: [h rows, H]
    bias: list[Tensor]  # per layer: [G, 1], b_ih + b_hh (GRU: b_hn apart) in the order of a_t
    cw: Tensor  # [D, H] f_post weight times c
    cb: Tensor  # [D, 1] f_post bias times c


def _weights(spec: _Spec, params: Sequence[Tensor], obs_dim: int) -> _Weights:
    it = iter(params)
    w1, b1 = next(it), next(it)
    pre = [(w, b[:, None]) for w, b in [(next(it), next(it)) for _ in range(spec.n_pre - 1)]]
    wx, wh, bias = [], [], []
    hid = spec.hidden
    for _ in range(spec.layers):
        w_ih, w_hh, b_ih, b_hh = (next(it) for _ in range(4))
        wx.append(_to_internal(spec, w_ih, "x"))
        wh.append(_to_internal(spec, w_hh, "h"))
        if spec.kind == "gru":  # [b_in; b_ir + b_hr; b_iz + b_hz; b_hn]
            b = torch.cat([b_ih[2 * hid :], b_ih[: 2 * hid] + b_hh[: 2 * hid], b_hh[2 * hid :]])
        else:
            b = _to_internal(spec, b_ih + b_hh, "x")
        bias.append(b[:, None])
    post_w, post_b = next(it), next(it)
    return _Weights(w1[:, :obs_dim], w1[:, obs_dim:], b1[:, None], pre, wx, wh, bias,
                    spec.scale * post_w, spec.scale * post_b[:, None])


_CELL_SLOTS = {  # per kind, the views of fused_steps.py's slots, in slot order (forward)
    "gru": ("px", "ph", "h", "rz", "n", "r", "z", "hn"),
    "lstm": ("px", "ph", "h", "sig", "g", "o", "i", "f", "c", "tc"),
    "elman": ("px", "ph", "h"),
}
_GRAD_SLOTS = {  # and those of the backward
    "gru": ("dp", "dpx", "dph", "k", "gh", "z4"),
    "lstm": ("dp", "dpx", "dph", "k", "gh", "kc", "f3", "gc"),
    "elman": ("dp", "dpx", "dph", "k", "gh"),
}


class _Workspace:
    """Feature-major buffers ``[T, W, B]`` for one call shape, with per-step views made once.

    The backward buffers are made on the first backward, so inference-only shapes stay small.
    """

    def __init__(self, spec: _Spec, steps: int, batch: int, widths: list[int], obs_dim: int,
                 like: Tensor) -> None:
        self.spec, self.widths, self.like = spec, widths, like.new_zeros(())
        self.steps, self.batch, self.obs_dim = steps, batch, obs_dim
        new, hid, n = self._new, spec.hidden, spec.layers
        self.obs, self.e, self.pred = new(obs_dim), new(obs_dim), new(obs_dim)
        self.pre = [new(w) for w in widths]  # f_pre activations
        self.h = new(n * hid, steps + 1)  # h_0 .. h_T of every layer, stacked
        if spec.kind == "elman":  # a_t lives where h_{t+1} goes
            self.a = [self.h[1:, spec.layer(layer)] for layer in range(n)]
        else:
            self.a = [new(spec.rows) for _ in range(n)]
        if spec.kind == "lstm":
            self.c, self.tc = new(n * hid, steps + 1), new(n * hid)
        self.views: dict = {name: getattr(self, name).unbind(0) for name in ("e", "pred")}
        self.views["pre"] = [x.unbind(0) for x in self.pre]
        self.views["cell"] = [self._cell_views(layer) for layer in range(n)]
        self.has_backward = False

    def _new(self, width: int, steps: int | None = None) -> Tensor:
        return self.like.new_zeros(steps or self.steps, width, self.batch)

    def _cell_views(self, layer: int) -> list:
        spec, a, hid = self.spec, self.a[layer], self.spec.hidden
        rows = spec.layer(layer)
        blocks = {"px": a[:, spec.x_rows], "ph": a[:, spec.h_rows], "h": self.h[:, rows]}
        if spec.kind == "gru":
            blocks.update(rz=a[:, hid : 3 * hid], n=a[:, :hid], r=a[:, hid : 2 * hid],
                          z=a[:, 2 * hid : 3 * hid], hn=a[:, 3 * hid :])
        elif spec.kind == "lstm":
            blocks.update(sig=a[:, : 3 * hid], g=a[:, 3 * hid :], o=a[:, :hid],
                          i=a[:, hid : 2 * hid], f=a[:, 2 * hid : 3 * hid], c=self.c[:, rows],
                          tc=self.tc[:, rows])
        return [blocks[slot].unbind(0) for slot in _CELL_SLOTS[spec.kind]]

    def ensure_backward(self) -> None:
        """Makes the buffers of the backward pass: local derivatives and gradients."""
        if self.has_backward:
            return
        spec, new, hid = self.spec, self._new, self.spec.hidden
        blocks = _BLOCKS[spec.kind]
        self.dp = [new(spec.rows) for _ in range(spec.layers)]  # dL/da_t
        self.k = [new(spec.rows) for _ in range(spec.layers)]  # dL/da_t per stacked dL/dh_{t+1}
        self.gh = [new(blocks * hid) for _ in range(spec.layers)]  # dL/dh_{t+1} from outside
        if spec.kind == "gru":
            self.z4 = [new(4 * hid) for _ in range(spec.layers)]
        if spec.kind == "lstm":
            self.kc, self.f3, self.gc = ([new(3 * hid) for _ in range(spec.layers)]
                                         for _ in range(3))
        self.carry = []  # per layer: [stacked dL/dh, (LSTM) its lower 3H rows, 3 dL/dc]
        for _ in range(spec.layers):
            d = self.like.new_zeros(blocks * hid, self.batch)
            self.carry.append([d, d[hid:], self.like.new_zeros(3 * hid, self.batch)]
                              if spec.kind == "lstm" else [d])
        self.d_pre, self.dz_pre = [new(w) for w in self.widths], [new(w) for w in self.widths]
        self.d_o = new(self.obs_dim)
        self.d_oin = self.like.new_zeros(self.obs_dim, self.batch)
        self.one = self.like.new_ones(())
        self.views["grad"] = [self._grad_views(layer) for layer in range(spec.layers)]
        for name in ("d_pre", "dz_pre"):
            self.views[name] = [x.unbind(0) for x in getattr(self, name)]
        self.views["d_o"] = self.d_o.unbind(0)
        self.has_backward = True

    def _grad_views(self, layer: int) -> list:
        spec = self.spec
        dp = self.dp[layer]
        blocks = {"dp": dp, "dpx": dp[:, spec.x_rows], "dph": dp[:, spec.h_rows],
                  "k": self.k[layer], "gh": self.gh[layer]}
        for name in ("z4", "kc", "f3", "gc"):
            if hasattr(self, name):
                blocks[name] = getattr(self, name)[layer]
        return [blocks[slot].unbind(0) for slot in _GRAD_SLOTS[spec.kind]]


def _split_state(spec: _Spec, flat: Tensor) -> tuple[Tensor, Tensor | None]:
    """Flat ``[B, S]`` state -> h ``[n H, B]`` and (LSTM) c ``[n H, B]``, feature-major views."""
    if spec.kind != "lstm":
        return flat.t(), None
    parts = flat.view(flat.shape[0], spec.layers, 2, spec.hidden)  # [h_l, c_l] per layer
    return parts[:, :, 0].flatten(1).t(), parts[:, :, 1].flatten(1).t()


def _join_state(spec: _Spec, h: Tensor, c: Tensor | None) -> Tensor:
    """The inverse of :func:`_split_state`: a new ``[B, S]`` tensor."""
    if c is None:
        return h.t().clone()
    batch, shape = h.shape[1], (h.shape[1], spec.layers, spec.hidden)
    return torch.stack([h.t().reshape(shape), c.t().reshape(shape)], dim=2).view(batch, -1)


# ---------------------------------------------------------------- forward and backward
def _forward(spec: _Spec, w: _Weights, ws: _Workspace, obs: Tensor, keep: Tensor | None,
             act: Tensor, h0: Tensor, fast_tanh: bool = False) -> None:
    """Runs the unrolled model (module docstring), writing every activation into ``ws``.

    ``fast_tanh``: the time loop's tanh is :func:`~world_models.fused_steps.fast_tanh_` (no
    gradients flow through it: for rollouts only).
    """
    real, mixed = spec.feed == "real", spec.feed == "mixed"
    steps, kind, top = act.shape[0], _KINDS[spec.kind], spec.layer(spec.layers - 1)
    # pre-fill everything that does not depend on the recurrence
    ws.obs[: obs.shape[0]].copy_(_fm(obs))
    _bmm_(ws.pre[0].copy_(w.b1), w.w1a, _fm(act))
    for buf, (_, b) in zip(ws.pre[1:], w.pre, strict=True):
        buf.copy_(b)
    for buf, b in zip(ws.a, w.bias, strict=True):
        buf.copy_(b)
    h0_fm, c0_fm = _split_state(spec, h0)
    ws.h[0].copy_(h0_fm)
    if c0_fm is not None:
        ws.c[0].copy_(c0_fm)
    if mixed:  # e_t = (1 - keep_t) o_t + keep_t o_hat_t, with c b (f_post's bias) pre-added
        keep = keep.view(steps, 1, -1)  # [T, 1, B]
        torch.mul(ws.obs, 1 - keep, out=ws.e).addcmul_(keep, w.cb)
    else:
        ws.pred.copy_(w.cb)
    v, pre_w = ws.views, [w_l for w_l, _ in w.pre]
    if not real:
        loops().rnn_forward_steps(
            kind, _FEEDS[spec.feed], ws.like if keep is None else keep, ws.obs[0], w.w1o, pre_w,
            w.wx, w.wh, w.cw, v["e"], v["pre"], v["cell"], v["pred"], fast_tanh)
        if mixed:
            ws.pred.add_(w.cb)
        return
    # real inputs: f_pre for all steps, then one layer after the other over the whole sequence
    _bmm_(ws.pre[0], w.w1o, ws.obs).tanh_()
    for layer, w_l in enumerate(pre_w):
        _bmm_(ws.pre[layer + 1], w_l, ws.pre[layer]).tanh_()
    for layer in range(spec.layers):
        x = ws.pre[-1] if layer == 0 else ws.h[1:, spec.layer(layer - 1)]
        _bmm_(ws.a[layer][:, spec.x_rows], w.wx[layer], x)
        loops().rnn_forward_steps(kind, REAL, ws.like, ws.like, ws.like, [], [], [w.wh[layer]],
                                  ws.like, [], [], [v["cell"][layer]], [], fast_tanh)
    _bmm_(ws.pred.add_(ws.obs), w.cw, ws.h[1:, top])


def _stacked_t(weight: Tensor, copies: int) -> Tensor:
    """``[weight^T; ...; weight^T]`` (``copies`` times): products give dL/dh stacked."""
    return weight.t() if copies == 1 else torch.cat([weight.t()] * copies)


def _local_derivatives(spec: _Spec, ws: _Workspace) -> None:
    """Fills dL/da_t per stacked dL/dh_{t+1} (and the LSTM's c terms), for all steps at once."""
    hid, one = spec.hidden, ws.one

    def blocks(x: Tensor) -> list[Tensor]:
        return [x[:, j * hid : (j + 1) * hid] for j in range(x.shape[1] // hid)]

    def repeat(src: Tensor, dst: Tensor) -> None:  # dst = [src; src; ...] along the rows
        dst.view(dst.shape[0], -1, hid, dst.shape[2]).copy_(src[:, None])

    for layer in range(spec.layers):
        a, k, rows = ws.a[layer], ws.k[layer], spec.layer(layer)
        if spec.kind == "gru":  # a = [n; r; z; a_hn], h' = n + z (h - n): k = [da_in; da_r;
            n, r, z, a_hn = blocks(a)  # da_z; da_hn] per dL/dh'
            k_in, k_r, k_z, k_hn = blocks(k)
            torch.addcmul(one, n, n, value=-1, out=k_in).addcmul_(z, k_in, value=-1)
            torch.addcmul(r, r, r, value=-1, out=k_r).mul_(k_in).mul_(a_hn)
            torch.addcmul(z, z, z, value=-1, out=k_z).mul_(ws.h[:-1, rows] - n)
            torch.mul(k_in, r, out=k_hn)
            repeat(z, ws.z4[layer])
        elif spec.kind == "lstm":  # a = [o; i; f; g], c' = i g + f c, h' = o tanh(c')
            o, i, f, g = blocks(a)  # k = [da_o per dh'; da_i, da_f, da_g per dc']
            tc, kc = ws.tc[:, rows], ws.kc[layer]
            sig, k_sig = a[:, : 3 * hid], k[:, : 3 * hid]
            torch.addcmul(sig, sig, sig, value=-1, out=k_sig)  # s (1 - s) of o, i, f
            k_o, k_i, k_f, k_g = blocks(k)
            k_o.mul_(tc), k_i.mul_(g), k_f.mul_(ws.c[:-1, rows])
            torch.addcmul(one, g, g, value=-1, out=k_g).mul_(i)
            torch.addcmul(one, tc, tc, value=-1, out=kc[:, :hid]).mul_(o)  # dc'/dh' path
            repeat(kc[:, :hid].clone(), kc)
            repeat(f, ws.f3[layer])
        else:  # h' = tanh(a)
            torch.addcmul(one, a, a, value=-1, out=k)
    for a, d in zip(ws.pre, ws.d_pre, strict=True):
        torch.addcmul(one, a, a, value=-1, out=d)  # 1 - a^2


def _backward(spec: _Spec, w: _Weights, ws: _Workspace, keep: Tensor | None,
              g_pred: Tensor | None, g_lat: Tensor | None) -> None:
    """Backward through time: dL/da_t of every layer and step, and f_pre's, into ``ws``."""
    real, mixed = spec.feed == "real", spec.feed == "mixed"
    ws.ensure_backward()
    _local_derivatives(spec, ws)
    hid, blocks, kind = spec.hidden, _BLOCKS[spec.kind], _KINDS[spec.kind]
    for buf in ws.gh:
        buf.zero_()
    if spec.kind == "lstm":
        for buf in ws.gc:
            buf.zero_()
    if g_lat is not None:  # the latent is h (GRU, Elman) or c (LSTM), stacked over layers
        lat = _fm(g_lat)  # [T, n H, B]
        targets, copies = (ws.gc, 3) if spec.kind == "lstm" else (ws.gh, blocks)
        for layer, buf in enumerate(targets):
            for block in range(copies):
                buf[:, block * hid : (block + 1) * hid] = lat[:, spec.layer(layer)]
    if g_pred is None:
        ws.d_o.zero_()
    else:
        ws.d_o.copy_(_fm(g_pred))
    cw_t = _stacked_t(w.cw, blocks)  # [blocks H, D]
    wh_t = [_stacked_t(w_l, blocks) for w_l in w.wh]
    wx_t = [w.wx[0].t()] + [_stacked_t(w_l, blocks) for w_l in w.wx[1:]]
    pre_t = [w_l.t() for w_l, _ in w.pre]
    w1o_t = w.w1o.t()
    v = ws.views
    if real:  # dL/do_hat reaches the top layer's h for all steps at once
        _bmm_(ws.gh[-1], cw_t, ws.d_o)
    for layer in range(spec.layers):
        ws.carry[layer][0].copy_(ws.gh[layer][-1])
        if spec.kind == "lstm":
            ws.carry[layer][2].copy_(ws.gc[layer][-1])
    if not real:
        keep = keep.view(keep.shape[0], 1, -1) if mixed else ws.like  # [T, 1, B]
        loops().rnn_backward_steps(
            kind, _FEEDS[spec.feed], keep, cw_t, wh_t, wx_t, pre_t, w1o_t, ws.carry, ws.d_oin,
            v["d_o"], v["dz_pre"], v["d_pre"], v["grad"])
        return
    for layer in range(spec.layers - 1, -1, -1):  # one layer after the other, top first
        loops().rnn_backward_steps(kind, REAL, ws.like, ws.like, [wh_t[layer]], [ws.like], [],
                                   ws.like, [ws.carry[layer]], ws.d_oin, v["d_o"], [], [],
                                   [v["grad"][layer]])
        if layer > 0:  # this layer's input is the layer below's h_{t+1}
            _bmm_(ws.gh[layer - 1], wx_t[layer], ws.dp[layer][:, spec.x_rows])
            ws.carry[layer - 1][0].copy_(ws.gh[layer - 1][-1])
    # f_pre backward for all steps at once
    _bmm_(ws.dz_pre[-1].zero_(), wx_t[0], ws.dp[0][:, spec.x_rows]).mul_(ws.d_pre[-1])
    for layer in range(len(pre_t) - 1, -1, -1):
        _bmm_(ws.dz_pre[layer].zero_(), pre_t[layer], ws.dz_pre[layer + 1])
        ws.dz_pre[layer].mul_(ws.d_pre[layer])


def _param_grads(spec: _Spec, ws: _Workspace, act: Tensor) -> list[Tensor]:
    """Gradients of the parameters in ``_flat_params`` order (outside inference mode)."""
    if spec.feed == "mixed":
        o_in = ws.e
    elif spec.feed == "real":
        o_in = ws.obs
    else:
        o_in = torch.cat([ws.obs[:1], ws.pred[:-1]])

    def bias(d: Tensor) -> Tensor:
        return d.sum((0, 2))

    d0 = ws.dz_pre[0]
    out = [_outer(d0, torch.cat([o_in, _fm(act)], dim=1)), bias(d0)]  # [W1, D + A]
    for d, a in zip(ws.dz_pre[1:], ws.pre[:-1], strict=True):
        out += [_outer(d, a), bias(d)]
    for layer in range(spec.layers):
        x = ws.pre[-1] if layer == 0 else ws.h[1:, spec.layer(layer - 1)]
        dpx, dph = ws.dp[layer][:, spec.x_rows], ws.dp[layer][:, spec.h_rows]
        g_ih = _to_torch(spec, _outer(dpx, x), "x")
        g_hh = _to_torch(spec, _outer(dph, ws.h[:-1, spec.layer(layer)]), "h")
        out += [g_ih, g_hh, _to_torch(spec, bias(dpx), "x"), _to_torch(spec, bias(dph), "h")]
    top = ws.h[1:, spec.layer(spec.layers - 1)]
    out += [_outer(ws.d_o, top).mul_(spec.scale), bias(ws.d_o).mul_(spec.scale)]
    return out


def _outputs(spec: _Spec, ws: _Workspace) -> tuple[Tensor, Tensor, Tensor]:
    """New tensors: pred ``[T, B, D]``, latent ``[T, B, n H]``, last flat state ``[B, S]``."""
    memory = ws.c if spec.kind == "lstm" else ws.h
    last = _join_state(spec, ws.h[-1], ws.c[-1] if spec.kind == "lstm" else None)
    return _from_fm(ws.pred), _from_fm(memory[1:]), last


class _Sequence(torch.autograd.Function):
    """Forward and hand-written backward through time of the unrolled model (module docstring)."""

    @staticmethod
    def forward(ctx, spec: _Spec, pool: WorkspacePool, obs: Tensor, keep: Tensor | None,
                act: Tensor, h0: Tensor, *params: Tensor):
        ctx.set_materialize_grads(False)
        with torch.inference_mode():
            w = _weights(spec, params, obs.shape[-1])
            key, ws = pool.take_for(spec, params, obs, act, _Workspace)
            _forward(spec, w, ws, obs, keep, act, h0)
        ctx.spec, ctx.pool, ctx.key, ctx.ws, ctx.w = spec, pool, key, ws, w
        ctx.save_for_backward(keep, act)
        outputs = _outputs(spec, ws)
        ctx.mark_non_differentiable(outputs[2])
        return outputs

    @staticmethod
    def backward(ctx, g_pred: Tensor | None, g_lat: Tensor | None, _g_last: Tensor | None):
        if ctx.ws is None:
            raise RuntimeError("baseline fused path: a second backward through the same "
                               "forward is not supported; use impl='reference' for that")
        spec, ws, w = ctx.spec, ctx.ws, ctx.w
        keep, act = ctx.saved_tensors
        with torch.inference_mode():
            _backward(spec, w, ws, keep, g_pred, g_lat)
        grads = _param_grads(spec, ws, act)
        hid = spec.hidden
        dh0 = torch.cat([c[0][:hid] for c in ws.carry])  # [n H, B]
        dc0 = torch.cat([c[2][:hid] for c in ws.carry]) if spec.kind == "lstm" else None
        dflat = _join_state(spec, dh0, dc0)
        ctx.pool.give(ctx.key, ws)
        ctx.ws = ctx.w = None
        return None, None, None, None, None, dflat, *grads


def fused_unroll(stack: CellStack, f_pre: TanhMLP, f_post: nn.Linear, scale: float, h0: Tensor,
                 obs: Tensor, act: Tensor, own: Tensor | bool | None,
                 fast_tanh: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """Fast path of the unrolled model, time-major; equivalent to the loop in the module doc.

    Args:
        stack: the GRU, LSTM or Elman :class:`~world_models.rnn.CellStack` whose cells are used.
        f_pre: the wrapper's f_pre.
        f_post: the wrapper's read-out.
        scale: c, the residual scale.
        h0: ``[B, S]`` flat initial state (layout of :class:`~world_models.rnn.CellStack`).
        obs: ``[T, B, D]`` real observations o_0 .. o_{T-1} (only ``obs[0]`` is read when
            ``own is True``).
        act: ``[T, B, A]`` actions a_0 .. a_{T-1}.
        own: ``None``: always feed ``obs``; ``True``: feed the own prediction after step 0;
            bool ``[T, B, 1]``: feed the own prediction where True (never at t = 0).
        fast_tanh: compute the time loop's tanh with
            :func:`~world_models.fused_steps.fast_tanh_` (without gradients only).

    Returns:
        pred ``[T, B, D]`` (o_hat_1 .. o_hat_T), latent ``[T, B, n H]`` (every layer's h; LSTM:
        c) and the last flat state ``[B, S]`` (without gradient).

    Raises:
        ValueError: an unknown kind, or ``fast_tanh`` where gradients are needed.
    """
    if stack.kind not in FUSED_KINDS:
        raise ValueError(f"fused_unroll: kind must be one of {FUSED_KINDS}, got {stack.kind!r}")
    feed, keep, obs = feed_mode(own, obs)
    spec = _Spec(stack.kind, feed, float(scale), stack.hidden_size, stack.num_layers,
                 len(f_pre.linears))
    params = _flat_params(f_pre, stack, f_post)
    if torch.is_grad_enabled() and (h0.requires_grad or any(p.requires_grad for p in params)):
        if fast_tanh:
            raise ValueError("fused_unroll: fast_tanh is for rollouts without gradients")
        return _Sequence.apply(spec, stack._pool, obs, keep, act, h0, *params)
    with torch.inference_mode():
        w = _weights(spec, params, obs.shape[-1])
        key, ws = stack._pool.take_for(spec, params, obs, act, _Workspace)
        _forward(spec, w, ws, obs, keep, act, h0, fast_tanh)
    outputs = _outputs(spec, ws)  # copies: the workspace goes back to the pool
    stack._pool.give(key, ws)
    return outputs
