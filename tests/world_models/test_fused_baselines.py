"""The baselines' fast path (world_models/fused_rnn.py) against the reference cell loop."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from torch import nn

from world_models import build_model, default_model_config
from world_models.checkpoint import load_checkpoint
from world_models.fused_rnn import elman_step, gru_step, lstm_step

KINDS = ("gru", "lstm", "elman")
CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"


def _pair(kind, task="rrc", dtype=torch.float64, **overrides):
    """A reference-path model and a fused-path model with the same parameters."""
    cfg = default_model_config(task, kind, impl="reference", **overrides)
    torch.manual_seed(0)
    reference = build_model(cfg).to(dtype)
    fused = build_model(dataclasses.replace(cfg, impl="fused")).to(dtype)
    fused.load_state_dict(reference.state_dict())
    return reference, fused


def _data(cfg, batch, steps, seed=5, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    obs = torch.rand(batch, steps + 1, cfg.obs_dim, generator=gen, dtype=dtype) * 2 - 1
    act = torch.rand(batch, steps, cfg.act_dim, generator=gen, dtype=dtype) * 2 - 1
    return obs, act


def _run(model, obs, act, teacher_prob, seed):
    model.zero_grad(set_to_none=True)
    out = model(obs, act, teacher_prob=teacher_prob,
                generator=torch.Generator(device=obs.device).manual_seed(seed))
    weights = torch.linspace(-1, 1, out.latent.shape[-1], dtype=obs.dtype, device=obs.device)
    loss = (out.pred_obs - obs[:, 1:]).square().mean() + 0.01 * (out.latent * weights).sum()
    loss.backward()
    return out, {n: p.grad for n, p in model.named_parameters()}


@pytest.mark.parametrize("kind", KINDS)
def test_cell_equations_are_the_torch_cells(kind):
    gen = torch.Generator().manual_seed(0)
    x, h, c = (torch.randn(5, n, generator=gen, dtype=torch.float64) for n in (3, 4, 4))
    cell = {"gru": nn.GRUCell, "lstm": nn.LSTMCell, "elman": nn.RNNCell}[kind](3, 4).double()
    params = (cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)
    if kind == "lstm":
        for got, expected in zip(lstm_step(x, h, c, *params), cell(x, (h, c)), strict=True):
            torch.testing.assert_close(got, expected)
    else:
        step = gru_step if kind == "gru" else elman_step
        torch.testing.assert_close(step(x, h, *params), cell(x, h))


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("layers,task", [(1, "rrc"), (1, "shepherd"), (3, "rrc"), (3, "billiard")],
                         ids=["1-rrc", "1-shepherd", "3-rrc", "3-billiard-no-actions"])
@pytest.mark.parametrize("teacher_prob", [0.0, 0.5, 1.0])
def test_fused_equals_reference_float64(kind, layers, task, teacher_prob):
    reference, fused = _pair(kind, task, num_layers=layers)
    obs, act = _data(reference.config, 6, 13)
    out_ref, grads_ref = _run(reference.train(), obs, act, teacher_prob, seed=11)
    out_fused, grads_fused = _run(fused.train(), obs, act, teacher_prob, seed=11)
    assert out_fused.gates is None and out_fused.gate_reg.item() == 0.0
    torch.testing.assert_close(out_fused.pred_obs, out_ref.pred_obs, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out_fused.latent, out_ref.latent, rtol=1e-12, atol=1e-12)
    for name, grad in grads_ref.items():
        assert grad is not None and grad.abs().sum() > 0, name
        torch.testing.assert_close(grads_fused[name], grad, rtol=1e-10, atol=1e-12, msg=name)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("kind", KINDS)
def test_fused_equals_reference_cuda(kind):
    reference, fused = _pair(kind, num_layers=2)
    reference.cuda(), fused.cuda()
    obs, act = (x.cuda() for x in _data(reference.config, 6, 13))
    out_ref, grads_ref = _run(reference, obs, act, 0.5, seed=11)
    out_fused, grads_fused = _run(fused, obs, act, 0.5, seed=11)
    torch.testing.assert_close(out_fused.pred_obs, out_ref.pred_obs)
    for name, grad in grads_ref.items():
        torch.testing.assert_close(grads_fused[name], grad, msg=name)


@pytest.mark.parametrize("kind", KINDS)
def test_fused_without_f_init_equals_reference(kind):
    reference, fused = _pair(kind, use_init=False, num_layers=2)
    obs, act = _data(reference.config, 4, 9)
    out_ref, grads_ref = _run(reference, obs, act, 0.5, seed=3)
    out_fused, grads_fused = _run(fused, obs, act, 0.5, seed=3)
    torch.testing.assert_close(out_fused.pred_obs, out_ref.pred_obs)
    for name, grad in grads_ref.items():
        torch.testing.assert_close(grads_fused[name], grad, msg=name)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("layers", [1, 2])
@pytest.mark.parametrize("history", [1, 4], ids=["open-window", "observed"])
def test_fused_observe_and_rollout_equal_reference(kind, layers, history):
    reference, fused = _pair(kind, "shepherd", num_layers=layers)  # k = 2
    obs, act = _data(reference.config, 1, history)
    seqs = torch.rand(7, 12, 3, generator=torch.Generator().manual_seed(1),
                      dtype=torch.float64) * 2 - 1
    results = []
    for model in (reference, fused):
        state = model.observe(obs[0], act[0])
        results.append((state, model.rollout(obs[0, -1], seqs, state)))
    (state_ref, roll_ref), (state_fused, roll_fused) = results
    if history >= 2:
        torch.testing.assert_close(state_fused.h, state_ref.h, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(roll_fused.obs, roll_ref.obs, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(roll_fused.latent, roll_ref.latent, rtol=1e-12, atol=1e-12)
    assert roll_fused.gates is None


@pytest.mark.parametrize("task", ["rrc", "shepherd"])
@pytest.mark.parametrize("kind", KINDS)
def test_bundled_checkpoints_roll_out_as_with_the_reference_path(task, kind):
    fused, _ = load_checkpoint(CHECKPOINTS / f"{task}-{kind}.pt", task=task)
    assert fused.config.impl == "fused"
    reference = build_model(dataclasses.replace(fused.config, impl="reference")).eval()
    reference.load_state_dict(fused.state_dict())
    cfg = fused.config
    obs, act = _data(cfg, 1, 6, dtype=torch.float32)
    seqs = torch.rand(64, 50, cfg.act_dim, generator=torch.Generator().manual_seed(2)) * 2 - 1
    rolls = [m.rollout(obs[0, -1], seqs, m.observe(obs[0], act[0])) for m in (reference, fused)]
    # float32: the two paths sum in different orders, and a trained model amplifies that rounding
    # along its own predictions (the 2500-epoch Shepherd LSTM: 1e-6 after 10 steps, 3e-4 after
    # 50), so float32 is compared over the first 10 steps ...
    for part in ("obs", "latent"):
        got, want = getattr(rolls[1], part), getattr(rolls[0], part)
        torch.testing.assert_close(got[:, :10], want[:, :10], rtol=1e-5, atol=1e-5)
    # ... and in float64 the whole rollout agrees to rounding
    reference.double(), fused.double()
    obs, seqs = obs.double(), seqs.double()
    rolls = [m.rollout(obs[0, -1], seqs, m.observe(obs[0], act[0].double()))
             for m in (reference, fused)]
    torch.testing.assert_close(rolls[1].obs, rolls[0].obs, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", KINDS)
def test_fused_workspaces_survive_interleaved_forwards(kind):
    reference, fused = _pair(kind, num_layers=2)
    gen = torch.Generator().manual_seed(7)
    batches = [(torch.rand(5, 9, 4, generator=gen, dtype=torch.float64),
                torch.rand(5, 8, 2, generator=gen, dtype=torch.float64)) for _ in range(3)]

    def grads(model):
        model.zero_grad(set_to_none=True)
        outs = [model(o, a, teacher_prob=0.5, generator=torch.Generator().manual_seed(i))
                for i, (o, a) in enumerate(batches)]  # three forwards before one backward
        sum((out.pred_obs - o[:, 1:]).square().mean()
            for out, (o, _) in zip(outs, batches, strict=True)).backward()
        return {n: p.grad.clone() for n, p in model.named_parameters()}

    for _ in range(2):  # the second round reuses the pooled workspaces
        expected, got = grads(reference), grads(fused)
        for name in expected:
            torch.testing.assert_close(got[name], expected[name], msg=name)


def test_second_backward_through_one_forward_is_refused():
    _, fused = _pair("gru")
    obs, act = _data(fused.config, 2, 4)
    loss = fused(obs, act, teacher_prob=0.5).pred_obs.sum()
    loss.backward(retain_graph=True)
    with pytest.raises(RuntimeError, match="second backward"):
        loss.backward()


def test_clockwork_rnn_keeps_the_reference_path():
    cfg = default_model_config("rrc", "crnn")
    torch.manual_seed(0)
    model = build_model(cfg)
    obs, act = _data(cfg, 2, 5, dtype=torch.float32)
    reference = build_model(dataclasses.replace(cfg, impl="reference"))
    reference.load_state_dict(model.state_dict())
    torch.testing.assert_close(model(obs, act).pred_obs, reference(obs, act).pred_obs,
                               rtol=0, atol=0)
