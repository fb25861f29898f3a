"""GateL0RD cell: hand-computed numbers, gates, noise, and the fused path against the reference."""

from __future__ import annotations

import dataclasses
import doctest
import math

import pytest
import torch

import world_models.cell
from world_models import GateL0RDCell, build_model, default_model_config, gate_penalty
from world_models.cell import mean_gate_penalty, retanh


def _set(param: torch.Tensor, values) -> None:
    with torch.no_grad():
        param.copy_(torch.as_tensor(values, dtype=param.dtype).reshape(param.shape))


def test_hand_computed_1d_step():
    cell = GateL0RDCell(1, 1, 1).double().eval()
    # g = [1.0, 2.0] . u + 0.1, r = tanh([-1.0, 0.5] . u), p = tanh([0.3, -0.7] . v + 0.05),
    # o = sigmoid([2.0, 1.0] . v - 1.0)
    _set(cell.gr_weights[0], [[[1.0, 2.0]], [[-1.0, 0.5]]])
    _set(cell.gr_biases[0], [[0.1], [0.0]])
    _set(cell.po_weight, [[[0.3, -0.7]], [[2.0, 1.0]]])
    _set(cell.po_bias, [[0.05], [-1.0]])
    x, h = 0.5, 0.2
    s = 1.0 * x + 2.0 * h + 0.1  # = 1.0
    lam = max(0.0, math.tanh(s))  # = 0.76159...
    h_new = lam * math.tanh(-1.0 * x + 0.5 * h) + (1 - lam) * h
    p = math.tanh(0.3 * x - 0.7 * h_new + 0.05)
    o = 1 / (1 + math.exp(-(2.0 * x + 1.0 * h_new - 1.0)))
    y, h_out, gate = cell(torch.tensor([[x]], dtype=torch.float64),
                          torch.tensor([[h]], dtype=torch.float64))
    assert gate.item() == pytest.approx(0.7615941559557649, abs=1e-15)
    assert gate.item() == pytest.approx(lam, abs=1e-15)
    assert h_out.item() == pytest.approx(h_new, abs=1e-15)
    # 0.7615941560 * tanh(-0.4) + 0.2384058440 * 0.2 = -0.2893669092 + 0.0476811688
    assert h_out.item() == pytest.approx(-0.2416857404, abs=1e-9)
    assert y.item() == pytest.approx(p * o, abs=1e-15)


def test_gate_is_max0_tanh_of_s_for_hand_set_weights():
    cell = GateL0RDCell(2, 3, 2, gate_noise_std=0.0).double().eval()
    w_g = torch.tensor([[1.0, -2.0, 0.5, 0.0, 0.0], [0.0, 0.3, -1.0, 2.0, 0.1],
                        [-0.5, -0.5, 0.0, 0.0, 3.0]], dtype=torch.float64)
    b_g = torch.tensor([0.2, -0.1, 0.0], dtype=torch.float64)
    with torch.no_grad():
        cell.gr_weights[0][0] = w_g
        cell.gr_biases[0][0] = b_g
    x = torch.tensor([[0.5, -0.3], [-1.0, 0.8]], dtype=torch.float64)
    h = torch.tensor([[0.1, 0.9, -0.4], [0.0, -0.7, 0.6]], dtype=torch.float64)
    s = torch.cat([x, h], 1) @ w_g.T + b_g
    assert (s > 0).any() and (s < 0).any()
    _, _, gate = cell(x, h)
    torch.testing.assert_close(gate, torch.clamp(torch.tanh(s), min=0.0), rtol=0, atol=1e-15)
    assert (gate[s <= 0] == 0).all()


def test_closed_gate_keeps_latent_bit_identical_and_theta_sums_to_zero():
    cell = GateL0RDCell(3, 4, 2).train()  # training mode: the gate noise is on
    with torch.no_grad():
        cell.gr_biases[0][0].fill_(-1e4)
    gen = torch.Generator().manual_seed(0)
    h0 = torch.rand(5, 4, generator=gen) * 2 - 1
    h, theta = h0, 0.0
    for _ in range(300):
        x = torch.randn(5, 3, generator=gen) * 3
        _, h, gate = cell(x, h, generator=gen)
        theta += gate_penalty(gate).sum().item()
    assert torch.equal(h, h0)
    assert theta == 0.0


