"""The shared wrapper: shapes, scheduled sampling, observe/rollout semantics, baselines, config."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import pytest
import torch
from torch import nn

from world_models import (
    MODEL_TYPES,
    ModelConfig,
    ModelState,
    build_model,
    default_model_config,
)
from world_models.rnn import ClockworkCell

# every model type, and the reference paths next to the fused ones (crnn has only one path)
KINDS = [(m, "fused") for m in MODEL_TYPES] + [
    (m, "reference") for m in ("gatelord", "lstm", "gru", "elman")]
KIND_IDS = [f"{m}-{i}" for m, i in KINDS]


def _model(model_type, impl="fused", task="rrc", seed=0, **overrides):
    torch.manual_seed(seed)
    return build_model(default_model_config(task, model_type, impl=impl, **overrides))


def _data(batch, steps, obs_dim=4, act_dim=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    obs = torch.rand(batch, steps + 1, obs_dim, generator=gen) * 2 - 1
    act = torch.rand(batch, steps, act_dim, generator=gen) * 2 - 1
    return obs, act


@pytest.mark.parametrize("model_type,impl", KINDS, ids=KIND_IDS)
@pytest.mark.parametrize("n", [1, 7])
@pytest.mark.parametrize("horizon", [1, 5])
def test_shapes(model_type, impl, n, horizon):
    model = _model(model_type, impl)
    obs, act = _data(n, max(horizon, 2))
    out = model(obs, act, teacher_prob=0.5)
    steps = act.shape[1]
    assert out.pred_obs.shape == (n, steps, 4)
    assert out.latent.shape == (n, steps, 8)
    assert out.gate_reg.shape == ()
    roll = model.rollout(obs[0, 0], act[:, :horizon])
    assert roll.obs.shape == (n, horizon, 4) and roll.latent.shape == (n, horizon, 8)
    if model_type == "gatelord":
        assert out.gates.shape == (n, steps, 8) and roll.gates.shape == (n, horizon, 8)
    else:
        assert out.gates is None and roll.gates is None and out.gate_reg.item() == 0.0
    assert not roll.obs.requires_grad and not roll.obs.is_inference()


@pytest.mark.parametrize("model_type,impl", KINDS, ids=KIND_IDS)
@pytest.mark.parametrize("k", [1, 2])
def test_one_step_rollouts_from_observed_states_match_one_long_rollout(model_type, impl, k):
    model = _model(model_type, impl, init_steps=k).eval()
    obs, act = _data(1, 20, seed=1)
    start, horizon = 3, 12  # T = 3 >= k real steps observed, then 12 predicted ones
    seqs = torch.rand(2, horizon, 2, generator=torch.Generator().manual_seed(2)) * 2 - 1
    for c in range(seqs.shape[0]):
        hist_obs, hist_act = obs[0, : start + 1], act[0, :start]
        long = model.rollout(hist_obs[-1], seqs[c : c + 1], model.observe(hist_obs, hist_act))
        for j in range(horizon):
            state = model.observe(hist_obs, hist_act)
            step = model.rollout(hist_obs[-1], seqs[c : c + 1, j : j + 1], state)
            torch.testing.assert_close(step.obs[0, 0], long.obs[0, j])
            torch.testing.assert_close(step.latent[0, 0], long.latent[0, j])
            hist_obs = torch.cat([hist_obs, step.obs[0]])
            hist_act = torch.cat([hist_act, seqs[c, j : j + 1]])


@pytest.mark.parametrize("model_type,impl", KINDS, ids=KIND_IDS)
def test_autoregressive_forward_equals_rollout_k1(model_type, impl):
    model = _model(model_type, impl).eval()
    obs, act = _data(1, 15, seed=3)
    out = model(obs, act, teacher_prob=0.0)
    roll = model.rollout(obs[0, 0], act)
    torch.testing.assert_close(out.pred_obs, roll.obs)
    torch.testing.assert_close(out.latent, roll.latent)


@pytest.mark.parametrize("model_type,impl", KINDS, ids=KIND_IDS)
def test_autoregressive_forward_equals_rollout_after_real_o1_k2(model_type, impl):
    # with k = 2, forward feeds the real o_1 (the f_init window is always real), so the
    # matching rollout is the one that has observed o_0, a_0 and o_1 and starts at o_1
    model = _model(model_type, impl, task="shepherd").eval()
    obs, act = _data(1, 15, obs_dim=7, act_dim=3, seed=4)
    out = model(obs, act, teacher_prob=0.0)
    state = model.observe(obs[0, :2], act[0, :1])
    assert state.h is None and state.t == 1  # the window is still open
    roll = model.rollout(obs[0, 1], act[:, 1:], state)
    torch.testing.assert_close(out.pred_obs[:, 1:], roll.obs)
    torch.testing.assert_close(out.latent[:, 1:], roll.latent)


@pytest.mark.parametrize("model_type,impl", KINDS, ids=KIND_IDS)
def test_teacher_forcing_predicts_each_step_from_the_real_history(model_type, impl):
    model = _model(model_type, impl).eval()
    obs, act = _data(1, 8, seed=5)
    out = model(obs, act, teacher_prob=1.0)
    for t in range(act.shape[1]):
        one = model.rollout(obs[0, t], act[:, t : t + 1], model.observe(obs[0, : t + 1],
                                                                        act[0, :t]))
        torch.testing.assert_close(out.pred_obs[:, t], one.obs[:, 0])


@pytest.mark.parametrize("impl", ["reference", "fused"])
def test_scheduled_sampling_draws(impl):
    model = _model("gatelord", impl, init_steps=2).train()
    obs, act = _data(16, 20, seed=6)

    def run(p, seed):
        return model(obs, act, teacher_prob=p, generator=torch.Generator().manual_seed(seed))

    torch.testing.assert_close(run(0.5, 1).pred_obs, run(0.5, 1).pred_obs, rtol=0, atol=0)
    assert not torch.allclose(run(0.5, 1).pred_obs, run(0.5, 2).pred_obs)
    model.eval()
    full, free, half = run(1.0, 0), run(0.0, 0), run(0.5, 0)
    torch.testing.assert_close(full.pred_obs[:, :2], free.pred_obs[:, :2])  # first k real
    assert not torch.allclose(full.pred_obs[:, 2:], free.pred_obs[:, 2:])
    # each sequence and step is either the real or the own input: the mixture is neither
    assert not torch.allclose(half.pred_obs, full.pred_obs)
    assert not torch.allclose(half.pred_obs, free.pred_obs)


@pytest.mark.parametrize("model_type,impl", KINDS, ids=KIND_IDS)
def test_rollout_ignores_training_mode_and_keeps_it(model_type, impl):
    model = _model(model_type, impl).train()
    obs, act = _data(5, 6, seed=7)
    state = model.observe(obs[0, :3], act[0, :2])
    a = model.rollout(obs[0, 2], act, state)
    assert model.training
    b = model.eval().rollout(obs[0, 2], act, state)
    assert not model.training
    torch.testing.assert_close(a.obs, b.obs, rtol=0, atol=0)


@pytest.mark.parametrize("model_type,impl", KINDS, ids=KIND_IDS)
@pytest.mark.parametrize("observed", [0, 3])
def test_predict_obs_is_the_rollouts_obs_bit_for_bit(model_type, impl, observed):
    model = _model(model_type, impl, init_steps=2).eval()
    obs, act = _data(1, 6, seed=10)
    state = model.observe(obs[0, : observed + 1], act[0, :observed])
    seqs = torch.rand(9, 5, 2, generator=torch.Generator().manual_seed(4)) * 2 - 1
    got = model.predict_obs(obs[0, observed], seqs, state)
    assert torch.equal(got, model.rollout(obs[0, observed], seqs, state).obs)
    assert got.is_contiguous() and not got.is_inference() and not got.requires_grad


@pytest.mark.parametrize("k", [1, 2])
@pytest.mark.parametrize("observed", [0, 4])
def test_fused_gatelord_rollout_is_the_time_major_unroll_bit_for_bit(k, observed):
    """The rollout's batch-first copies out of the workspace are the time-major unroll's."""
    model = _model("gatelord", init_steps=k).eval()
    obs, act = _data(1, 8, seed=9)
    state = model.observe(obs[0, : observed + 1], act[0, :observed])
    seqs = torch.rand(37, 6, 2, generator=torch.Generator().manual_seed(3)) * 2 - 1
    roll = model.rollout(obs[0, observed], seqs, state)
    with torch.no_grad():
        h = state.h.expand(37, -1) if state.h is not None else model._open_window(state, seqs)
        *time_major, _ = model._unroll(h, obs[0, observed].expand(1, 37, -1),
                                       seqs.transpose(0, 1), True, state.t, None)
    for got, ref in zip(roll, time_major, strict=True):
        assert got.is_contiguous() and not got.is_inference()
        assert torch.equal(got, ref.transpose(0, 1))


@pytest.mark.parametrize("model_type,impl", KINDS, ids=KIND_IDS)
def test_state_broadcast_and_episode_start(model_type, impl):
    model = _model(model_type, impl).eval()
    obs, act = _data(4, 6, seed=8)
    state = model.observe(obs[0, :4], act[0, :3])
    assert state.h.shape == (1, model.core.state_size) and state.t == 3
    batched = model.rollout(obs[0, 3], act, state)
    for c in range(4):
        single = model.rollout(obs[0, 3], act[c : c + 1], state)
        torch.testing.assert_close(batched.obs[c], single.obs[0])
    start = model.rollout(obs[0, 0], act)
    torch.testing.assert_close(start.obs, model.rollout(obs[0, 0], act,
                                                        model.observe(obs[0, :1], act[0, :0])).obs)
    per_candidate = model.rollout(obs[:, 0], act)
    torch.testing.assert_close(per_candidate.obs[1], model.rollout(obs[1, 0], act[1:2]).obs[0])


def test_open_window_uses_candidate_actions_and_repeats_the_last_observation():
    model = _model("gru", task="shepherd").eval()  # k = 2
    obs, act = _data(3, 4, obs_dim=7, act_dim=3, seed=9)
    roll = model.rollout(obs[0, 0], act)
    with torch.no_grad():  # h_0 = f_init(o_0, a_0, o_0, a_1) per candidate, then x_0 = (o_0, a_0)
        window = torch.cat([obs[0, 0].expand(3, 7), act[:, 0], obs[0, 0].expand(3, 7), act[:, 1]],
                           dim=1)
        h0 = model.f_init(window)
        x0 = model.f_pre(torch.cat([obs[0, 0].expand(3, 7), act[:, 0]], dim=1))
        h1 = model.core.cells[0](x0, h0)
        o1 = obs[0, 0] + 0.1 * model.f_post(h1)
    torch.testing.assert_close(roll.obs[:, 0], o1)
    short = model.rollout(obs[0, 0], act[:, :1])  # horizon 1 < k: the last action is repeated
    assert short.obs.shape == (3, 1, 7)


@pytest.mark.parametrize("model_type,impl", KINDS, ids=KIND_IDS)
def test_every_parameter_gets_a_gradient(model_type, impl):
    model = _model(model_type, impl, init_steps=2).train()
    obs, act = _data(6, 10, seed=10)
    out = model(obs, act, teacher_prob=0.5, generator=torch.Generator().manual_seed(0))
    ((out.pred_obs - obs[:, 1:]).square().mean() + 1e-3 * out.gate_reg).backward()
    for name, param in model.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name


@pytest.mark.parametrize("model_type", ["lstm", "gru", "elman", "crnn"])
@pytest.mark.parametrize("layers", [1, 3])
def test_baseline_stacks(model_type, layers):
    model = _model(model_type, num_layers=layers)
    cells = model.core.cells
    expected = {"lstm": nn.LSTMCell, "gru": nn.GRUCell, "elman": nn.RNNCell,
                "crnn": ClockworkCell}[model_type]
    assert len(cells) == layers and all(isinstance(c, expected) for c in cells)
    parts = 2 if model_type == "lstm" else 1
    assert model.f_init[-2].out_features == parts * layers * 8
    obs, act = _data(2, 5)
    assert model(obs, act).latent.shape == (2, 5, layers * 8)


def test_clockwork_modules_update_on_their_clock():
    cell = ClockworkCell(3, 8, periods=(1, 4, 8))  # modules of 3, 3 and 2 units
    gen = torch.Generator().manual_seed(0)
    h = torch.rand(2, 8, generator=gen)
    for t in range(17):
        new = cell(torch.randn(2, 3, generator=gen), h, t)
        changed = (new != h).all(dim=0)
        assert changed[:3].all()
        assert bool(changed[3:6].all()) == (t % 4 == 0)
        assert bool(changed[6:].all()) == (t % 8 == 0)
        h = new
    # fast modules read the slower ones, never the other way round
    assert cell.hh_mask[:3].all() and not cell.hh_mask[6:, :6].any()


def test_lstm_latent_is_the_cell_state():
    model = _model("lstm").eval()
    obs, act = _data(1, 3)
    out = model(obs, act)
    with torch.no_grad():
        h, c = model.f_init(torch.cat([obs[:, 0], act[:, 0]], 1)).split(8, dim=1)
        torch.testing.assert_close(model.initial_latent(obs, act), c)
        h, c = model.core.cells[0](model.f_pre(torch.cat([obs[:, 0], act[:, 0]], 1)), (h, c))
    torch.testing.assert_close(out.latent[:, 0], c)


@pytest.mark.parametrize("model_type", MODEL_TYPES)
def test_initial_latent_is_h0_in_the_latent_layout(model_type):
    model = _model(model_type, num_layers=2, task="shepherd").eval()
    obs, act = _data(3, 4, obs_dim=7, act_dim=3)
    h0 = model.initial_latent(obs, act)
    assert h0.shape == (3, model.core.latent_size)
    if model_type == "gatelord":  # a closed gate keeps h_0: latent[:, 0] equals it
        with torch.no_grad():
            model.core.cell.gr_biases[-1][0].fill_(-1e4)
        torch.testing.assert_close(model(obs, act).latent[:, 0], h0, rtol=0, atol=0)


def test_no_f_init_starts_from_zero():
    model = _model("gatelord", use_init=False).eval()
    assert model.f_init is None
    obs, act = _data(1, 3)
    assert torch.equal(model.initial_latent(obs, act), torch.zeros(1, 8))
    state = model.observe(obs[0], act[0])
    assert isinstance(state, ModelState) and state.h.shape == (1, 8)


@pytest.mark.parametrize("call,match", [
    (lambda m, o, a: m(o[:, :-1], a), r"obs must be \[B=2, T\+1=5, obs_dim=4\], got \(2, 4, 4\)"),
    (lambda m, o, a: m(o, a[..., :1]), r"actions must be \[B, T, act_dim=2\]"),
    (lambda m, o, a: m(o, a, teacher_prob=1.5), "teacher_prob must be in"),
    (lambda m, o, a: m.rollout(o[0, 0], a[..., :1]),
     r"WorldModel.rollout: action_seqs must be \[N, H, act_dim=2\], got \(2, 4, 1\)"),
    (lambda m, o, a: m.rollout(o[:, 0, :3], a), r"o_t must be \[obs_dim=4\]"),
    (lambda m, o, a: m.observe(o[0], a[0, :2]), r"obs_hist must be \[T\+1=3, obs_dim=4\]"),
])
def test_errors_name_the_argument_and_the_shapes(call, match):
    model = _model("gatelord")
    obs, act = _data(2, 4)
    with pytest.raises(ValueError, match=match):
        call(model, obs, act)


def test_forward_needs_k_steps():
    model = _model("gru", task="shepherd")
    obs, act = _data(2, 1, obs_dim=7, act_dim=3)
    with pytest.raises(ValueError, match="T >= k=2"):
        model(obs, act)


# ---------------------------------------------------------------- config


def test_default_configs_follow_the_supplement():
    rrc = default_model_config("rrc", "gatelord")
    assert (rrc.obs_dim, rrc.act_dim, rrc.latent_dim, rrc.init_layers, rrc.init_steps,
            rrc.pre_layers) == (4, 2, 8, (16,), 1, (32, 16, 8))
    shepherd = default_model_config("shepherd", "lstm", num_layers=2)
    assert (shepherd.obs_dim, shepherd.act_dim, shepherd.init_layers, shepherd.init_steps,
            shepherd.pre_layers, shepherd.num_layers) == (7, 3, (64, 32, 16), 2, (64, 32, 16), 2)
    fetch = default_model_config("fetch", "gru")
    assert (fetch.obs_dim, fetch.act_dim, fetch.latent_dim) == (11, 4, 16)
    billiard = default_model_config("billiard", "gatelord")  # B.2, B.1 (3 layers)
    assert (billiard.obs_dim, billiard.act_dim, billiard.latent_dim, billiard.init_layers,
            billiard.init_steps, billiard.pre_layers, billiard.num_layers) == (
        2, 0, 8, (64, 32, 16), 2, (64, 32, 16), 3)


def test_config_round_trips_through_json():
    cfg = default_model_config("shepherd", "crnn", crnn_periods=(1, 2, 4))
    again = ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg


@pytest.mark.parametrize("kwargs,match", [
    (dict(model_type="transformer"), "'gatelord', 'lstm', 'gru', 'elman', 'crnn'"),
    (dict(gate="relu"), "gate must be one of 'retanh', 'sigmoid', 'heaviside'"),
    (dict(gate_penalty="l3"), "gate_penalty must be one of"),
    (dict(impl="jit"), "impl must be one of 'reference', 'fused'"),
    (dict(num_layers=4), "num_layers must be 1, 2 or 3"),
    (dict(latent_dim=0), "latent_dim must be a positive int"),
    (dict(act_dim=-1), "act_dim must be an int >= 0, got -1"),
    (dict(obs_dim=0), "obs_dim must be a positive int"),
    (dict(pre_layers=()), "pre_layers must hold positive widths"),
    (dict(model_type="crnn", latent_dim=2), "crnn needs latent_dim >= 3"),
])
def test_config_validation(kwargs, match):
    base = dict(model_type="gatelord", obs_dim=4, act_dim=2)
    with pytest.raises(ValueError, match=match):
        ModelConfig(**{**base, **kwargs})


def test_default_config_rejects_unknowns():
    with pytest.raises(ValueError, match="'rrc', 'shepherd', 'fetch', 'billiard'"):
        default_model_config("billiards", "gru")
    with pytest.raises(ValueError, match=r"unknown ModelConfig fields \['latent'\]"):
        default_model_config("rrc", "gru", latent=3)
    with pytest.raises(ValueError, match=r"unknown keys \['extra'\]"):
        ModelConfig.from_dict({**default_model_config("rrc", "gru").to_dict(), "extra": 1})


def test_config_is_frozen_and_keyword_only():
    cfg = default_model_config("rrc", "gru")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.latent_dim = 3
    with pytest.raises(TypeError):
        ModelConfig("gru", 4, 2)


def test_world_models_imports_no_env_planner_or_task_code():
    code = ("import sys, world_models, world_models.checkpoint; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & "
            "{'gymnasium', 'environments', 'planner', 'tasks'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
