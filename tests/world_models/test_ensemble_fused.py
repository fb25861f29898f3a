"""The ensemble's batched fast path (all members in one fused time loop) against the reference
path of every member, for every fused model type, and its compiled loops against the Python."""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch

from tests.world_models.test_ensemble import _members
from world_models import fused_steps
from world_models.ensemble import Ensemble
from world_models.fused_ensemble import StackedMembers
from world_models.model import WorldModel

ATOL = 5e-6

_VARIANTS = [  # (model type, config overrides): every gate, deeper g/r and cell stacks
    ("gatelord", {}),
    ("gatelord", dict(gate="sigmoid", num_layers=3, output_gate=False)),
    ("gatelord", dict(gate="heaviside", num_layers=2)),
    ("gru", {}),
    ("gru", dict(num_layers=3)),
    ("lstm", {}),
    ("lstm", dict(num_layers=2)),
    ("elman", {}),
    ("elman", dict(num_layers=3)),
]


def _ids(variant) -> str:
    return "-".join([variant[0], *(f"{v}" for v in variant[1].values())])




def _reference(member: WorldModel) -> WorldModel:
    """The member on the reference path (same weights)."""
    ref = WorldModel(dataclasses.replace(member.config, impl="reference"))
    ref.load_state_dict(member.state_dict())
    return ref.eval()


def _history(config, steps: int, seed: int = 5):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(steps + 1, config.obs_dim, generator=g),
            torch.randn(steps, config.act_dim, generator=g))


@pytest.mark.parametrize("world", ["rrc", "shepherd"])  # init_steps 1 and 2
@pytest.mark.parametrize("variant", _VARIANTS, ids=_ids)
@pytest.mark.parametrize("steps", [None, 1, 6])  # episode start; T < k or T = k - 1; T > k
def test_fused_rollout_is_every_members_reference_rollout(world, variant, steps):
    model_type, overrides = variant
    members = _members(world, model_type, **overrides)
    ens = Ensemble(members)
    assert ens.fused and ens.batched
    cfg = ens.config
    g = torch.Generator().manual_seed(1)
    seqs = torch.randn(9, 6, cfg.act_dim, generator=g)
    if steps is None:
        o_t, state, obs, act = torch.randn(cfg.obs_dim, generator=g), None, None, None
    else:
        obs, act = _history(cfg, steps)
        o_t, state = obs[-1], ens.observe(obs, act)
    pred = ens.rollout(o_t, seqs, state)
    for path in (ens.rollout_fused, ens.rollout_loop):  # rollout is the fused path
        other = path(o_t, seqs, state)
        torch.testing.assert_close(other.members.obs, pred.members.obs,
                                   atol=0 if path == ens.rollout_fused else ATOL, rtol=0)
    for i, member in enumerate(members):
        ref = _reference(member)
        ref_state = None if steps is None else ref.observe(obs, act)
        want = ref.rollout(o_t, seqs, ref_state)
        torch.testing.assert_close(pred.members.obs[i], want.obs, atol=ATOL, rtol=0)
        torch.testing.assert_close(pred.members.latent[i], want.latent, atol=ATOL, rtol=0)
        if model_type == "gatelord":
            torch.testing.assert_close(pred.members.gates[i], want.gates, atol=ATOL, rtol=0)
        else:
            assert pred.members.gates is None
    torch.testing.assert_close(pred.obs, pred.members.obs.mean(0), atol=0, rtol=0)
    assert (pred.members.obs[0] - pred.members.obs[2]).abs().max() > 1e-3  # no mix-up


@pytest.mark.parametrize("model_type", ["gatelord", "lstm"])
def test_fused_rollout_has_no_gate_noise_whatever_the_mode(model_type):
    """Members configured with gate noise, in training mode: the rollout is eval semantics."""
    members = _members("shepherd", model_type, gate_noise_std=0.5)
    ens = Ensemble(members).train()
    obs, act = _history(ens.config, 4)
    seqs = torch.randn(5, 7, ens.config.act_dim)
    state = ens.observe(obs, act)
    first, second = ens.rollout(obs[-1], seqs, state), ens.rollout(obs[-1], seqs, state)
    torch.testing.assert_close(first.members.obs, second.members.obs, atol=0, rtol=0)
    for i, member in enumerate(members):
        ref = _reference(member)
        want = ref.rollout(obs[-1], seqs, ref.observe(obs, act))
        torch.testing.assert_close(first.members.obs[i], want.obs, atol=ATOL, rtol=0)
    assert all(m.training for m in members)  # the mode is left as it was