@pytest.mark.parametrize("impl", ["reference", "fused"])
def test_closed_gate_model_latent_constant_in_forward_and_rollout(impl):
    model = build_model(default_model_config("rrc", "gatelord", impl=impl)).train()
    with torch.no_grad():
        model.core.cell.gr_biases[0][0].fill_(-1e4)
    gen = torch.Generator().manual_seed(1)
    obs, act = torch.rand(4, 61, 4, generator=gen), torch.rand(4, 60, 2, generator=gen)
    out = model(obs, act, teacher_prob=0.5, generator=gen)
    h0 = model.f_init(torch.cat([obs[:, 0], act[:, 0]], -1))
    assert torch.equal(out.latent, h0[:, None].expand_as(out.latent))
    assert out.gate_reg.item() == 0.0 and out.gates.sum().item() == 0.0
    roll = model.rollout(obs[0, 0], act)
    assert torch.equal(roll.latent, roll.latent[:, :1].expand_as(roll.latent))
    assert roll.gates.sum().item() == 0.0


def test_l0_straight_through_gradient_is_dtanh_where_s_positive():
    s = torch.tensor([-2.0, -0.3, -1e-3, 1e-3, 0.4, 1.5, 4.0], dtype=torch.float64,
                     requires_grad=True)
    penalty = gate_penalty(retanh(s), "l0")
    assert penalty.tolist() == [0, 0, 0, 1, 1, 1, 1]
    penalty.sum().backward()
    expected = torch.where(s > 0, 1 - torch.tanh(s) ** 2, torch.zeros_like(s)).detach()
    torch.testing.assert_close(s.grad, expected, rtol=0, atol=1e-15)


def test_l0_gradient_through_the_cell_reaches_g_bias():
    cell = GateL0RDCell(2, 3, 2).double().eval()
    with torch.no_grad():
        cell.gr_weights[0].zero_()
        _set(cell.gr_biases[0], [[0.5, -0.5, 1.0], [0.0, 0.0, 0.0]])
    x, h = torch.zeros(4, 2, dtype=torch.float64), torch.zeros(4, 3, dtype=torch.float64)
    _, _, gate = cell(x, h)
    gate_penalty(gate).mean().backward()
    s = torch.tensor([0.5, -0.5, 1.0], dtype=torch.float64)
    expected = torch.where(s > 0, 1 - torch.tanh(s) ** 2, 0.0) / 3  # mean over 4 x 3, sum of 4
    torch.testing.assert_close(cell.gr_biases[0].grad[0], expected, rtol=0, atol=1e-15)


@pytest.mark.parametrize("kind", ["l0", "l1", "l2"])
def test_mean_gate_penalty_equals_mean_of_elementwise_penalty(kind):
    gate = torch.tensor([[0.0, 0.3, -0.2], [0.9, 0.0, 1e-30]], dtype=torch.float64)
    a, b = gate.clone().requires_grad_(), gate.clone().requires_grad_()
    fast, plain = mean_gate_penalty(a, kind), gate_penalty(b, kind).mean()
    torch.testing.assert_close(fast, plain, rtol=0, atol=0)
    (3.0 * fast).backward()
    (3.0 * plain).backward()
    torch.testing.assert_close(a.grad, b.grad, rtol=0, atol=0)
    if kind == "l0":  # 3 of 6 entries are > 0; the straight-through gradient is 3 / 6 everywhere
        assert fast.item() == 0.5 and torch.all(a.grad == 0.5)


