"""The fast paths' time loops (GateL0RD and baselines): compiled == Python bit for bit, backend
choice, build fallback."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from world_models import build_model, default_model_config, fused_steps

_VARIANTS = [  # num_layers: layers of g and r (gate_layers)
    dict(gate="retanh"),
    dict(gate="retanh", num_layers=3),
    dict(gate="retanh", num_layers=2, output_gate=False, init_steps=2),
    dict(gate="sigmoid", gate_penalty="l1"),
    dict(gate="sigmoid", num_layers=3),
    dict(gate="heaviside", output_gate=False),
    dict(gate="heaviside", num_layers=2),
]


def _native_or_skip() -> None:
    with fused_steps.use("auto"):
        if fused_steps.backend() != "native":
            pytest.skip(f"compiled loops unavailable: {fused_steps._native_error}")


def _outputs_and_grads(model, loops: str, teacher_prob: float):
    gen = torch.Generator().manual_seed(3)
    obs = torch.rand(5, 12, 4, generator=gen) * 2 - 1
    act = torch.rand(5, 11, 2, generator=gen) * 2 - 1
    model.zero_grad(set_to_none=True)
    with fused_steps.use(loops):
        out = model(obs, act, teacher_prob=teacher_prob, generator=torch.Generator().manual_seed(4))
        loss = ((out.pred_obs - obs[:, 1:]).square().mean() + 0.5 * out.gate_reg
                + 0.01 * out.latent.sum() + 0.01 * out.gates.sum())
        loss.backward()
    return out, {n: p.grad.clone() for n, p in model.named_parameters()}


@pytest.mark.parametrize("variant", _VARIANTS, ids=lambda v: "-".join(f"{v[k]}" for k in v))
@pytest.mark.parametrize("teacher_prob", [0.0, 0.5, 1.0])
def test_compiled_loops_equal_python_loops_bitwise(variant, teacher_prob):
    _native_or_skip()
    torch.manual_seed(0)
    model = build_model(default_model_config("rrc", "gatelord", **variant)).train()
    out_py, grads_py = _outputs_and_grads(model, "python", teacher_prob)
    out_c, grads_c = _outputs_and_grads(model, "native", teacher_prob)
    for name in out_py._fields:
        assert torch.equal(getattr(out_c, name), getattr(out_py, name)), name
    for name, grad in grads_py.items():
        assert grad.abs().sum() > 0, name
        assert torch.equal(grads_c[name], grad), name


@pytest.mark.parametrize("kind", ["gru", "lstm", "elman"])
@pytest.mark.parametrize("layers", [1, 3])
@pytest.mark.parametrize("teacher_prob", [0.0, 0.5, 1.0])
def test_compiled_baseline_loops_equal_python_loops_bitwise(kind, layers, teacher_prob):
    _native_or_skip()
    torch.manual_seed(0)
    model = build_model(default_model_config("rrc", kind, num_layers=layers)).train()
    gen = torch.Generator().manual_seed(3)
    obs = torch.rand(5, 12, 4, generator=gen) * 2 - 1
    act = torch.rand(5, 11, 2, generator=gen) * 2 - 1
    results = []
    for loops in ("python", "native"):
        model.zero_grad(set_to_none=True)
        with fused_steps.use(loops):
            out = model(obs, act, teacher_prob=teacher_prob,
                        generator=torch.Generator().manual_seed(4))
            ((out.pred_obs - obs[:, 1:]).square().mean() + 0.01 * out.latent.sum()).backward()
        results.append((out, {n: p.grad.clone() for n, p in model.named_parameters()}))
    (out_py, grads_py), (out_c, grads_c) = results
    assert torch.equal(out_c.pred_obs, out_py.pred_obs)
    assert torch.equal(out_c.latent, out_py.latent)
    for name, grad in grads_py.items():
        assert grad.abs().sum() > 0, name
        assert torch.equal(grads_c[name], grad), name


@pytest.mark.parametrize("kind", ["gru", "lstm", "elman"])
def test_compiled_baseline_loops_in_rollout_equal_python_loops(kind):
    _native_or_skip()
    torch.manual_seed(0)
    model = build_model(default_model_config("shepherd", kind, num_layers=2)).eval()
    obs, act = torch.rand(1, 4, 7), torch.rand(1, 3, 3)
    seqs = torch.rand(7, 9, 3) * 2 - 1
    results = []
    for loops in ("python", "native"):
        with fused_steps.use(loops):
            state = model.observe(obs[0], act[0])
            results.append((state.h, model.rollout(obs[0, -1], seqs, state).obs))
    assert torch.equal(results[0][0], results[1][0])
    assert torch.equal(results[0][1], results[1][1])


def test_compiled_loops_in_rollout_equal_python_loops():
    _native_or_skip()
    torch.manual_seed(0)
    model = build_model(default_model_config("rrc", "gatelord")).eval()
    obs, act = torch.rand(1, 3, 4), torch.rand(1, 2, 2)
    seqs = torch.rand(7, 9, 2) * 2 - 1
    results = []
    for loops in ("python", "native"):
        with fused_steps.use(loops):
            state = model.observe(obs[0], act[0])
            results.append(model.rollout(obs[0, -1], seqs, state))
    assert torch.equal(results[0].obs, results[1].obs)
    assert torch.equal(results[0].gates, results[1].gates)


def test_backend_names_are_checked(monkeypatch):
    with pytest.raises(ValueError, match="'fast'.*auto, native, python"):
        with fused_steps.use("fast"):
            pass
    monkeypatch.setenv("GATELORD_STEPS", "cuda")
    with pytest.raises(ValueError, match="GATELORD_STEPS='cuda'"):
        fused_steps.backend()
    monkeypatch.setenv("GATELORD_STEPS", "python")
    assert fused_steps.backend() == "python"
    assert fused_steps.loops() is fused_steps


def test_failed_build_falls_back_to_python_loops_with_a_warning(monkeypatch, tmp_path):
    # a fresh process state, its own cache and a compiler that fails: the real build path
    monkeypatch.setattr(fused_steps, "_native", None)
    monkeypatch.setattr(fused_steps, "_native_error", None)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("CXX", "false")
    monkeypatch.delenv("GATELORD_STEPS", raising=False)
    with pytest.warns(UserWarning, match="did not build, using the Python loops"):
        assert fused_steps.backend() == "python"
    with fused_steps.use("native"), pytest.raises(RuntimeError, match="did not build"):
        fused_steps.backend()
    # training still works, on the Python loops, and agrees with the reference path
    for model_type in ("gatelord", "gru"):
        cfg = default_model_config("rrc", model_type, impl="reference")
        torch.manual_seed(0)
        reference = build_model(cfg).double().train()
        fused = build_model(dataclasses.replace(cfg, impl="fused")).double().train()
        fused.load_state_dict(reference.state_dict())
        obs = torch.rand(3, 8, 4, dtype=torch.float64)
        act = torch.rand(3, 7, 2, dtype=torch.float64)
        outs = [m(obs, act, teacher_prob=0.5, generator=torch.Generator().manual_seed(1))
                for m in (reference, fused)]
        torch.testing.assert_close(outs[1].pred_obs, outs[0].pred_obs)
