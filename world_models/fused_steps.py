"""The time loops of the fast paths, in Python and compiled.

GateL0RD's (:mod:`world_models.gatel0rd`) are :func:`forward_steps` and :func:`backward_steps`,
the baselines' (GRU, LSTM, Elman stacks, :mod:`world_models.fused_rnn`) :func:`rnn_forward_steps`
and :func:`rnn_backward_steps`. Training cannot batch over time, so a fast path's cost is ~25-30
small ATen operations per time step (forward and backward), and in Python each costs about as
much again in the interpreter as in ATen. The functions here are the loops as Python; the file
``fused_steps.cpp`` beside this one is the same operations in the same order in C++, built with
``torch.utils.cpp_extension`` on first use (about 30 s, once per machine; cached under
``~/.cache/gatelord``). Both give bit-identical results (tests/world_models/test_fused_steps.py).

The environment variable ``GATELORD_STEPS`` picks the loops: ``auto`` (default: compiled where a
C++ compiler is available, else Python with a warning), ``native`` (compiled or an error) or
``python``.

Arguments: the buffers are the per-step views of :class:`~world_models.gatel0rd._Workspace`
(``x_v[t]`` is step t of buffer ``x``; ``*_v`` lists of lists are per layer, then per step); the
weights are those of :class:`~world_models.gatel0rd._Weights` (``*_t``: transposed views, ``2``:
stacked twice for dL/dh carried as ``[dh; dh]``), and likewise for the baselines'
:class:`~world_models.fused_rnn._Workspace` and ``_Weights`` (``cell_v`` / ``grad_v``: per layer,
per slot below, per step; ``*_t`` stacked as often as dL/dh is carried). ``keep`` ``[T, 1, B]``
is 1 where the own prediction is fed back (``feed == MIXED``; any tensor otherwise).

The forward loops take ``fast_tanh`` last: True computes every tanh of the loop with
:func:`fast_tanh_` instead of ``torch.tanh`` (planning rollouts, without gradients; training and
``observe`` pass False). The sigmoids stay torch's.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import torch
from torch import Tensor

REAL, MIXED, OWN = 0, 1, 2  # feed: real inputs only, scheduled sampling, own after step 0
RETANH, SIGMOID, HEAVISIDE = 0, 1, 2  # gate; both as the enums of fused_steps.cpp
BACKENDS = ("auto", "native", "python")
_SOURCE = Path(__file__).with_name("fused_steps.cpp")

# fast_tanh_: the float32 constants, written exactly (as in fused_steps.cpp)
_TANH_CLAMP = float.fromhex("0x1.f9f09ep+2")  # 7.9053111
_TANH_SMALL = float.fromhex("0x1.a36e2ep-12")  # 0.0004
_TANH_P = tuple(float.fromhex(c) for c in (  # x^13 .. x^1
    "-0x1.3e4b8p-52", "0x1.c266fcp-43", "-0x1.7a6ffep-34", "0x1.b80082p-25", "0x1.f28694p-17",
    "0x1.4e1bdap-11", "0x1.40b3b8p-8"))
_TANH_Q = tuple(float.fromhex(c) for c in (  # x^6 .. x^0
    "0x1.41a7bp-20", "0x1.f12bacp-14", "0x1.29540ap-9", "0x1.40b3bap-8"))


def fast_tanh_(x: Tensor) -> Tensor:
    """The tanh of ``x`` in place, by a rational approximation (float32 on the CPU, else torch's).

    The approximation of Eigen's ``generic_fast_tanh_float``: x clamped to +-7.9053, then
    x p(x^2) / q(x^2) (p of degree 6, q of degree 3), and x itself where ``|x| < 0.0004``.
    Over every finite float32 the largest error against tanh is 4.1e-7 (torch's tanh:
    about 3e-8), the result lies in [-1, 1], is odd, and has the sign of x: it is > 0
    exactly where x > 0 (so ``max(0, fast_tanh(s))``, the ReTanh gate, opens exactly where
    the exact gate would for the same s).

    These are the float32 operations of the compiled ``fast_tanh_`` (``fused_steps.cpp``) in
    the same order, so both give the same numbers bit for bit; the compiled one is one
    vectorised pass over the memory (no dispatch), this one about 20 torch operations (slower
    than ``torch.tanh``: only the compiled loops are fast with ``fast_tanh``).
    """
    if x.dtype != torch.float32 or x.device.type != "cpu":
        return x.tanh_()
    c = x.clamp(-_TANH_CLAMP, _TANH_CLAMP)
    x2 = c * c
    p = x2.mul(_TANH_P[0]).add_(_TANH_P[1])
    for coef in _TANH_P[2:]:
        p.mul_(x2).add_(coef)
    q = x2.mul(_TANH_Q[0]).add_(_TANH_Q[1])
    for coef in _TANH_Q[2:]:
        q.mul_(x2).add_(coef)
    r = p.mul_(c).div_(q)
    return x.copy_(torch.where(x.abs() < _TANH_SMALL, x, r))


def _tanh_(x: Tensor, fast: bool) -> Tensor:
    """``x.tanh_()``, or :func:`fast_tanh_` with ``fast``."""
    return fast_tanh_(x) if fast else x.tanh_()


def pre_forward(t: int, mixed: bool, keep: Tensor, obs0: Tensor, w1o: Tensor,
                pre_w: list[Tensor], e_v, pre_v, pred_v,
                fast_tanh: bool = False) -> tuple[Tensor, Tensor]:
    """The fed input e_t (real at t = 0, else own or mixed) and f_pre's output on it."""
    if t == 0:
        e = e_v[0] if mixed else obs0
    else:  # e_t holds (1 - keep_t) o_t + c b already
        e = e_v[t].addcmul_(keep[t], pred_v[t - 1]) if mixed else pred_v[t - 1]
    x = _tanh_(pre_v[0][t].addmm_(w1o, e), fast_tanh)
    for layer, w_l in enumerate(pre_w):
        x = _tanh_(pre_v[layer + 1][t].addmm_(w_l, x), fast_tanh)
    return e, x


def pre_backward(t: int, mixed: bool, keep: Tensor, wx_t: Tensor, din: Tensor,
                 pre_t: list[Tensor], w1o_t: Tensor, dzpre_v, dpre_v, do_v,
                 d_oin: Tensor) -> None:
    """Backward through f_pre of step t from dL/d(its output) = ``wx_t @ din``."""
    mm = torch.mm
    dx = mm(wx_t, din, out=dzpre_v[-1][t]).mul_(dpre_v[-1][t])
    for layer in range(len(pre_t) - 1, -1, -1):
        dx = mm(pre_t[layer], dx, out=dzpre_v[layer][t]).mul_(dpre_v[layer][t])
    if t > 0:  # dL/de_t (through f_pre and the residual) flows to o_hat_t if fed back
        torch.addmm(do_v[t], w1o_t, dx, out=d_oin)
        if mixed:
            do_v[t - 1].addcmul_(keep[t], d_oin)
        else:
            do_v[t - 1].add_(d_oin)


def forward_steps(feed: int, gate: int, output_gate: bool, keep: Tensor, obs0: Tensor,
                  w1o: Tensor, pre_w: list[Tensor], wx: Tensor, gr_w: list[Tensor], wh: Tensor,
                  cw: Tensor, e_v, pre_v, xin_v, gr_v, s_v, r_v, lam_v, h_v, hz_v, po_v, p_v,
                  q_v, y_v, pred_v, fast_tanh: bool = False) -> None:
    """The forward loop: f_pre (unless real inputs), cell, f_post (unless real), per step."""
    real, mixed = feed == REAL, feed == MIXED
    addcmul, addmm, lerp = torch.addcmul, torch.addmm, torch.lerp
    h = h_v[0]
    for t in range(len(lam_v)):
        if not real:
            e, x = pre_forward(t, mixed, keep, obs0, w1o, pre_w, e_v, pre_v, pred_v, fast_tanh)
            xin_v[t].addmm_(wx, x)  # input parts of the first g/r layer and of p/o
        z = gr_v[0][t]
        for layer, w_l in enumerate(gr_w):  # deeper g/r layers
            z = gr_v[layer + 1][t].addmm_(w_l, _tanh_(z, fast_tanh))
        if gate == RETANH:  # Lambda = max(0, tanh(s))
            _tanh_(z, fast_tanh)
            lam = torch.clamp_min(s_v[t], 0, out=lam_v[t])
        else:
            _tanh_(r_v[t], fast_tanh)
            if gate == SIGMOID:
                lam = torch.sigmoid(s_v[t], out=lam_v[t])
            else:  # HEAVISIDE
                lam = lam_v[t].copy_(s_v[t] > 0)
        h = lerp(h, r_v[t], lam, out=h_v[t + 1])  # h + Lambda * (r - h)
        hz_v[t].addmm_(wh, h)  # latent parts of p/o at t and of the first g/r layer at t + 1
        if not real:
            po = _tanh_(po_v[t], fast_tanh)
            y = addcmul(p_v[t], p_v[t], q_v[t], out=y_v[t]) if output_gate else po
            if mixed:  # o_hat_{t+1} - c b: e_{t+1} holds the bias already
                addmm(e, cw, y, out=pred_v[t])
            else:
                pred_v[t].add_(e).addmm_(cw, y)


def backward_steps(feed: int, keep: Tensor, cw2_t: Tensor, wh2_t: Tensor, gr_t: list[Tensor],
                   wx_t: Tensor, pre_t: list[Tensor], w1o_t: Tensor, dh: Tensor, d_oin: Tensor,
                   do_v, dzpo_v, dpo_v, dhz_v, ggr_v, kgr_v, dgr_v, dmid_v, glat_v, keep_old_v,
                   dxin_v, dzpre_v, dpre_v) -> None:
    """The backward loop, t = T - 1 .. 0: gradients of the pre-activations, dL/dh in ``dh``."""
    real, mixed = feed == REAL, feed == MIXED
    addcmul, mm = torch.addcmul, torch.mm
    for t in range(len(do_v) - 1, -1, -1):
        if not real:  # do_v[t] is complete: dL/do_hat_{t+1}
            mm(cw2_t, do_v[t], out=dzpo_v[t]).mul_(dpo_v[t])
        dh.addmm_(wh2_t, dhz_v[t])  # now dL/dh_t: via p/o at t and the g/r layer at t + 1
        dz = addcmul(ggr_v[t], dh, kgr_v[t], out=dgr_v[-1][t])  # [ds; dr] of the last layer
        for layer in range(len(gr_t) - 1, -1, -1):
            dz = mm(gr_t[layer], dz, out=dgr_v[layer][t]).mul_(dmid_v[layer][t])
        if t > 0:
            addcmul(glat_v[t - 1], dh, keep_old_v[t], out=dh)
        else:
            dh.mul_(keep_old_v[0])
        if not real:
            pre_backward(t, mixed, keep, wx_t, dxin_v[t], pre_t, w1o_t, dzpre_v, dpre_v, do_v,
                         d_oin)


# The baselines' loops (:mod:`world_models.fused_rnn`): cell kinds, and the slots of the
# per-layer views ``cell_v[layer][slot][t]`` (forward) and ``grad_v[layer][slot][t]`` (backward).
GRU, LSTM, ELMAN = 0, 1, 2  # as the enums of fused_steps.cpp
PX, PH, HID = 0, 1, 2  # every kind: x rows and h rows of the pre-activations a_t; h_0 .. h_T
RZ, NEW, R, Z, HN = 3, 4, 5, 6, 7  # GRU: [r; z], n (in the row of a_in), r, z, a_hn
SIG, CAND, GATE_O, GATE_I, GATE_F, C, TC = 3, 4, 5, 6, 7, 8, 9  # LSTM: [o; i; f], g, o, i, f,
# c_0 .. c_T, tanh(c_t)
DP, DPX, DPH, K, GH = 0, 1, 2, 3, 4  # every kind: dL/da_t, its x and h rows, dL/da per dL/dh
Z4, KC, F3, GC = 5, 5, 6, 7  # GRU: [z; z; z; z]; LSTM: o (1 - tanh(c)^2), [f; f; f], dL/dc in


def rnn_forward_steps(kind: int, feed: int, keep: Tensor, obs0: Tensor, w1o: Tensor,
                      pre_w: list[Tensor], wx: list[Tensor], wh: list[Tensor], cw: Tensor, e_v,
                      pre_v, cell_v, pred_v, fast_tanh: bool = False) -> None:
    """The baselines' forward loop: f_pre (unless real inputs), the stacked cells, f_post.

    With real inputs the caller runs one layer per call (its x part pre-computed), else all.
    """
    real, mixed = feed == REAL, feed == MIXED
    addmm, lerp, mul = torch.addmm, torch.lerp, torch.mul
    x = e = obs0
    for t in range(len(cell_v[0][PX])):
        if not real:
            e, x = pre_forward(t, mixed, keep, obs0, w1o, pre_w, e_v, pre_v, pred_v, fast_tanh)
        for layer, v in enumerate(cell_v):
            if layer > 0 or not real:
                v[PX][t].addmm_(wx[layer], x)  # the input part of a_t
            v[PH][t].addmm_(wh[layer], v[HID][t])  # the recurrent part
            if kind == GRU:  # h' = n + z (h - n), n = tanh(a_in + r a_hn)
                v[RZ][t].sigmoid_()
                n = _tanh_(v[NEW][t].addcmul_(v[R][t], v[HN][t]), fast_tanh)
                x = lerp(n, v[HID][t], v[Z][t], out=v[HID][t + 1])
            elif kind == LSTM:  # c' = i g + f c, h' = o tanh(c')
                v[SIG][t].sigmoid_()
                g = _tanh_(v[CAND][t], fast_tanh)
                c = mul(v[GATE_I][t], g, out=v[C][t + 1]).addcmul_(v[GATE_F][t], v[C][t])
                tc = (fast_tanh_(v[TC][t].copy_(c)) if fast_tanh
                      else torch.tanh(c, out=v[TC][t]))
                x = mul(v[GATE_O][t], tc, out=v[HID][t + 1])
            else:  # ELMAN: h' = tanh(a), a_t is stored where h_{t+1} goes
                x = _tanh_(v[PH][t], fast_tanh)
        if not real:
            if mixed:  # o_hat_{t+1} - c b: e_{t+1} holds the bias already
                addmm(e, cw, x, out=pred_v[t])
            else:
                pred_v[t].add_(e).addmm_(cw, x)


def rnn_backward_steps(kind: int, feed: int, keep: Tensor, cw_t: Tensor, wh_t: list[Tensor],
                       wx_t: list[Tensor], pre_t: list[Tensor], w1o_t: Tensor, carry, d_oin: Tensor,
                       do_v, dzpre_v, dpre_v, grad_v) -> None:
    """The baselines' backward loop, t = T - 1 .. 0, top layer first.

    ``carry[layer]`` holds dL/dh_{t+1} stacked as the rows of dL/da need it (GRU, LSTM: four
    times; Elman: once), for the LSTM also ``[dh; dc; dc; dc]``'s lower part (a view) and
    dL/dc_{t+1} three times; on return, the gradients of h_0 (and c_0).
    """
    real, mixed = feed == REAL, feed == MIXED
    addcmul, addmm, mm, mul = torch.addcmul, torch.addmm, torch.mm, torch.mul
    for t in range(len(do_v) - 1, -1, -1):
        if not real:  # do_v[t] is complete: dL/do_hat_{t+1} reaches the top layer's h_{t+1}
            carry[-1][0].addmm_(cw_t, do_v[t])
        for layer in range(len(grad_v) - 1, -1, -1):
            v, d = grad_v[layer], carry[layer][0]
            if kind == GRU:  # d = [dh; dh; dh; dh]
                mul(d, v[K][t], out=v[DP][t])
                if t > 0:
                    addcmul(v[GH][t - 1], d, v[Z4][t], out=d)
                else:
                    d.mul_(v[Z4][0])
                d.addmm_(wh_t[layer], v[DPH][t])
            elif kind == LSTM:  # d = [dh; dh; dh; dh] -> [dh; dc; dc; dc] -> dL/dh_t
                low, dc = carry[layer][1], carry[layer][2]
                addcmul(dc, low, v[KC][t], out=low)
                mul(d, v[K][t], out=v[DP][t])
                if t > 0:
                    addcmul(v[GC][t - 1], low, v[F3][t], out=dc)
                    addmm(v[GH][t - 1], wh_t[layer], v[DP][t], out=d)
                else:
                    mul(low, v[F3][0], out=dc)
                    mm(wh_t[layer], v[DP][t], out=d)
            else:  # ELMAN
                mul(d, v[K][t], out=v[DP][t])
                if t > 0:
                    addmm(v[GH][t - 1], wh_t[layer], v[DP][t], out=d)
                else:
                    mm(wh_t[layer], v[DP][t], out=d)
            if layer > 0:  # the layer below's h_{t+1} is this layer's input
                carry[layer - 1][0].addmm_(wx_t[layer], v[DPX][t])
            elif not real:
                pre_backward(t, mixed, keep, wx_t[0], v[DPX][t], pre_t, w1o_t, dzpre_v, dpre_v,
                             do_v, d_oin)



# K members at once (:mod:`world_models.fused_ensemble`): a rollout's loops with the own
# predictions fed back after step 0 ("own"), on per-step views ``[K, W, N]`` (member k's
# columns of a ``[W, K N]`` buffer) and weights stacked ``[K, out, in]``; every product is one
# ``baddbmm_`` over the members where the single-model loop has an ``addmm_``, the elementwise
# operations are the same (on all members' columns at once).
def members_forward_steps(gate: int, output_gate: bool, obs0: Tensor, w1o: Tensor,
                          pre_w: list[Tensor], wx: Tensor, gr_w: list[Tensor], wh: Tensor,
                          cw: Tensor, pre_v, xin_v, gr_v, s_v, r_v, lam_v, h_v, hz_v, po_v, p_v,
                          q_v, y_v, pred_v, fast_tanh: bool = False) -> None:
    """GateL0RD's forward loop (:func:`forward_steps` with ``feed == OWN``) for K members."""
    addcmul, lerp = torch.addcmul, torch.lerp
    h, e = h_v[0], obs0
    for t in range(len(lam_v)):
        if t > 0:
            e = pred_v[t - 1]
        x = _tanh_(pre_v[0][t].baddbmm_(w1o, e), fast_tanh)
        for layer, w_l in enumerate(pre_w):
            x = _tanh_(pre_v[layer + 1][t].baddbmm_(w_l, x), fast_tanh)
        xin_v[t].baddbmm_(wx, x)
        z = gr_v[0][t]
        for layer, w_l in enumerate(gr_w):
            z = gr_v[layer + 1][t].baddbmm_(w_l, _tanh_(z, fast_tanh))
        if gate == RETANH:
            _tanh_(z, fast_tanh)
            lam = torch.clamp_min(s_v[t], 0, out=lam_v[t])
        else:
            _tanh_(r_v[t], fast_tanh)
            if gate == SIGMOID:
                lam = torch.sigmoid(s_v[t], out=lam_v[t])
            else:  # HEAVISIDE
                lam = lam_v[t].copy_(s_v[t] > 0)
        h = lerp(h, r_v[t], lam, out=h_v[t + 1])
        hz_v[t].baddbmm_(wh, h)
        po = _tanh_(po_v[t], fast_tanh)
        y = addcmul(p_v[t], p_v[t], q_v[t], out=y_v[t]) if output_gate else po
        pred_v[t].add_(e).baddbmm_(cw, y)


def members_rnn_forward_steps(kind: int, obs0: Tensor, w1o: Tensor, pre_w: list[Tensor],
                              wx: list[Tensor], wh: list[Tensor], cw: Tensor, pre_v, cell_v,
                              pred_v, fast_tanh: bool = False) -> None:
    """The baselines' forward loop (:func:`rnn_forward_steps`, ``feed == OWN``), K members."""
    lerp, mul = torch.lerp, torch.mul
    e = obs0
    for t in range(len(cell_v[0][PX])):
        if t > 0:
            e = pred_v[t - 1]
        x = _tanh_(pre_v[0][t].baddbmm_(w1o, e), fast_tanh)
        for layer, w_l in enumerate(pre_w):
            x = _tanh_(pre_v[layer + 1][t].baddbmm_(w_l, x), fast_tanh)
        for layer, v in enumerate(cell_v):
            v[PX][t].baddbmm_(wx[layer], x)
            v[PH][t].baddbmm_(wh[layer], v[HID][t])
            if kind == GRU:
                v[RZ][t].sigmoid_()
                n = _tanh_(v[NEW][t].addcmul_(v[R][t], v[HN][t]), fast_tanh)
                x = lerp(n, v[HID][t], v[Z][t], out=v[HID][t + 1])
            elif kind == LSTM:
                v[SIG][t].sigmoid_()
                g = _tanh_(v[CAND][t], fast_tanh)
                c = mul(v[GATE_I][t], g, out=v[C][t + 1]).addcmul_(v[GATE_F][t], v[C][t])
                tc = (fast_tanh_(v[TC][t].copy_(c)) if fast_tanh
                      else torch.tanh(c, out=v[TC][t]))
                x = mul(v[GATE_O][t], tc, out=v[HID][t + 1])
            else:  # ELMAN
                x = _tanh_(v[PH][t], fast_tanh)
        pred_v[t].add_(e).baddbmm_(cw, x)


_native: ModuleType | None = None
_native_error: Exception | None = None
_chosen: str | None = None  # set by use()


@contextlib.contextmanager
def use(choice: str) -> Iterator[None]:
    """Runs the block with the loops ``choice`` (one of ``BACKENDS``), whatever the environment."""
    global _chosen
    if choice not in BACKENDS:
        raise ValueError(f"loops {choice!r}: expected one of {', '.join(BACKENDS)}")
    before, _chosen = _chosen, choice
    try:
        yield
    finally:
        _chosen = before


def backend() -> str:
    """The loops in use: ``GATELORD_STEPS`` (``auto`` resolved to ``native`` or ``python``)."""
    choice = _chosen or os.environ.get("GATELORD_STEPS", "auto")
    if choice not in BACKENDS:
        raise ValueError(f"GATELORD_STEPS={choice!r}: expected one of {', '.join(BACKENDS)}")
    if choice == "python":
        return "python"
    module = _load_native()
    if module is None:
        if choice == "native":
            raise RuntimeError(f"GATELORD_STEPS=native: the compiled loops did not build "
                               f"({_native_error})") from _native_error
        return "python"
    return "native"


def loops() -> ModuleType:
    """The module with ``forward_steps`` and ``backward_steps`` of :func:`backend`."""
    return _native if backend() == "native" else sys.modules[__name__]


def _load_native() -> ModuleType | None:
    """The compiled loops, built on the first call of a process if not cached; None if no build."""
    global _native, _native_error
    if _native is not None or _native_error is not None:
        return _native
    from torch.utils import cpp_extension

    source = _SOURCE.read_bytes()
    tag = hashlib.sha256(source + torch.__version__.encode()).hexdigest()[:12]
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    build = cache / "gatelord" / f"fused_steps-{tag}"
    try:
        if shutil.which("ninja") is None:  # the pip package's binary, outside an active venv
            import ninja

            os.environ["PATH"] = os.pathsep.join([ninja.BIN_DIR, os.environ.get("PATH", "")])
        build.mkdir(parents=True, exist_ok=True)
        if not any(build.glob("*.so")):
            print("gatelord: compiling the fast path's time loops (once, about 30 s)",
                  file=sys.stderr, flush=True)
        _native = cpp_extension.load(f"gatelord_fused_steps_{tag}", [str(_SOURCE)],
                                     extra_cflags=["-O2", "-ffp-contract=off"],
                                     build_directory=str(build))
    except Exception as error:  # no compiler, no ninja, read-only home, ...: Python loops
        _native_error = error
        warnings.warn(f"gatelord: the compiled time loops did not build, using the Python "
                      f"loops (training steps 1.1-1.5x slower): {error}", stacklevel=2)
    return _native
