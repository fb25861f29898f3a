"""GateL0RD as a recurrent core, and its fast path over whole sequences (``impl="fused"``).

Symbols: T = time steps, B = batch, D = obs_dim, I = input size of the cell (output of f_pre),
H = latent size, O = output size of the cell (= H here), W1 = width of the first f_pre layer,
c = ``residual_scale``.

The fast path unrolls f_pre -> :class:`~world_models.cell.GateL0RDCell` -> f_post with scheduled
sampling, on the same parameters as the reference path. It is equivalent to the reference loop
in :meth:`world_models.model.WorldModel.forward` with ``impl="reference"``::

    for t in range(T):
        o_in = o_hat if own[t] else obs[t]                  # scheduled sampling
        x = f_pre(cat([o_in, act[t]]))
        y, h, gate[t] = cell(x, h, noise=noise[t])
        o_hat = o_in + c * f_post(y)

and tests/world_models/test_cell.py checks outputs and all gradients against it in float64.
What makes it fast:

- g and r (and p and o) run as one matrix product each: the cell stores them stacked
  (``gr_weights[l]`` is ``[2, H, in]``, viewed as ``[2H, in]``); deeper g/r layers use the
  block-diagonal of the two weights, built once per sequence.
- The action part of f_pre's first layer, the gate noise and the biases are added for all T steps
  in one operation before the loop; with real inputs only (teacher forcing, ``observe``) all of
  f_pre and the input parts of g/r/p/o are hoisted out of the loop too.
- Training uses a hand-written backward through time (:class:`_Sequence`): the forward loop
  stores activations, the local derivatives of every activation are computed for all steps at
  once, the backward loop does only the recurrent products (about 16 small ops per step), and
  every weight gradient is one matrix product over all T * B rows after the loop.
- The loops run under ``torch.inference_mode`` (lower per-op cost); nothing is drawn per step,
  and eval mode allocates no noise at all.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from world_models.cell import GateL0RDCell
from world_models.heads import TanhMLP
from world_models.rnn import CoreStep, RecurrentCore

FEEDS = ("real", "mixed", "own")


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

    def step(self, x: Tensor, state: tuple[Tensor, ...], t: int,
             noise: Tensor | None = None) -> CoreStep:
        """One reference cell step (see :class:`~world_models.cell.GateL0RDCell`)."""
        y, h, gate = self.cell(x, state[0], noise=noise)
        return CoreStep(y, (h,), h, gate)


class _Spec(NamedTuple):
    feed: str  # "real": o_in = obs; "mixed": o_in = obs + keep * o_hat; "own": o_in = o_hat
    gate: str
    output_gate: bool
    scale: float  # c
    hidden: int  # H
    n_pre: int
    n_gr: int

    @property
    def post_scale(self) -> float:
        """Scale of f_post on the stored y: with output gate we store 2 y (see _forward)."""
        return self.scale / 2 if self.output_gate else self.scale


class _Params(NamedTuple):
    """Inputs of the fused loop; ``flat()`` is the argument order of :class:`_Sequence`."""

    obs: Tensor  # [T, B, D] real obs ("mixed": obs * (1 - keep); "own": [1, B, D]); no grad
    keep: Tensor | None  # [T, B, 1] 1.0 where the own prediction is fed ("mixed")
    a1: Tensor  # [T, B, W1] action part of f_pre's first layer, bias included
    h0: Tensor  # [B, H]
    noise: Tensor | None  # [T, B, H] gate noise epsilon (already scaled); no gradient
    w1o: Tensor  # [W1, D] observation part of f_pre's first weight
    pre: list[tuple[Tensor, Tensor]]  # f_pre layers 2..: (weight, bias)
    w0x: Tensor  # [2H, I] g/r layer 0, input part
    w0h: Tensor  # [2H, H] g/r layer 0, latent part
    b0: Tensor  # [2H]
    gr: list[tuple[Tensor, Tensor]]  # deeper g/r layers: block-diagonal [2H, 2H], bias [2H]
    wpo: tuple[Tensor, Tensor, Tensor]  # [p; o / 2]: input part [nO, I], latent part [nO, H], bias
    post: tuple[Tensor, Tensor]  # f_post weight [D, O], bias [D]

    def flat(self) -> list[Tensor | None]:
        out = [self.obs, self.keep, self.a1, self.h0, self.noise, self.w1o]
        for pair in self.pre:
            out += pair
        out += [self.w0x, self.w0h, self.b0]
        for pair in self.gr:
            out += pair
        return out + [*self.wpo, *self.post]

    @classmethod
    def unflat(cls, flat: Sequence[Tensor | None], n_pre: int, n_gr: int) -> _Params:
        it = iter(flat)
        head = [next(it) for _ in range(6)]
        pre = [(next(it), next(it)) for _ in range(n_pre - 1)]
        w0 = [next(it) for _ in range(3)]
        gr = [(next(it), next(it)) for _ in range(n_gr - 1)]
        wpo = (next(it), next(it), next(it))
        return cls(*head, pre, *w0, gr, wpo, (next(it), next(it)))


def _grad_names(n_pre: int, n_gr: int) -> list[str]:
    """Names of the gradients :func:`_weight_grads` returns, in ``_Params.flat()`` order."""
    names = ["obs", "keep", "a1", "h0", "noise", "w1o"]
    names += [f"pre{i}{k}" for i in range(n_pre - 1) for k in "wb"]
    names += ["w0x", "w0h", "b0"] + [f"gr{i}{k}" for i in range(n_gr - 1) for k in "wb"]
    return names + ["wpox", "wpoh", "bpo", "wpost", "bpost"]


class _Acts(NamedTuple):
    """Activations of the unrolled model, ``[T, B, *]`` each."""

    pred: Tensor  # o_hat_{t+1}                                 [T, B, D]
    h: Tensor  # h_t                                              [T, B, H]
    lam: Tensor  # Lambda_t                                       [T, B, H]
    o_in: Tensor | None  # fed observations (None for "own")     [T, B, D]
    pre: list[Tensor]  # f_pre activations                       [T, B, W_l]
    mid: list[Tensor]  # hidden g/r activations                  [T, B, 2H]
    z: Tensor  # last g/r layer: [tanh(s) (retanh) or s, r]       [T, B, 2H]
    po: Tensor  # [p, tanh(z_o / 2)] (o = (1 + tanh(z_o/2)) / 2)  [T, B, nO]
    y: Tensor  # 2 * y = p * (1 + tanh(z_o / 2)); p w/o out gate  [T, B, O]


def _filled(bias: Tensor, steps: int, batch: int) -> Tensor:
    """``bias`` ``[W]`` copied into a new ``[T, B, W]`` buffer."""
    return bias.expand(steps, batch, -1).clone(memory_format=torch.contiguous_format)


def _forward(spec: _Spec, p: _Params) -> _Acts:
    """Runs the unrolled model (module docstring) and returns its activations.

    Every buffer is pre-filled with what does not depend on the recurrence (biases, noise, the
    action part of f_pre); the loop then only adds matrix products in place. ``o`` is computed
    as (1 + tanh(z_o / 2)) / 2 = sigmoid(z_o), so one tanh covers p and o (``wpo`` holds o / 2).
    """
    steps, batch = p.a1.shape[:2]
    hid, real, mixed = spec.hidden, spec.feed == "real", spec.feed == "mixed"
    wpox, wpoh, bpo = p.wpo
    n_o = p.post[0].shape[1]

    def ct(w: Tensor) -> Tensor:  # contiguous [in, out]: the fastest layout for small products
        return w.t().contiguous()

    w1o_t, w0x_t, w0h_t, wpox_t, wpoh_t = (ct(w) for w in (p.w1o, p.w0x, p.w0h, wpox, wpoh))
    pre_t, gr_t = [ct(w) for w, _ in p.pre], [ct(w) for w, _ in p.gr]
    cw_t = ct(spec.post_scale * p.post[0])  # [O, D]
    last_b = p.gr[-1][1] if p.gr else p.b0
    z = _filled(last_b, steps, batch) if p.noise is None else F.pad(p.noise, (0, hid)) + last_b
    mid = [_filled(b, steps, batch) for b in [p.b0] + [b for _, b in p.gr[:-1]]] if p.gr else []
    po = _filled(bpo, steps, batch)
    pred = _filled(spec.scale * p.post[1], steps, batch)
    h_all, lam_all = p.h0.new_empty(steps, batch, hid), p.h0.new_empty(steps, batch, hid)
    y = p.h0.new_empty(steps, batch, n_o) if spec.output_gate else po
    o_in = p.obs.clone() if mixed else (p.obs if real else None)
    if real:  # f_pre and the input parts of g/r and p/o for all steps at once
        a = torch.addmm(p.a1.flatten(0, 1), p.obs.flatten(0, 1), w1o_t).tanh_()
        pre_rows = [a]
        for w_t, (_, b) in zip(pre_t, p.pre, strict=True):
            pre_rows.append(torch.addmm(b, pre_rows[-1], w_t).tanh_())
        pre = [a.view(steps, batch, -1) for a in pre_rows]
        (mid[0] if p.gr else z).flatten(0, 1).addmm_(pre_rows[-1], w0x_t)
        po.flatten(0, 1).addmm_(pre_rows[-1], wpox_t)
    else:
        pre = [p.a1.clone()] + [_filled(b, steps, batch) for _, b in p.pre]
    # per-step views, made once
    pred_v, h_v, lam_v, y_v, po_v = (x.unbind(0) for x in (pred, h_all, lam_all, y, po))
    s_v, r_v = z[..., :hid].unbind(0), z[..., hid:].unbind(0)
    p_v, q_v = po[..., :n_o].unbind(0), po[..., n_o:].unbind(0)
    pre_v = [x.unbind(0) for x in pre]
    gr_out_v = [x.unbind(0) for x in [*mid, z]]  # output buffer of each g/r layer
    if mixed:
        e_v, keep_v = o_in.unbind(0), p.keep.unbind(0)
    addcmul, lerp = torch.addcmul, torch.lerp
    h = p.h0
    for t in range(steps):
        if real:
            zt = gr_out_v[0][t].addmm_(h, w0h_t)
        else:
            if t == 0:
                e = p.obs[0]
            else:
                e = e_v[t].addcmul_(keep_v[t], pred_v[t - 1]) if mixed else pred_v[t - 1]
            x = pre_v[0][t].addmm_(e, w1o_t).tanh_()
            for layer, w_t in enumerate(pre_t):
                x = pre_v[layer + 1][t].addmm_(x, w_t).tanh_()
            zt = gr_out_v[0][t].addmm_(x, w0x_t).addmm_(h, w0h_t)
        for layer, w_t in enumerate(gr_t):  # deeper g/r layers, block-diagonal
            zt = gr_out_v[layer + 1][t].addmm_(zt.tanh_(), w_t)
        if spec.gate == "retanh":
            zt.tanh_()
            lam = torch.clamp(s_v[t], min=0, out=lam_v[t])
        else:
            r_v[t].tanh_()
            if spec.gate == "sigmoid":
                lam = torch.sigmoid(s_v[t], out=lam_v[t])
            else:
                lam = lam_v[t].copy_(s_v[t] > 0)
        h = lerp(h, r_v[t], lam, out=h_v[t])  # h + Lambda * (r - h)
        if not real:
            pot = po_v[t].addmm_(x, wpox_t).addmm_(h, wpoh_t).tanh_()
            yt = addcmul(p_v[t], p_v[t], q_v[t], out=y_v[t]) if spec.output_gate else pot
            pred_v[t].add_(e).addmm_(yt, cw_t)
    if real:  # nothing after h feeds back: the outputs for all steps at once
        po.flatten(0, 1).addmm_(h_all.flatten(0, 1), wpoh_t).tanh_()
        if spec.output_gate:
            torch.addcmul(po[..., :n_o], po[..., :n_o], po[..., n_o:], out=y)
        pred.add_(p.obs).flatten(0, 1).addmm_(y.flatten(0, 1), cw_t)
    return _Acts(pred, h_all, lam_all, o_in, pre, mid, z, po, y)


class _Back(NamedTuple):
    """Gradients w.r.t. pre-activations from :func:`_backward`, ``[T, B, *]`` each."""

    d_o: Tensor  # dL/do_hat_{t+1}, total                     [T, B, D]
    dz_po: Tensor  # p/o layer                                [T, B, nO]
    dz_gr: list[Tensor]  # g/r layers, first to last          [T, B, 2H] each
    dz_pre: list[Tensor]  # f_pre layers (empty for "real")   [T, B, W_l]
    d_pre: list[Tensor]  # local derivatives 1 - a^2 of f_pre [T, B, W_l]
    h_prev: Tensor  # h_{t-1}                                 [T, B, H]
    dh0: Tensor  # dL/dh_0                                    [B, H]


def _backward(spec: _Spec, p: _Params, acts: _Acts, g_pred: Tensor, g_lat: Tensor,
              g_gates: Tensor) -> _Back:
    """Backward through time; the local derivatives are computed for all steps first.

    dL/dh_t is carried duplicated as ``[B, 2H]`` = [dh, dh], so that one elementwise product
    with ``k_gr`` gives the gradients of both the g and the r pre-activation.
    """
    steps, hid = g_pred.shape[0], spec.hidden
    real, mixed = spec.feed == "real", spec.feed == "mixed"
    wpox, wpoh, _ = p.wpo
    lam, n_o = acts.lam, acts.y.shape[-1]
    ts, r = acts.z[..., :hid], acts.z[..., hid:]
    if spec.gate == "retanh":
        d_gate = (1 - ts.square()).mul_(ts >= 0)
    elif spec.gate == "sigmoid":
        d_gate = lam * (1 - lam)
    else:
        d_gate = torch.ones_like(lam)  # straight-through
    h_prev = torch.cat([p.h0[None], acts.h[:-1]])
    k_gr = torch.cat([(r - h_prev).mul_(d_gate), (1 - r.square()).mul_(lam)], dim=-1)
    g_gr = F.pad(g_gates * d_gate, (0, hid))  # gate_reg and gates gradient; the r half is zero
    keep_old = (1 - lam).repeat(1, 1, 2)
    g_lat2 = g_lat.repeat(1, 1, 2)
    if spec.output_gate:  # y2 = p * (1 + q) with p = tanh(z_p), q = tanh(z_o / 2)
        p_, q_ = acts.po[..., :n_o], acts.po[..., n_o:]
        d_po = torch.cat([(1 + q_) * (1 - p_.square()), p_ * (1 - q_.square())], dim=-1)
    else:
        d_po = 1 - acts.po.square()
    d_mid = [1 - a.square() for a in acts.mid]
    d_pre = [1 - a.square() for a in acts.pre]
    cw2 = (spec.post_scale * p.post[0]).repeat(1, 2 if spec.output_gate else 1)  # [D, nO]
    wpoh2, w0h2 = wpoh.repeat(1, 2), p.w0h.repeat(1, 2)
    gr_w, pre_w = [w for w, _ in p.gr], [w for w, _ in p.pre]
    dz_gr = [torch.empty_like(k_gr) for _ in range(len(gr_w) + 1)]
    if real:
        d_o = g_pred
        dz_po = torch.matmul(g_pred, cw2).mul_(d_po)
        g_po_h = torch.matmul(dz_po, wpoh2).unbind(0)  # [T, B, 2H]
        dz_pre = []
    else:
        d_o = g_pred.clone()
        dz_po = torch.empty_like(d_po)
        dz_pre = [torch.empty_like(a) for a in acts.pre]
    do_v, dzpo_v, dpo_v = d_o.unbind(0), dz_po.unbind(0), d_po.unbind(0)
    kgr_v, ggr_v, keep_old_v, glat_v = (x.unbind(0) for x in (k_gr, g_gr, keep_old, g_lat2))
    dgr_v, dmid_v = [x.unbind(0) for x in dz_gr], [x.unbind(0) for x in d_mid]
    dpre_v, dzpre_v = [x.unbind(0) for x in d_pre], [x.unbind(0) for x in dz_pre]
    own_v = p.keep.unbind(0) if mixed else None
    addcmul, mm = torch.addcmul, torch.mm
    dh, d_oin = g_lat2[-1].clone(), g_pred.new_empty(g_pred.shape[1:])
    for t in range(steps - 1, -1, -1):
        if real:
            dh.add_(g_po_h[t])
        else:
            if t < steps - 1:
                if mixed:
                    do_v[t].addcmul_(own_v[t + 1], d_oin)
                else:
                    do_v[t].add_(d_oin)
            dzp = mm(do_v[t], cw2, out=dzpo_v[t]).mul_(dpo_v[t])
            dh.addmm_(dzp, wpoh2)  # now dL/dh_t
        dz = addcmul(ggr_v[t], dh, kgr_v[t], out=dgr_v[-1][t])  # [ds, dr] of the last layer
        for layer in range(len(gr_w) - 1, -1, -1):
            dz = mm(dz, gr_w[layer], out=dgr_v[layer][t]).mul_(dmid_v[layer][t])
        if t > 0:
            addcmul(glat_v[t - 1], dh, keep_old_v[t], out=dh)
        else:
            dh.mul_(keep_old_v[0])
        dh.addmm_(dz, w0h2)  # now dL/dh_{t-1}
        if not real:
            dx = mm(dzp, wpox, out=dzpre_v[-1][t]).addmm_(dz, p.w0x).mul_(dpre_v[-1][t])
            for layer in range(len(pre_w) - 1, -1, -1):
                dx = mm(dx, pre_w[layer], out=dzpre_v[layer][t]).mul_(dpre_v[layer][t])
            if t > 0:
                mm(dx, p.w1o, out=d_oin).add_(do_v[t])
    return _Back(d_o, dz_po, dz_gr, dz_pre, d_pre, h_prev, dh[:, :hid])


def _weight_grads(spec: _Spec, p: _Params, acts: _Acts, back: _Back) -> dict[str, Tensor]:
    """Every weight gradient as one product over the T * B rows."""
    def rows(x: Tensor) -> Tensor:
        return x.flatten(0, 1)  # [T * B, width]

    d_o, dz_po, dz0 = rows(back.d_o), rows(back.dz_po), rows(back.dz_gr[0])
    x = rows(acts.pre[-1])
    dz_pre = [rows(d) for d in back.dz_pre]
    if spec.feed == "real":  # f_pre backward for all steps at once
        dz_pre = [torch.addmm(dz_po @ p.wpo[0], dz0, p.w0x).mul_(rows(back.d_pre[-1]))]
        for layer in range(len(p.pre) - 1, -1, -1):
            dz_pre.insert(0, (dz_pre[0] @ p.pre[layer][0]).mul_(rows(back.d_pre[layer])))
    o_in = acts.o_in if acts.o_in is not None else torch.cat([p.obs[:1], acts.pred[:-1]])
    grads = {"a1": dz_pre[0].view_as(p.a1), "w1o": dz_pre[0].t() @ rows(o_in),
             "h0": back.dh0.clone()}
    for i in range(len(p.pre)):
        grads[f"pre{i}w"] = dz_pre[i + 1].t() @ rows(acts.pre[i])
        grads[f"pre{i}b"] = dz_pre[i + 1].sum(0)
    grads["w0x"], grads["w0h"], grads["b0"] = dz0.t() @ x, dz0.t() @ rows(back.h_prev), dz0.sum(0)
    for i in range(len(p.gr)):
        d = rows(back.dz_gr[i + 1])
        grads[f"gr{i}w"], grads[f"gr{i}b"] = d.t() @ rows(acts.mid[i]), d.sum(0)
    grads["wpox"], grads["wpoh"], grads["bpo"] = dz_po.t() @ x, dz_po.t() @ rows(acts.h), \
        dz_po.sum(0)
    grads["wpost"] = (d_o.t() @ rows(acts.y)).mul_(spec.post_scale)
    grads["bpost"] = d_o.sum(0).mul_(spec.scale)
    return grads


class _Sequence(torch.autograd.Function):
    """Forward and hand-written backward through time of the unrolled model (module docstring)."""

    @staticmethod
    def forward(ctx, spec: _Spec, *flat: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        p = _Params.unflat(flat, spec.n_pre, spec.n_gr)
        with torch.inference_mode():
            acts = _forward(spec, p)
        # outputs as normal tensors (buffers made in inference mode cannot leave the Function)
        pred, h, lam = acts.pred.clone(), acts.h.clone(), acts.lam.clone()
        ctx.spec, ctx.acts = spec, acts
        ctx.none_at = [i for i, x in enumerate(flat) if x is None]
        ctx.save_for_backward(*[x for x in flat if x is not None])
        return pred, h, lam

    @staticmethod
    def backward(ctx, g_pred: Tensor, g_lat: Tensor, g_gates: Tensor) -> tuple:
        flat: list[Tensor | None] = list(ctx.saved_tensors)
        for i in ctx.none_at:
            flat.insert(i, None)
        spec, acts = ctx.spec, ctx.acts
        if acts is None:
            raise RuntimeError("GateL0RD fused path: a second backward through the same forward "
                               "is not supported; use impl='reference' for that")
        p = _Params.unflat(flat, spec.n_pre, spec.n_gr)
        with torch.inference_mode():
            grads = _weight_grads(spec, p, acts, _backward(spec, p, acts, g_pred, g_lat, g_gates))
        # gradients as normal tensors, so that optimizers and clipping may change them in place
        with torch.no_grad():
            grads = {k: v.clone() for k, v in grads.items()}
        ctx.acts = None  # free the activations now
        return (None, *[grads.get(name) for name in _grad_names(spec.n_pre, spec.n_gr)])


def fused_unroll(core: GateL0RDCore, f_pre: TanhMLP, f_post: torch.nn.Linear, scale: float,
                 h0: Tensor, obs: Tensor, act: Tensor, own: Tensor | bool | None,
                 noise: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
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

    Returns:
        pred ``[T, B, D]`` (o_hat_1 .. o_hat_T), latent ``[T, B, H]``, gates ``[T, B, H]``.
    """
    cell = core.cell
    linears = f_pre.linears
    d = obs.shape[-1]
    w1 = linears[0].weight  # [W1, D + A]
    a1 = F.linear(act, w1[:, d:], linears[0].bias)  # [T, B, W1]
    keep = None
    if own is None:
        feed = "real"
    elif own is True:
        feed = "own"
    else:
        feed, keep = "mixed", own.to(obs.dtype)
        obs = obs * (1 - keep)
    hid = cell.hidden_size
    w0 = cell.gr_weights[0].flatten(0, 1)  # [2H, I + H], a view
    gr = [(torch.block_diag(w[0], w[1]), b.flatten()) for w, b in
          zip(cell.gr_weights[1:], cell.gr_biases[1:], strict=True)]
    # o = sigmoid(z_o) = (1 + tanh(z_o / 2)) / 2: the o rows enter halved
    halve = cell.po_bias.new_tensor([1.0, 0.5][: cell.po_bias.shape[0]])[:, None]  # [nh, 1]
    wpo = (cell.po_weight * halve[..., None]).flatten(0, 1)  # [nO, I + H]
    params = _Params(
        obs, keep, a1, h0, noise, w1[:, :d], [(m.weight, m.bias) for m in linears[1:]],
        w0[:, :-hid], w0[:, -hid:], cell.gr_biases[0].flatten(), gr,
        (wpo[:, :-hid], wpo[:, -hid:], (cell.po_bias * halve).flatten()),
        (f_post.weight, f_post.bias))
    spec = _Spec(feed, cell.gate, cell.output_gate, float(scale), hid, len(linears),
                 cell.gate_layers)
    flat = params.flat()
    if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in flat):
        return _Sequence.apply(spec, *flat)
    with torch.inference_mode():
        acts = _forward(spec, params)
    outputs = acts.pred, acts.h, acts.lam
    if torch.is_inference_mode_enabled():
        return outputs
    return tuple(x.clone() for x in outputs)  # normal tensors for callers outside inference mode
