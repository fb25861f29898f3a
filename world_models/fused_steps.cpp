// The time loops of the fast paths (GateL0RD's and the baselines'), compiled: the same ATen
// operations in the same order as forward_steps / backward_steps and rnn_forward_steps /
// rnn_backward_steps in fused_steps.py (the readable version, and the fallback), so both give
// bit-identical results. Only the Python interpreter's cost per operation goes.
// Arguments are documented in fused_steps.py; lists are per-step views made once per workspace.
// fast_tanh_ below is fast_tanh_ of fused_steps.py (the same float operations in the same order).
#include <torch/extension.h>

#include <cstdint>
#include <vector>

using at::Tensor;
using Steps = std::vector<Tensor>;        // one view per time step
using Layers = std::vector<Steps>;        // per layer, per step

namespace {

// ---- the rollouts' fast tanh (fast_tanh_ in fused_steps.py, which documents it): a rational
// approximation, odd, |x| < kTanhSmall returned as is. Every float operation below is one IEEE
// operation (no contraction into FMA), so the vectorized clones give the numbers of the scalar
// loop and of the Python version.
constexpr float kTanhClamp = 0x1.f9f09ep+2f;  // 7.9053111
constexpr float kTanhSmall = 0x1.a36e2ep-12f;  // 0.0004
constexpr float kTanhP[] = {-0x1.3e4b8p-52f, 0x1.c266fcp-43f, -0x1.7a6ffep-34f, 0x1.b80082p-25f,
                            0x1.f28694p-17f, 0x1.4e1bdap-11f, 0x1.40b3b8p-8f};  // x^13 .. x^1
constexpr float kTanhQ[] = {0x1.41a7bp-20f, 0x1.f12bacp-14f, 0x1.29540ap-9f,
                            0x1.40b3bap-8f};  // x^6 .. x^0

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define GATELORD_TANH_KERNEL \
  __attribute__((target_clones("avx512f", "avx2", "default"), optimize("O3", "no-trapping-math")))
#else
#define GATELORD_TANH_KERNEL
#endif

GATELORD_TANH_KERNEL
void fast_tanh_kernel(float* __restrict data, int64_t n) {
  for (int64_t i = 0; i < n; ++i) {
    const float v = data[i];
    float x = v > kTanhClamp ? kTanhClamp : v;
    x = x < -kTanhClamp ? -kTanhClamp : x;
    const float x2 = x * x;
    float p = x2 * kTanhP[0] + kTanhP[1];
    p = p * x2 + kTanhP[2];
    p = p * x2 + kTanhP[3];
    p = p * x2 + kTanhP[4];
    p = p * x2 + kTanhP[5];
    p = p * x2 + kTanhP[6];
    p = p * x;
    float q = x2 * kTanhQ[0] + kTanhQ[1];
    q = q * x2 + kTanhQ[2];
    q = q * x2 + kTanhQ[3];
    const float r = p / q;
    const float a = v < 0.0f ? -v : v;
    data[i] = a < kTanhSmall ? v : r;
  }
}

// fast_tanh_ of fused_steps.py: x (float32 on the CPU) in place; torch's tanh_ for any other.
Tensor fast_tanh_(Tensor x) {
  if (x.scalar_type() != at::kFloat || !x.device().is_cpu()) return x.tanh_();
  if (x.is_non_overlapping_and_dense()) {  // one block of memory, whatever the strides
    fast_tanh_kernel(x.data_ptr<float>(), x.numel());
    return x;
  }
  Tensor dense = x.contiguous();
  fast_tanh_kernel(dense.data_ptr<float>(), dense.numel());
  return x.copy_(dense);
}

// x.tanh_(), or fast_tanh_(x) with fast.
Tensor tanh_(const Tensor& x, bool fast) { return fast ? fast_tanh_(x) : x.tanh_(); }

enum Feed : int64_t { kReal = 0, kMixed = 1, kOwn = 2 };
enum Gate : int64_t { kRetanh = 0, kSigmoid = 1, kHeaviside = 2 };

// The fed input e_t (real, own or mixed) into e, and f_pre's output on it, as pre_forward in
// fused_steps.py.
Tensor pre_forward(int64_t t, bool mixed, const Tensor& keep, const Tensor& obs0,
                   const Tensor& w1o, Steps& pre_w, Steps& e_v, Layers& pre_v, Steps& pred_v,
                   Tensor& e, bool fast) {
  if (t == 0) {
    e = mixed ? e_v[0] : obs0;
  } else {
    e = mixed ? e_v[t].addcmul_(keep.select(0, t), pred_v[t - 1]) : pred_v[t - 1];
  }
  Tensor x = tanh_(pre_v[0][t].addmm_(w1o, e), fast);
  for (size_t l = 0; l < pre_w.size(); ++l) {
    x = tanh_(pre_v[l + 1][t].addmm_(pre_w[l], x), fast);
  }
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
                   Steps& pred_v, bool fast) {
  const bool real = feed == kReal, mixed = feed == kMixed;
  const auto steps = static_cast<int64_t>(lam_v.size());
  Tensor h = h_v[0], e, x, z, y;
  for (int64_t t = 0; t < steps; ++t) {
    if (!real) {
      x = pre_forward(t, mixed, keep, obs0, w1o, pre_w, e_v, pre_v, pred_v, e, fast);
      xin_v[t].addmm_(wx, x);
    }
    z = gr_v[0][t];
    for (size_t l = 0; l < gr_w.size(); ++l) {
      z = gr_v[l + 1][t].addmm_(gr_w[l], tanh_(z, fast));
    }
    Tensor lam = lam_v[t];
    if (gate == kRetanh) {
      tanh_(z, fast);
      at::clamp_min_out(lam, s_v[t], 0);
    } else {
      tanh_(r_v[t], fast);
      if (gate == kSigmoid) {
        at::sigmoid_out(lam, s_v[t]);
      } else {
        lam.copy_(s_v[t] > 0);
      }
    }
    h = at::lerp_out(h_v[t + 1], h, r_v[t], lam);
    hz_v[t].addmm_(wh, h);
    if (!real) {
      Tensor po = tanh_(po_v[t], fast);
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
                       Steps& pred_v, bool fast) {
  const bool real = feed == kReal, mixed = feed == kMixed;
  const auto steps = static_cast<int64_t>(cell_v[0][kPx].size());
  Tensor x = obs0, e = obs0;
  for (int64_t t = 0; t < steps; ++t) {
    if (!real) x = pre_forward(t, mixed, keep, obs0, w1o, pre_w, e_v, pre_v, pred_v, e, fast);
    for (size_t layer = 0; layer < cell_v.size(); ++layer) {
      Layers& v = cell_v[layer];
      if (layer > 0 || !real) v[kPx][t].addmm_(wx[layer], x);
      v[kPh][t].addmm_(wh[layer], v[kHid][t]);
      if (kind == kGru) {
        v[kRz][t].sigmoid_();
        Tensor n = tanh_(v[kNew][t].addcmul_(v[kR][t], v[kHn][t]), fast);
        x = at::lerp_out(v[kHid][t + 1], n, v[kHid][t], v[kZ][t]);
      } else if (kind == kLstm) {
        v[kSig][t].sigmoid_();
        Tensor g = tanh_(v[kCand][t], fast);
        Tensor c = at::mul_out(v[kC][t + 1], v[kGateI][t], g).addcmul_(v[kGateF][t], v[kC][t]);
        Tensor tc = fast ? fast_tanh_(v[kTc][t].copy_(c)) : at::tanh_out(v[kTc][t], c);
        x = at::mul_out(v[kHid][t + 1], v[kGateO][t], tc);
      } else {
        x = tanh_(v[kPh][t], fast);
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
                           Steps& po_v, Steps& p_v, Steps& q_v, Steps& y_v, Steps& pred_v,
                           bool fast) {
  const auto steps = static_cast<int64_t>(lam_v.size());
  Tensor h = h_v[0], e = obs0, x, z, y;
  for (int64_t t = 0; t < steps; ++t) {
    if (t > 0) e = pred_v[t - 1];
    x = tanh_(pre_v[0][t].baddbmm_(w1o, e), fast);
    for (size_t l = 0; l < pre_w.size(); ++l) {
      x = tanh_(pre_v[l + 1][t].baddbmm_(pre_w[l], x), fast);
    }
    xin_v[t].baddbmm_(wx, x);
    z = gr_v[0][t];
    for (size_t l = 0; l < gr_w.size(); ++l) {
      z = gr_v[l + 1][t].baddbmm_(gr_w[l], tanh_(z, fast));
    }
    Tensor lam = lam_v[t];
    if (gate == kRetanh) {
      tanh_(z, fast);
      at::clamp_min_out(lam, s_v[t], 0);
    } else {
      tanh_(r_v[t], fast);
      if (gate == kSigmoid) {
        at::sigmoid_out(lam, s_v[t]);
      } else {
        lam.copy_(s_v[t] > 0);
      }
    }
    h = at::lerp_out(h_v[t + 1], h, r_v[t], lam);
    hz_v[t].baddbmm_(wh, h);
    Tensor po = tanh_(po_v[t], fast);
    y = output_gate ? at::addcmul_out(y_v[t], p_v[t], p_v[t], q_v[t]) : po;
    pred_v[t].add_(e).baddbmm_(cw, y);
  }
}

void members_rnn_forward_steps(int64_t kind, const Tensor& obs0, const Tensor& w1o, Steps& pre_w,
                               Steps& wx, Steps& wh, const Tensor& cw, Layers& pre_v,
                               Cells& cell_v, Steps& pred_v, bool fast) {
  const auto steps = static_cast<int64_t>(cell_v[0][kPx].size());
  Tensor x, e = obs0;
  for (int64_t t = 0; t < steps; ++t) {
    if (t > 0) e = pred_v[t - 1];
    x = tanh_(pre_v[0][t].baddbmm_(w1o, e), fast);
    for (size_t l = 0; l < pre_w.size(); ++l) {
      x = tanh_(pre_v[l + 1][t].baddbmm_(pre_w[l], x), fast);
    }
    for (size_t layer = 0; layer < cell_v.size(); ++layer) {
      Layers& v = cell_v[layer];
      v[kPx][t].baddbmm_(wx[layer], x);
      v[kPh][t].baddbmm_(wh[layer], v[kHid][t]);
      if (kind == kGru) {
        v[kRz][t].sigmoid_();
        Tensor n = tanh_(v[kNew][t].addcmul_(v[kR][t], v[kHn][t]), fast);
        x = at::lerp_out(v[kHid][t + 1], n, v[kHid][t], v[kZ][t]);
      } else if (kind == kLstm) {
        v[kSig][t].sigmoid_();
        Tensor g = tanh_(v[kCand][t], fast);
        Tensor c = at::mul_out(v[kC][t + 1], v[kGateI][t], g).addcmul_(v[kGateF][t], v[kC][t]);
        Tensor tc = fast ? fast_tanh_(v[kTc][t].copy_(c)) : at::tanh_out(v[kTc][t], c);
        x = at::mul_out(v[kHid][t + 1], v[kGateO][t], tc);
      } else {
        x = tanh_(v[kPh][t], fast);
      }
    }
    pred_v[t].add_(e).baddbmm_(cw, x);
  }
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("fast_tanh_", &fast_tanh_, "the rollouts' fast tanh, in place");
  m.def("forward_steps", &forward_steps, "GateL0RD fast path: the forward time loop");
  m.def("backward_steps", &backward_steps, "GateL0RD fast path: the backward time loop");
  m.def("rnn_forward_steps", &rnn_forward_steps, "baselines' fast path: the forward time loop");
  m.def("rnn_backward_steps", &rnn_backward_steps, "baselines' fast path: the backward loop");
  m.def("members_forward_steps", &members_forward_steps,
        "GateL0RD fast path: the rollout loop of K members at once");
  m.def("members_rnn_forward_steps", &members_rnn_forward_steps,
        "baselines' fast path: the rollout loop of K members at once");
}
