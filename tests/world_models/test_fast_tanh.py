"""The rollouts' fast tanh (``fast_tanh``): the approximation itself (compiled == Python bit for
bit, its error, its sign), the rollouts with it against the exact ones (bundled checkpoints),
compiled == Python loops with it on, and the default path and training left as they are."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import pytest
import torch

from world_models import build_model, default_model_config, fused_steps
from world_models.checkpoint import load_checkpoint
from world_models.ensemble import Ensemble
from world_models.gatel0rd import fused_unroll

CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"


def _native():
    """The compiled loops' module, or skip."""
    with fused_steps.use("auto"):
        if fused_steps.backend() != "native":
            pytest.skip(f"compiled loops unavailable: {fused_steps._native_error}")
    return fused_steps._native


def _implementations() -> list:
    impls = [fused_steps.fast_tanh_]
    with fused_steps.use("auto"):
        if fused_steps.backend() == "native":
            impls.append(fused_steps._native.fast_tanh_)
    return impls


def _inputs() -> torch.Tensor:
    tiny = torch.logspace(-45, 1.5, 20001)  # down to the smallest denormals, up to 31.6
    special = torch.tensor([0.0, -0.0, 0.0004, 0.00039999998, 0.00040000002, 7.9053111,
                            7.9053116, 8.0, 1e30, float("inf"), 3.4e38])
    grid = torch.linspace(-12.0, 12.0, 240001)
    noise = torch.randn(50000, generator=torch.Generator().manual_seed(0)) * 4
    return torch.cat([tiny, -tiny, special, -special, grid, noise])


def test_compiled_fast_tanh_equals_python_bitwise():
    native = _native()
    x = torch.cat([_inputs(), torch.tensor([float("nan"), float("-inf")])])
    ours, theirs = fused_steps.fast_tanh_(x.clone()), native.fast_tanh_(x.clone())
    assert torch.equal(ours.isnan(), theirs.isnan()) and int(ours.isnan().sum()) == 1
    assert torch.equal(ours[~ours.isnan()], theirs[~theirs.isnan()])
    # in place, on strided views too: the members' [K, W, N] views of a [W, K N] buffer (one
    # block of memory) and views that are not one block
    block = x[: 6 * 2000].view(6, 2000)
    views = (lambda b: b.unflatten(-1, (5, 400)).movedim(-2, -3), lambda b: b[:, ::3],
             lambda b: b.t(), lambda b: b[1:4])
    for view in views:
        expected = fused_steps.fast_tanh_(view(block.clone()))
        base = block.clone()
        out = native.fast_tanh_(view(base))
        assert torch.equal(out, expected) and torch.equal(view(base), expected)
    # other dtypes: torch's tanh
    for impl in (fused_steps.fast_tanh_, native.fast_tanh_):
        x64 = torch.linspace(-3, 3, 101, dtype=torch.float64)
        assert torch.equal(impl(x64.clone()), torch.tanh(x64))


@pytest.mark.parametrize("impl", _implementations(), ids=["python", "native"][: len(
    _implementations())])
def test_fast_tanh_error_range_and_sign(impl):
    x = _inputs()
    y = impl(x.clone())
    error = (y.double() - torch.tanh(x.double())).abs()
    assert error.max() <= 4.2e-7  # 4.1e-7 over every float32
    assert error.max() > 1e-7  # an approximation indeed, not torch's tanh (3e-8)
    assert y.abs().max() <= 1.0
    # the sign of x exactly: the ReTanh gate max(0, tanh(s)) opens exactly where s > 0
    assert torch.equal(y > 0, x > 0) and torch.equal(y < 0, x < 0)
    assert torch.equal(y == 0, x == 0)
    assert torch.equal(impl(-x), -y)  # odd
    small = x.abs() < 0.0004
    assert torch.equal(y[small], x[small])


def _load(name: str):
    model, _ = load_checkpoint(CHECKPOINTS / f"{name}.pt")
    return model.eval()