def test_fused_rollout_of_many_candidates_and_members_broadcasts_the_state():
    """N = 300 (the products run on BLAS, not the small-matrix kernel), K = 5, [K, 1, S]."""
    members = _members("rrc", "gatelord", k=5)
    ens = Ensemble(members)
    obs, act = _history(ens.config, 3)
    seqs = torch.rand(300, 4, 2) * 2 - 1
    state = ens.observe(obs, act)
    assert state.h.shape[:2] == (5, 1)
    pred = ens.rollout(obs[-1], seqs, state)
    want = ens.rollout_loop(obs[-1], seqs, state)
    torch.testing.assert_close(pred.members.obs, want.members.obs, atol=ATOL, rtol=0)
    torch.testing.assert_close(pred.members.gates, want.members.gates, atol=ATOL, rtol=0)
    # per-candidate states [K, N, S] and o_t [N, D] too
    h = state.h.expand(-1, 300, -1) + 0.01 * torch.randn(5, 300, state.h.shape[-1])
    o_n = obs[-1] + 0.1 * torch.randn(300, ens.config.obs_dim)
    pred = ens.rollout(o_n, seqs, state._replace(h=h))
    want = ens.rollout_loop(o_n, seqs, state._replace(h=h))
    torch.testing.assert_close(pred.members.obs, want.members.obs, atol=ATOL, rtol=0)


@pytest.mark.parametrize("variant", _VARIANTS, ids=_ids)
def test_compiled_members_loops_equal_python_loops_bitwise(variant):
    with fused_steps.use("auto"):
        if fused_steps.backend() != "native":
            pytest.skip(f"compiled loops unavailable: {fused_steps._native_error}")
    model_type, overrides = variant
    stacked = StackedMembers(_members("shepherd", model_type, **overrides))
    g = torch.Generator().manual_seed(0)
    h0 = torch.randn(3, 40, stacked.members[0].core.state_size, generator=g) * 0.5
    cfg = stacked.config
    o_t = torch.randn(40, cfg.obs_dim, generator=g)
    seqs = torch.randn(40, 5, cfg.act_dim, generator=g)
    with fused_steps.use("python"):
        py = stacked.rollout(h0, o_t, seqs)
    with fused_steps.use("native"):
        native = stacked.rollout(h0, o_t, seqs)
    for a, b in zip(py, native, strict=True):
        assert (a is None) == (b is None)
        if a is not None:
            assert torch.equal(a, b)


def test_other_configs_have_no_fused_path_and_use_the_vmapped_one():
    for members in (_members("rrc", "crnn", k=2),
                    [WorldModel(dataclasses.replace(m.config, impl="reference")).eval()
                     for m in _members("rrc", "gru", k=2)]):
        ens = Ensemble(members)
        assert not ens.fused
        seqs, o_t = torch.randn(3, 4, 2), torch.randn(4)
        torch.testing.assert_close(ens.rollout(o_t, seqs).members.obs,
                                   ens.rollout_vmap(o_t, seqs).members.obs, atol=0, rtol=0)
        with pytest.raises(ValueError, match="no batched fast path"):
            ens.rollout_fused(o_t, seqs)
        with pytest.raises(ValueError, match="no batched fast path"):
            StackedMembers(members)


def test_copies_of_an_ensemble_roll_out_their_own_weights():
    ens = Ensemble(_members("rrc", "elman", k=2))
    seqs, o_t = torch.randn(3, 4, 2), torch.randn(4)
    before = ens.rollout(o_t, seqs).members.obs
    twin = copy.deepcopy(ens)
    with torch.no_grad():
        twin.members[0].f_post.bias.add_(1.0)
    torch.testing.assert_close(ens.rollout(o_t, seqs).members.obs, before, atol=0, rtol=0)
    moved = twin.rollout(o_t, seqs).members.obs
    assert (moved[0] - before[0]).abs().min() > 0.05  # c b per step: 0.1, 0.2, ..
    torch.testing.assert_close(moved[1], before[1], atol=0, rtol=0)
