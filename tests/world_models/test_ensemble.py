"""The ensemble's batched rollouts (fused, vmapped) against the loop over members, every model
type."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from world_models.config import MODEL_TYPES, default_model_config
from world_models.ensemble import Ensemble
from world_models.model import build_model

ATOL = 2e-6


def _members(world: str, model_type: str, k: int = 3, **overrides) -> list:
    config = default_model_config(world, model_type, **overrides)
    out = []
    for seed in range(k):
        torch.manual_seed(seed)
        out.append(build_model(config).eval())
    return out


def _history(config, steps: int, seed: int = 5):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(steps + 1, config.obs_dim, generator=g),
            torch.randn(steps, config.act_dim, generator=g))


@pytest.mark.parametrize("world", ["rrc", "shepherd"])  # init_steps 1 and 2
@pytest.mark.parametrize("model_type", MODEL_TYPES)
@pytest.mark.parametrize("steps", [None, 0, 1, 6])  # no state; T < k or T = k - 1; T > k
def test_batched_rollout_matches_the_loop(world, model_type, steps):
    ens = Ensemble(_members(world, model_type))
    cfg = ens.config
    g = torch.Generator().manual_seed(1)
    seqs = torch.randn(7, 5, cfg.act_dim, generator=g)
    if steps is None:
        o_t, state, state_loop = torch.randn(cfg.obs_dim, generator=g), None, None
    else:
        obs, act = _history(cfg, steps)
        o_t, state = obs[-1], ens.observe(obs, act)
        state_loop = state
        if state.h is not None:
            assert state.h.shape[:2] == (3, 1)
            for i, m in enumerate(ens.members):
                torch.testing.assert_close(state.h[i], m.observe(obs, act).h, atol=0, rtol=0)
    ref = ens.rollout_loop(o_t, seqs, state_loop)
    assert ens.fused == (model_type != "crnn")
    paths = [ens.rollout, ens.rollout_vmap] + ([ens.rollout_fused] if ens.fused else [])
    for path in paths:
        pred = path(o_t, seqs, state)
        assert pred.members.obs.shape == (3, 7, 5, cfg.obs_dim)
        assert pred.obs.shape == (7, 5, cfg.obs_dim)
        torch.testing.assert_close(pred.members.obs, ref.members.obs, atol=ATOL, rtol=0)
        torch.testing.assert_close(pred.members.latent, ref.members.latent, atol=ATOL, rtol=0)
        torch.testing.assert_close(pred.obs, ref.members.obs.mean(0), atol=ATOL, rtol=0)
        assert (pred.members.gates is None) == (model_type != "gatelord")
        if model_type == "gatelord":
            torch.testing.assert_close(pred.members.gates, ref.members.gates, atol=ATOL, rtol=0)
        # the members really differ, so a member mix-up would be seen
        assert (pred.members.obs[0] - pred.members.obs[1]).abs().max() > 1e-3


def test_members_are_the_single_models():
    members = _members("rrc", "gatelord", k=2)
    ens = Ensemble(members)
    seqs = torch.randn(4, 6, 2)
    o_t = torch.randn(4)
    pred = ens.rollout(o_t, seqs)
    for i, m in enumerate(members):
        torch.testing.assert_close(pred.members.obs[i], m.rollout(o_t, seqs).obs, atol=ATOL,
                                   rtol=0)


def test_members_that_differ_are_refused_naming_the_field():
    a = build_model(default_model_config("rrc", "gatelord"))
    b = build_model(default_model_config("rrc", "gatelord", latent_dim=6))
    with pytest.raises(ValueError, match=r"latent_dim.*a\.pt.*b\.pt"):
        Ensemble([a, b], sources=["a.pt", "b.pt"])
    c = build_model(dataclasses.replace(a.config, model_type="gru"))
    with pytest.raises(ValueError, match="model_type"):
        Ensemble([a, c])


def test_bad_shapes_are_refused():
    ens = Ensemble(_members("rrc", "gru", k=2))
    with pytest.raises(ValueError, match="action_seqs"):
        ens.rollout(torch.zeros(4), torch.zeros(3, 5, 7))
    with pytest.raises(ValueError, match="obs_hist"):
        ens.observe(torch.zeros(3, 4), torch.zeros(3, 2))


@pytest.mark.parametrize("gate", ["heaviside", "sigmoid"])
def test_batched_rollout_matches_the_loop_for_every_gate(gate):
    ens = Ensemble(_members("rrc", "gatelord", gate=gate))
    obs, act = _history(ens.config, 4)
    seqs = torch.randn(6, 5, 2)
    pred = ens.rollout(obs[-1], seqs, ens.observe(obs, act))
    ref = ens.rollout_loop(obs[-1], seqs, ens.observe(obs, act))
    torch.testing.assert_close(pred.members.obs, ref.members.obs, atol=ATOL, rtol=0)
    torch.testing.assert_close(pred.members.gates, ref.members.gates, atol=ATOL, rtol=0)


def test_unbatched_ensemble_is_the_loop():
    ens = Ensemble(_members("rrc", "lstm", k=2), batched=False)
    seqs, o_t = torch.randn(3, 4, 2), torch.randn(4)
    torch.testing.assert_close(ens.rollout(o_t, seqs).members.obs,
                               ens.rollout_loop(o_t, seqs).members.obs, atol=0, rtol=0)


def test_changed_member_weights_are_restacked_and_the_ensemble_has_no_meta_tensors():
    members = _members("rrc", "gatelord", k=2)
    ens = Ensemble(members)
    assert all(p.device.type == "cpu" for p in ens.parameters())
    assert len(list(ens.parameters())) == sum(len(list(m.parameters())) for m in members)
    seqs, o_t = torch.randn(3, 4, 2), torch.randn(4)
    before = ens.rollout(o_t, seqs).members.obs
    with torch.no_grad():
        members[1].f_post.bias.add_(1.0)  # in place
    after = ens.rollout(o_t, seqs).members.obs
    torch.testing.assert_close(after[0], before[0], atol=0, rtol=0)
    torch.testing.assert_close(after[1], members[1].rollout(o_t, seqs).obs, atol=ATOL, rtol=0)
    members[0].load_state_dict(members[1].state_dict())
    again = ens.rollout(o_t, seqs).members.obs
    torch.testing.assert_close(again[0], again[1], atol=0, rtol=0)
    ens.to(torch.float64)  # replaced tensors: stacked again, in the new dtype
    assert ens.rollout(o_t.double(), seqs.double()).members.obs.dtype == torch.float64


@pytest.mark.parametrize("model_type", ["gatelord", "lstm", "crnn"])
@pytest.mark.parametrize("steps", [None, 0, 6])
def test_rollout_assigned_is_each_candidates_member(model_type, steps):
    ens = Ensemble(_members("shepherd", model_type))
    cfg = ens.config
    seqs = torch.randn(7, 5, cfg.act_dim)
    if steps is None:
        o_t, state = torch.randn(cfg.obs_dim), None
    else:
        obs, act = _history(cfg, steps)
        o_t, state = obs[-1], ens.observe(obs, act)
    assign = torch.tensor([2, 0, 1, 2, 2, 0, 1])
    got = ens.rollout_assigned(o_t, seqs, state, assign)
    full = ens.rollout_loop(o_t, seqs, state).members
    rows = torch.arange(7)
    torch.testing.assert_close(got.obs, full.obs[assign, rows], atol=ATOL, rtol=0)
    torch.testing.assert_close(got.latent, full.latent[assign, rows], atol=ATOL, rtol=0)
    assert (got.gates is None) == (model_type != "gatelord")
    with pytest.raises(ValueError, match="member indices in"):
        ens.rollout_assigned(o_t, seqs, state, assign + 1)