def _case(cfg, n: int, horizon: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(11, cfg.obs_dim, generator=g) * 2 - 1
    act = torch.rand(10, cfg.act_dim, generator=g) * 2 - 1
    seqs = torch.rand(n, horizon, cfg.act_dim, generator=g) * 2 - 1
    return obs, act, seqs


def _exact_and_fast(model, obs, act, seqs):
    state = model.observe(obs, act)
    exact = model.rollout(obs[-1], seqs, state)
    model.fast_tanh = True
    try:
        fast = model.rollout(obs[-1], seqs, state)
        fast_obs = model.predict_obs(obs[-1], seqs, state)
    finally:
        model.fast_tanh = False
    assert torch.equal(fast_obs, fast.obs)
    return exact, fast


@pytest.mark.parametrize("name", ["rrc-gatelord", "rrc-gru", "rrc-lstm", "rrc-elman"])
def test_fast_rollouts_are_close_to_the_exact_ones_rrc(name):
    model = _load(name)
    exact, fast = _exact_and_fast(model, *_case(model.config, 128, 50))
    # measured: at most 4.2e-7 (obs), 8.4e-7 (latent), 5.4e-7 (gates)
    for field in ("obs", "latent", "gates"):
        a, b = getattr(exact, field), getattr(fast, field)
        if a is None:
            continue
        torch.testing.assert_close(b, a, atol=2e-6, rtol=0)
    assert not torch.equal(fast.obs, exact.obs)  # the flag is on: other numbers
    if exact.gates is not None:  # the same gates open (2475 of 51200 here)
        assert torch.equal(fast.gates > 0, exact.gates > 0)
        assert 0 < int((exact.gates > 0).sum()) < exact.gates.numel()


def test_fast_rollouts_of_shepherd_are_as_close_to_float64_as_the_exact_ones():
    # Shepherd's 100-step rollouts amplify rounding: the exact float32 rollout itself is up to
    # 2.5e-3 off the float64 one; the fast one differs from it by as much (4e-3 measured)
    model = _load("shepherd-gatelord")
    obs, act, seqs = _case(model.config, 256, 100)
    exact, fast = _exact_and_fast(model, obs, act, seqs)
    m64 = copy.deepcopy(model).double()
    ref = m64.rollout(obs[-1].double(), seqs.double(), m64.observe(obs.double(), act.double()))
    err_exact = (exact.obs.double() - ref.obs).abs()
    err_fast = (fast.obs.double() - ref.obs).abs()
    assert err_fast.mean() <= 2 * err_exact.mean()  # 1.6e-6 against 1.2e-6 measured
    assert err_fast.max() <= 1e-2 and (fast.obs - exact.obs).abs().max() <= 1e-2
    opened_exact, opened_fast = exact.gates > 0, fast.gates > 0
    assert (opened_exact != opened_fast).sum() <= 5  # 1 of 53569 openings measured


_VARIANTS = [
    ("gatelord", dict(gate="retanh")),
    ("gatelord", dict(gate="retanh", num_layers=3, output_gate=False)),
    ("gatelord", dict(gate="sigmoid", gate_penalty="l1", num_layers=2)),
    ("gatelord", dict(gate="heaviside")),
    ("gru", dict(num_layers=2)),
    ("lstm", dict(num_layers=2)),
    ("elman", dict(num_layers=2)),
]


@pytest.mark.parametrize("model_type,variant", _VARIANTS,
                         ids=lambda v: v if isinstance(v, str) else "-".join(map(str, v.values())))
def test_compiled_loops_equal_python_loops_with_fast_tanh(model_type, variant):
    _native()
    torch.manual_seed(0)
    model = build_model(default_model_config("shepherd", model_type, **variant)).eval()
    model.fast_tanh = True
    obs, act, seqs = _case(model.config, 9, 12)
    results = []
    for loops in ("python", "native"):
        with fused_steps.use(loops):
            state = model.observe(obs, act)
            results.append(model.rollout(obs[-1], seqs, state))
    for ours, theirs in zip(*results, strict=True):
        assert (ours is None and theirs is None) or torch.equal(ours, theirs)
    model.fast_tanh = False
    exact = model.rollout(obs[-1], seqs, model.observe(obs, act))
    assert not torch.equal(exact.obs, results[1].obs)
    torch.testing.assert_close(results[1].obs, exact.obs, atol=2e-5, rtol=0)


@pytest.mark.parametrize("model_type", ["gatelord", "lstm"])
def test_ensemble_fast_tanh_on_every_path(model_type):
    cfg = default_model_config("rrc", model_type)
    members = []
    for seed in range(3):
        torch.manual_seed(seed)
        members.append(build_model(cfg).eval())
    ens = Ensemble(members)
    assert ens.has_fast_tanh and not ens.fast_tanh
    obs, act, seqs = _case(cfg, 16, 20)
    state = ens.observe(obs, act)
    exact = ens.rollout_fused(obs[-1], seqs, state)
    ens.fast_tanh = True
    assert all(m.fast_tanh for m in ens.members)
    fused = ens.rollout_fused(obs[-1], seqs, state)
    loop = ens.rollout_loop(obs[-1], seqs, state)
    assigned = ens.rollout_assigned(obs[-1], seqs, state, torch.arange(16) % 3)
    # the members' own fast rollouts, to float rounding (a product's summation order)
    torch.testing.assert_close(fused.members.obs, loop.members.obs, atol=1e-6, rtol=0)
    torch.testing.assert_close(assigned.obs[0], loop.members.obs[0, 0], atol=1e-6, rtol=0)
    torch.testing.assert_close(fused.members.obs, exact.members.obs, atol=2e-6, rtol=0)
    assert not torch.equal(fused.members.obs, exact.members.obs)
    for loops in ("python", "native"):  # the stacked members' loops, with fast tanh
        if loops == "native":
            _native()
        with fused_steps.use(loops):
            out = ens.rollout_fused(obs[-1], seqs, state)
        assert torch.equal(out.members.obs, fused.members.obs)
        assert out.members.gates is None or torch.equal(out.members.gates, fused.members.gates)
    ens.fast_tanh = False
    assert torch.equal(ens.rollout_fused(obs[-1], seqs, state).members.obs, exact.members.obs)


def test_default_path_and_training_stay_exact():
    torch.manual_seed(0)
    model = build_model(default_model_config("rrc", "gatelord")).eval()
    assert model.fast_tanh is False and model.has_fast_tanh
    obs, act, seqs = _case(model.config, 8, 10)
    state = model.observe(obs, act)
    before = model.rollout(obs[-1], seqs, state)
    model.fast_tanh = True
    fast = model.rollout(obs[-1], seqs, state)
    state_fast = model.observe(obs, act)  # observe stays exact
    assert torch.equal(state_fast.h, state.h)
    model.fast_tanh = False  # nothing stays behind (workspaces are reused)
    after = model.rollout(obs[-1], seqs, state)
    assert not torch.equal(fast.obs, before.obs)
    for a, b in zip(before, after, strict=True):
        assert torch.equal(a, b)
    # training ignores the attribute: forward and gradients bit for bit
    model.train()
    batch = torch.rand(3, 8, 4, generator=torch.Generator().manual_seed(1))
    actions = torch.rand(3, 7, 2, generator=torch.Generator().manual_seed(2))
    grads = []
    for flag in (False, True):
        model.fast_tanh = flag
        model.zero_grad(set_to_none=True)
        out = model(batch, actions, teacher_prob=0.5, generator=torch.Generator().manual_seed(3))
        out.pred_obs.square().mean().backward()
        grads.append((out.pred_obs.detach(), [p.grad.clone() for p in model.parameters()]))
    assert torch.equal(grads[0][0], grads[1][0])
    assert all(torch.equal(a, b) for a, b in zip(grads[0][1], grads[1][1], strict=True))


def test_fast_tanh_is_refused_with_gradients_and_absent_without_a_fused_path():
    torch.manual_seed(0)
    model = build_model(default_model_config("rrc", "gatelord"))
    h0 = torch.zeros(2, model.core.state_size)
    obs, act = torch.rand(4, 2, 4), torch.rand(4, 2, 2)
    with pytest.raises(ValueError, match="fast_tanh is for rollouts without gradients"):
        fused_unroll(model.core, model.f_pre, model.f_post, 0.1, h0, obs, act, True, None,
                     fast_tanh=True)
    for model_type, impl in (("crnn", "fused"), ("gatelord", "reference"), ("lstm", "reference")):
        cfg = dataclasses.replace(default_model_config("rrc", model_type), impl=impl)
        assert not build_model(cfg).has_fast_tanh