@pytest.mark.parametrize("kind,fn", [("l1", torch.abs), ("l2", torch.square)])
def test_l1_l2_penalties(kind, fn):
    gate = torch.tensor([0.0, 0.25, 0.9])
    torch.testing.assert_close(gate_penalty(gate, kind), fn(gate))
    with pytest.raises(ValueError, match="'l0', 'l1', 'l2'"):
        gate_penalty(gate, "l3")


def test_heaviside_gate_and_straight_through():
    cell = GateL0RDCell(1, 2, 1, gate="heaviside", gate_noise_std=0.0).double()
    s = torch.tensor([[-0.2, 0.3]], dtype=torch.float64, requires_grad=True)
    gate = cell.gate_fn(s)
    assert gate.tolist() == [[0.0, 1.0]]
    gate.sum().backward()
    assert s.grad.tolist() == [[1.0, 1.0]]


def test_no_noise_in_eval_mode():
    cell = GateL0RDCell(3, 4, 2, gate_noise_std=0.5).eval()
    x, h = torch.randn(6, 3), torch.randn(6, 4).tanh()
    first, second = cell(x, h), cell(x, h, generator=torch.Generator().manual_seed(3))
    for a, b in zip(first, second, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("gate", ["sigmoid", "retanh"])
def test_train_mode_noise_has_the_configured_std(gate):
    sigma = 0.1
    cell = GateL0RDCell(2, 5, 2, gate=gate, gate_noise_std=sigma).double().train()
    with torch.no_grad():  # s = epsilon
        cell.gr_weights[0][0].zero_()
        cell.gr_biases[0][0].zero_()
    x, h = torch.randn(40000, 2, dtype=torch.float64), torch.zeros(40000, 5, dtype=torch.float64)
    _, _, lam = cell(x, h, generator=torch.Generator().manual_seed(0))
    if gate == "sigmoid":
        eps = torch.logit(lam)
        assert abs(eps.mean().item()) < 0.003
        assert eps.std().item() == pytest.approx(sigma, rel=0.02)
    else:  # only the positive half survives ReTanh; its RMS is sigma as well
        positive = torch.atanh(lam[lam > 0])
        assert (lam > 0).double().mean().item() == pytest.approx(0.5, abs=0.01)
        assert positive.square().mean().sqrt().item() == pytest.approx(sigma, rel=0.02)
    _, _, again = cell(x, h, generator=torch.Generator().manual_seed(0))
    assert torch.equal(lam, again)


def test_output_gate_off_gives_p_only():
    cell = GateL0RDCell(2, 3, 2, output_gate=False).eval()
    x, h = torch.randn(4, 2), torch.zeros(4, 3)
    y, h_new, _ = cell(x, h)
    assert cell.po_weight.shape == (1, 2, 5)
    torch.testing.assert_close(y, cell.p(torch.cat([x, h_new], 1)))


@pytest.mark.parametrize("layers,weights,biases", [
    (1, [(2, 4, 9)], [(2, 4)]),
    (2, [(2, 8, 9), (2, 4, 8)], [(2, 8), (2, 4)]),
    (3, [(2, 16, 9), (2, 8, 16), (2, 4, 8)], [(2, 16), (2, 8), (2, 4)]),
])
def test_g_and_r_widths_follow_the_released_cell(layers, weights, biases):
    # I = 5, H = 4: widths 4H, 2H, H (L = 3), 2H, H (L = 2), H (L = 1), as the authors' code
    cell = GateL0RDCell(5, 4, 3, gate_layers=layers)
    assert [tuple(w.shape) for w in cell.gr_weights] == weights
    assert [tuple(b.shape) for b in cell.gr_biases] == biases
    assert cell.gr_widths == tuple(w[1] for w in weights)
    assert tuple(cell.po_weight.shape) == (2, 3, 9)
    assert sum(p.numel() for p in cell.parameters()) == {1: 140, 2: 292, 3: 724}[layers]


@pytest.mark.parametrize("layers", [2, 3])
def test_deep_g_and_r_are_tanh_mlps_with_linear_g_output(layers):
    cell = GateL0RDCell(5, 4, 3, gate_layers=layers).double()
    u = torch.randn(6, 9, dtype=torch.float64)
    a_g = a_r = u
    for layer, (w, b) in enumerate(zip(cell.gr_weights, cell.gr_biases, strict=True)):
        if layer > 0:
            a_g, a_r = a_g.tanh(), a_r.tanh()
        a_g, a_r = a_g @ w[0].T + b[0], a_r @ w[1].T + b[1]
    assert a_g.shape == (6, 4)
    torch.testing.assert_close(cell.g(u), a_g, rtol=0, atol=1e-15)
    torch.testing.assert_close(cell.r(u), a_r.tanh(), rtol=0, atol=1e-15)


@pytest.mark.parametrize("kwargs,match", [
    ({"gate": "relu"}, "'retanh', 'sigmoid', 'heaviside'"),
    ({"gate_layers": 4}, "gate_layers must be 1, 2 or 3"),
    ({"gate_noise_std": -1.0}, "gate_noise_std"),
])
def test_cell_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GateL0RDCell(2, 3, 2, **kwargs)


def test_docstring_examples_run():
    result = doctest.testmod(world_models.cell, verbose=False)
    assert result.attempted > 0 and result.failed == 0


# ---------------------------------------------------------------- fused path == reference


def _run(model, obs, act, teacher_prob, seed):
    model.zero_grad(set_to_none=True)
    gen = torch.Generator(device=obs.device).manual_seed(seed)
    out = model(obs, act, teacher_prob=teacher_prob, generator=gen)
    weights = torch.linspace(-1, 1, out.latent.shape[-1], dtype=obs.dtype)
    loss = ((out.pred_obs - obs[:, 1:]).square().mean() + 0.5 * out.gate_reg
            + 0.01 * (out.latent * weights).sum() + 0.01 * (out.gates * weights).sum())
    loss.backward()
    return out, {n: p.grad for n, p in model.named_parameters()}


_VARIANTS = [  # num_layers: layers of g and r (gate_layers); every gate type with 1, 2 and 3
    dict(gate="retanh"),
    dict(gate="retanh", num_layers=2),
    dict(gate="retanh", num_layers=3),
    dict(gate="retanh", num_layers=2, output_gate=False, init_steps=2),
    dict(gate="sigmoid", gate_penalty="l1"),
    dict(gate="sigmoid", num_layers=2, gate_penalty="l2", init_steps=2),
    dict(gate="sigmoid", num_layers=3, output_gate=False),
    dict(gate="heaviside", output_gate=False),
    dict(gate="heaviside", num_layers=2),
    dict(gate="heaviside", num_layers=3, output_gate=False),
    dict(gate="retanh", use_init=False, gate_noise_std=0.3),
]


@pytest.mark.parametrize("variant", _VARIANTS, ids=lambda v: "-".join(f"{v[k]}" for k in v))
@pytest.mark.parametrize("teacher_prob", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("train", [False, True], ids=["eval", "train"])
def test_fused_equals_reference_float64(variant, teacher_prob, train):
    reference_cfg = default_model_config("rrc", "gatelord", impl="reference", **variant)
    torch.manual_seed(0)
    reference = build_model(reference_cfg).double().train(train)
    fused = build_model(dataclasses.replace(reference_cfg, impl="fused")).double().train(train)
    fused.load_state_dict(reference.state_dict())
    gen = torch.Generator().manual_seed(5)
    obs = torch.rand(6, 14, 4, generator=gen, dtype=torch.float64) * 2 - 1
    act = torch.rand(6, 13, 2, generator=gen, dtype=torch.float64) * 2 - 1
    out_ref, grads_ref = _run(reference, obs, act, teacher_prob, seed=11)
    out_fused, grads_fused = _run(fused, obs, act, teacher_prob, seed=11)
    for name in out_ref._fields:
        torch.testing.assert_close(getattr(out_fused, name), getattr(out_ref, name), msg=name)
    assert out_ref.gates.max() > 0
    for name, grad in grads_ref.items():
        assert grad is not None and grad.abs().sum() > 0, name
        torch.testing.assert_close(grads_fused[name], grad, msg=name)


@pytest.mark.parametrize("teacher_prob", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("gate", ["retanh", "heaviside"])
def test_fused_equals_reference_without_actions_billiard(teacher_prob, gate):
    """Billiard sizes (act_dim 0, k = 2, 3-layer g/r networks): both paths agree in float64."""
    reference_cfg = default_model_config("billiard", "gatelord", impl="reference", gate=gate)
    assert (reference_cfg.act_dim, reference_cfg.init_steps, reference_cfg.num_layers) == (0, 2, 3)
    torch.manual_seed(0)
    reference = build_model(reference_cfg).double().train()
    fused = build_model(dataclasses.replace(reference_cfg, impl="fused")).double().train()
    fused.load_state_dict(reference.state_dict())
    gen = torch.Generator().manual_seed(5)
    obs = torch.rand(6, 14, 2, generator=gen, dtype=torch.float64) * 2 - 1
    act = torch.zeros(6, 13, 0, dtype=torch.float64)
    out_ref, grads_ref = _run(reference, obs, act, teacher_prob, seed=11)
    out_fused, grads_fused = _run(fused, obs, act, teacher_prob, seed=11)
    for name in out_ref._fields:
        torch.testing.assert_close(getattr(out_fused, name), getattr(out_ref, name), msg=name)
    for name, grad in grads_ref.items():
        assert grad is not None and grad.abs().sum() > 0, name
        torch.testing.assert_close(grads_fused[name], grad, msg=name)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_fused_equals_reference_cuda():
    cfg = default_model_config("rrc", "gatelord", impl="reference")
    reference = build_model(cfg).double().cuda().train()
    fused = build_model(dataclasses.replace(cfg, impl="fused")).double().cuda().train()
    fused.load_state_dict(reference.state_dict())
    obs = torch.rand(6, 14, 4, dtype=torch.float64, device="cuda")
    act = torch.rand(6, 13, 2, dtype=torch.float64, device="cuda")
    out_ref, grads_ref = _run(reference, obs, act, 0.5, seed=11)
    out_fused, grads_fused = _run(fused, obs, act, 0.5, seed=11)
    torch.testing.assert_close(out_fused.pred_obs, out_ref.pred_obs)
    for name, grad in grads_ref.items():
        torch.testing.assert_close(grads_fused[name], grad, msg=name)


def test_fused_workspaces_survive_interleaved_forwards_and_unused_outputs():
    cfg = default_model_config("rrc", "gatelord", impl="reference", num_layers=2)
    torch.manual_seed(0)
    reference = build_model(cfg).double().train()
    fused = build_model(dataclasses.replace(cfg, impl="fused")).double().train()
    fused.load_state_dict(reference.state_dict())
    gen = torch.Generator().manual_seed(7)
    batches = [(torch.rand(5, 9, 4, generator=gen, dtype=torch.float64),
                torch.rand(5, 8, 2, generator=gen, dtype=torch.float64)) for _ in range(3)]

    def grads(model, gate_weight):
        model.zero_grad(set_to_none=True)
        outs = [model(o, a, teacher_prob=0.5, generator=torch.Generator().manual_seed(i))
                for i, (o, a) in enumerate(batches)]  # three forwards before one backward
        loss = sum((out.pred_obs - o[:, 1:]).square().mean()
                   + (gate_weight * out.gate_reg if gate_weight else 0.0)
                   for out, (o, _) in zip(outs, batches, strict=True))
        loss.backward()
        return {n: p.grad.clone() for n, p in model.named_parameters()}

    for gate_weight in (1.0, 0.0, 1.0):  # without gate_reg the gates get no gradient: none stale
        expected, got = grads(reference, gate_weight), grads(fused, gate_weight)
        for name in expected:
            torch.testing.assert_close(got[name], expected[name], msg=name)
