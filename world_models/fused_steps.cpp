// The time loops of the fast paths (GateL0RD's and the baselines'), compiled: the same ATen
// operations in the same order as forward_steps / backward_steps and rnn_forward_steps /
// rnn_backward_steps in fused_steps.py (the readable version, and the fallback), so both give
// bit-identical results. Only the Python interpreter's cost per operation goes.
// Arguments are documented in fused_steps.py; lists are per-step views made once per workspace.
#include <torch/extension.h>

#include <vector>

using at::Tensor;
using Steps = std::vector<Tensor>;        // one view per time step
using Layers = std::vector<Steps>;        // per layer, per step

namespace {

enum Feed : int64_t { kReal = 0, kMixed = 1, kOwn = 2 };
enum Gate : int64_t { kRetanh = 0, kSigmoid = 1, kHeaviside = 2 };

// The fed input e_t (real, own or mixed) into e, and f_pre's output on it, as pre_forward in
// fused_steps.py.
Tensor pre_forward(int64_t t, bool mixed, const Tensor& keep, const Tensor& obs0,
                   const Tensor& w1o, Steps& pre_w, Steps& e_v, Layers& pre_v, Steps& pred_v,
                   Tensor& e) {
  if (t == 0) {
    e = mixed ? e_v[0] : obs0;
  } else {
    e = mixed ? e_v[t].addcmul_(keep.select(0, t), pred_v[t - 1]) : pred_v[t - 1];
  }
  Tensor x = pre_v[0][t].addmm_(w1o, e).tanh_();
  for (size_t l = 0; l < pre_w.size(); ++l) x = pre_v[l + 1][t].addmm_(pre_w[l], x).tanh_();
  return x;
}

// Backward through f_pre of step t from dL/d(its output) = wx_t din, as pre_backward.
void pre_backward(int64_t t, bool mixed, const Tensor& keep, const Tensor& wx_t,
                  const Tensor& din, Steps& pre_t, const Tensor& w1o_t, Layers& dzpre_v,
                  Layers& dpre_v, Steps& do_v, Tensor& d_oin) {
  Tensor dx = at::mm_out(dzpre_v.back()[t], wx_t, din).mul_(dpre_v.back()[t]);
  for (auto l = static_cast<int64_t>(pre_t.size()) - 1; l >= 0; --l) {
    dx = at::mm_out(dzpre_v[l][t], pre_t[l], dx).mul_(dpre_v[l][t]);
  }
  if (t > 0) {
    at::addmm_out(d_oin, do_v[t], w1o_t, dx);
    if (mixed) {
      do_v[t - 1].addcmul_(keep.select(0, t), d_oin);
    } else {
      do_v[t - 1].add_(d_oin);
    }
  }
}

void forward_steps(int64_t feed, int64_t gate, bool output_gate, const Tensor& keep,
                   const Tensor& obs0, const Tensor& w1o, Steps& pre_w, const Tensor& wx,
                   Steps& gr_w, const Tensor& wh, const Tensor& cw, Steps& e_v,
                   Layers& pre_v, Steps& xin_v, Layers& gr_v, Steps& s_v,
                   Steps& r_v, Steps& lam_v, Steps& h_v, Steps& hz_v,
                   Steps& po_v, Steps& p_v, Steps& q_v, Steps& y_v,
                   Steps& pred_v) {
  const bool real = feed == kReal, mixed = feed == kMixed;
  const auto steps = static_cast<int64_t>(lam_v.size());
  Tensor h = h_v[0], e, x, z, y;
  for (int64_t t = 0; t < steps; ++t) {
    if (!real) {
      x = pre_forward(t, mixed, keep, obs0, w1o, pre_w, e_v, pre_v, pred_v, e);
      xin_v[t].addmm_(wx, x);
    }
    z = gr_v[0][t];
    for (size_t l = 0; l < gr_w.size(); ++l) z = gr_v[l + 1][t].addmm_(gr_w[l], z.tanh_());
    Tensor lam = lam_v[t];
    if (gate == kRetanh) {
      z.tanh_();
      at::clamp_min_out(lam, s_v[t], 0);
    } else {
      r_v[t].tanh_();
      if (gate == kSigmoid) {
        at::sigmoid_out(lam, s_v[t]);
      } else {
        lam.copy_(s_v[t] > 0);
      }
    }
    h = at::lerp_out(h_v[t + 1], h, r_v[t], lam);
    hz_v[t].addmm_(wh, h);
    if (!real) {
      Tensor po = po_v[t].tanh_();
      y = output_gate ? at::addcmul_out(y_v[t], p_v[t], p_v[t], q_v[t]) : po;
      if (mixed) {
        at::addmm_out(pred_v[t], e, cw, y);
      } else {
        pred_v[t].add_(e).addmm_(cw, y);
      }
    }
  }
}

void backward_steps(int64_t feed, const Tensor& keep, const Tensor& cw2_t, const Tensor& wh2_t,
                    Steps& gr_t, const Tensor& wx_t, Steps& pre_t,
                    const Tensor& w1o_t, Tensor dh, Tensor d_oin,
                    Steps& do_v, Steps& dzpo_v, Steps& dpo_v,
                    Steps& dhz_v, Steps& ggr_v, Steps& kgr_v,
                    Layers& dgr_v, Layers& dmid_v, Steps& glat_v,
                    Steps& keep_old_v, Steps& dxin_v, Layers& dzpre_v,
                    Layers& dpre_v) {
  const bool real = feed == kReal, mixed = feed == kMixed;
  const auto steps = static_cast<int64_t>(do_v.size());
  Tensor dz;
  for (int64_t t = steps - 1; t >= 0; --t) {
    if (!real) at::mm_out(dzpo_v[t], cw2_t, do_v[t]).mul_(dpo_v[t]);
    dh.addmm_(wh2_t, dhz_v[t]);
    dz = at::addcmul_out(dgr_v.back()[t], ggr_v[t], dh, kgr_v[t]);
    for (auto l = static_cast<int64_t>(gr_t.size()) - 1; l >= 0; --l) {
      dz = at::mm_out(dgr_v[l][t], gr_t[l], dz).mul_(dmid_v[l][t]);
    }
    if (t > 0) {
      at::addcmul_out(dh, glat_v[t - 1], dh, keep_old_v[t]);
    } else {
      dh.mul_(keep_old_v[0]);
    }
    if (!real) {
      pre_backward(t, mixed, keep, wx_t, dxin_v[t], pre_t, w1o_t, dzpre_v, dpre_v, do_v, d_oin);
    }
  }
}

// ---- the baselines' loops (rnn_forward_steps / rnn_backward_steps in fused_steps.py)
using Cells = std::vector<Layers>;  // per layer, per slot, per step

enum Kind : int64_t { kGru = 0, kLstm = 1, kElman = 2 };
enum Slot : size_t {  // the slots of fused_steps.py, same numbers
  kPx = 0, kPh = 1, kHid = 2,
  kRz = 3, kNew = 4, kR = 5, kZ = 6, kHn = 7,
  kSig = 3, kCand = 4, kGateO = 5, kGateI = 6, kGateF = 7, kC = 8, kTc = 9,
  kDp = 0, kDpx = 1, kDph = 2, kK = 3, kGh = 4,
  kZ4 = 5, kKc = 5, kF3 = 6, kGc = 7,
};

void rnn_forward_steps(int64_t kind, int64_t feed, const Tensor& keep, const Tensor& obs0,
                       const Tensor& w1o, Steps& pre_w, Steps& wx, Steps& wh,
                       const Tensor& cw, Steps& e_v, Layers& pre_v, Cells& cell_v,
                       Steps& pred_v) {
  const bool real = feed == kReal, mixed = feed == kMixed;
  const auto steps = static_cast<int64_t>(cell_v[0][kPx].size());
  Tensor x = obs0, e = obs0;
  for (int64_t t = 0; t < steps; ++t) {
    if (!real) x = pre_forward(t, mixed, keep, obs0, w1o, pre_w, e_v, pre_v, pred_v, e);
    for (size_t layer = 0; layer < cell_v.size(); ++layer) {
      Layers& v = cell_v[layer];
      if (layer > 0 || !real) v[kPx][t].addmm_(wx[layer], x);
      v[kPh][t].addmm_(wh[layer], v[kHid][t]);
      if (kind == kGru) {
        v[kRz][t].sigmoid_();
        Tensor n = v[kNew][t].addcmul_(v[kR][t], v[kHn][t]).tanh_();
        x = at::lerp_out(v[kHid][t + 1], n, v[kHid][t], v[kZ][t]);
      } else if (kind == kLstm) {
        v[kSig][t].sigmoid_();
        Tensor g = v[kCand][t].tanh_();
        Tensor c = at::mul_out(v[kC][t + 1], v[kGateI][t], g).addcmul_(v[kGateF][t], v[kC][t]);
        x = at::mul_out(v[kHid][t + 1], v[kGateO][t], at::tanh_out(v[kTc][t], c));
      } else {
        x = v[kPh][t].tanh_();
      }
    }
    if (!real) {
      if (mixed) {
        at::addmm_out(pred_v[t], e, cw, x);
      } else {
        pred_v[t].add_(e).addmm_(cw, x);
      }
    }
  }
}

void rnn_backward_steps(int64_t kind, int64_t feed, const Tensor& keep, const Tensor& cw_t,
                        Steps& wh_t, Steps& wx_t, Steps& pre_t, const Tensor& w1o_t,
                        Layers& carry, Tensor d_oin, Steps& do_v, Layers& dzpre_v,
                        Layers& dpre_v, Cells& grad_v) {
  const bool real = feed == kReal, mixed = feed == kMixed;
  const auto steps = static_cast<int64_t>(do_v.size());
  const auto layers = static_cast<int64_t>(grad_v.size());
  for (int64_t t = steps - 1; t >= 0; --t) {
    if (!real) carry.back()[0].addmm_(cw_t, do_v[t]);
    for (int64_t layer = layers - 1; layer >= 0; --layer) {
      Layers& v = grad_v[layer];
      Tensor& d = carry[layer][0];
      if (kind == kGru) {
        at::mul_out(v[kDp][t], d, v[kK][t]);
        if (t > 0) {
          at::addcmul_out(d, v[kGh][t - 1], d, v[kZ4][t]);
        } else {
          d.mul_(v[kZ4][0]);
        }
        d.addmm_(wh_t[layer], v[kDph][t]);
      } else if (kind == kLstm) {
        Tensor& low = carry[layer][1];
        Tensor& dc = carry[layer][2];
        at::addcmul_out(low, dc, low, v[kKc][t]);
        at::mul_out(v[kDp][t], d, v[kK][t]);
        if (t > 0) {
          at::addcmul_out(dc, v[kGc][t - 1], low, v[kF3][t]);
          at::addmm_out(d, v[kGh][t - 1], wh_t[layer], v[kDp][t]);
        } else {
          at::mul_out(dc, low, v[kF3][0]);
          at::mm_out(d, wh_t[layer], v[kDp][t]);
        }
      } else {
        at::mul_out(v[kDp][t], d, v[kK][t]);
        if (t > 0) {
          at::addmm_out(d, v[kGh][t - 1], wh_t[layer], v[kDp][t]);
        } else {
          at::mm_out(d, wh_t[layer], v[kDp][t]);
        }
      }
      if (layer > 0) {
        carry[layer - 1][0].addmm_(wx_t[layer], v[kDpx][t]);
      } else if (!real) {
        pre_backward(t, mixed, keep, wx_t[0], v[kDpx][t], pre_t, w1o_t, dzpre_v, dpre_v, do_v,
                     d_oin);
      }
    }
  }
}

// ---- K members at once (members_forward_steps / members_rnn_forward_steps in fused_steps.py):
// views [K, W, N], weights [K, out, in], baddbmm_ where the single-model loops have addmm_.
void members_forward_steps(int64_t gate, bool output_gate, const Tensor& obs0, const Tensor& w1o,
                           Steps& pre_w, const Tensor& wx, Steps& gr_w, const Tensor& wh,
                           const Tensor& cw, Layers& pre_v, Steps& xin_v, Layers& gr_v,
                           Steps& s_v, Steps& r_v, Steps& lam_v, Steps& h_v, Steps& hz_v,
                           Steps& po_v, Steps& p_v, Steps& q_v, Steps& y_v, Steps& pred_v) {
  const auto steps = static_cast<int64_t>(lam_v.size());
  Tensor h = h_v[0], e = obs0, x, z, y;
  for (int64_t t = 0; t < steps; ++t) {
    if (t > 0) e = pred_v[t - 1];
    x = pre_v[0][t].baddbmm_(w1o, e).tanh_();
    for (size_t l = 0; l < pre_w.size(); ++l) x = pre_v[l + 1][t].baddbmm_(pre_w[l], x).tanh_();
    xin_v[t].baddbmm_(wx, x);
    z = gr_v[0][t];
    for (size_t l = 0; l < gr_w.size(); ++l) z = gr_v[l + 1][t].baddbmm_(gr_w[l], z.tanh_());
    Tensor lam = lam_v[t];
    if (gate == kRetanh) {
      z.tanh_();
      at::clamp_min_out(lam, s_v[t], 0);
    } else {
      r_v[t].tanh_();
      if (gate == kSigmoid) {
        at::sigmoid_out(lam, s_v[t]);
      } else {
        lam.copy_(s_v[t] > 0);
      }
    }
    h = at::lerp_out(h_v[t + 1], h, r_v[t], lam);
    hz_v[t].baddbmm_(wh, h);
    Tensor po = po_v[t].tanh_();
    y = output_gate ? at::addcmul_out(y_v[t], p_v[t], p_v[t], q_v[t]) : po;
    pred_v[t].add_(e).baddbmm_(cw, y);
  }
}

void members_rnn_forward_steps(int64_t kind, const Tensor& obs0, const Tensor& w1o, Steps& pre_w,
                               Steps& wx, Steps& wh, const Tensor& cw, Layers& pre_v,
                               Cells& cell_v, Steps& pred_v) {
  const auto steps = static_cast<int64_t>(cell_v[0][kPx].size());
  Tensor x, e = obs0;
  for (int64_t t = 0; t < steps; ++t) {
    if (t > 0) e = pred_v[t - 1];
    x = pre_v[0][t].baddbmm_(w1o, e).tanh_();
    for (size_t l = 0; l < pre_w.size(); ++l) x = pre_v[l + 1][t].baddbmm_(pre_w[l], x).tanh_();
    for (size_t layer = 0; layer < cell_v.size(); ++layer) {
      Layers& v = cell_v[layer];
      v[kPx][t].baddbmm_(wx[layer], x);
      v[kPh][t].baddbmm_(wh[layer], v[kHid][t]);
      if (kind == kGru) {
        v[kRz][t].sigmoid_();
        Tensor n = v[kNew][t].addcmul_(v[kR][t], v[kHn][t]).tanh_();
        x = at::lerp_out(v[kHid][t + 1], n, v[kHid][t], v[kZ][t]);
      } else if (kind == kLstm) {
        v[kSig][t].sigmoid_();
        Tensor g = v[kCand][t].tanh_();
        Tensor c = at::mul_out(v[kC][t + 1], v[kGateI][t], g).addcmul_(v[kGateF][t], v[kC][t]);
        x = at::mul_out(v[kHid][t + 1], v[kGateO][t], at::tanh_out(v[kTc][t], c));
      } else {
        x = v[kPh][t].tanh_();
      }
    }
    pred_v[t].add_(e).baddbmm_(cw, x);
  }
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward_steps", &forward_steps, "GateL0RD fast path: the forward time loop");
  m.def("backward_steps", &backward_steps, "GateL0RD fast path: the backward time loop");
  m.def("rnn_forward_steps", &rnn_forward_steps, "baselines' fast path: the forward time loop");
  m.def("rnn_backward_steps", &rnn_backward_steps, "baselines' fast path: the backward loop");
  m.def("members_forward_steps", &members_forward_steps,
        "GateL0RD fast path: the rollout loop of K members at once");
  m.def("members_rnn_forward_steps", &members_rnn_forward_steps,
        "baselines' fast path: the rollout loop of K members at once");
}
