"""Planning with an ensemble: the member costs and their aggregation in the MPC loop."""

from types import SimpleNamespace

import pytest
import torch

from planner import ENSEMBLE_COSTS, member_cost, run_episode
from tests.planner.test_mpc import PointMassEnv, PointMassModel, ReachTask, optimizer


def _summed(pred_obs):  # [M, H, D] -> [M]
    return pred_obs.sum(dim=(1, 2))


def _pred(member_obs):
    obs = torch.tensor(member_obs, dtype=torch.float32)[..., None, None]  # [K, N, 1, 1]
    return SimpleNamespace(obs=obs.mean(0), members=SimpleNamespace(obs=obs))


@pytest.mark.parametrize(
    ("how", "kappa", "expected"),
    [
        ("mean", 1.0, [2.0, 2.0, 5.0]),
        ("pessimistic", 0.5, [2.5, 2.0, 6.0]),  # mean + 0.5 * population std (1, 0, 2)
        ("pessimistic", 0.0, [2.0, 2.0, 5.0]),
        ("fixed", 1.0, [1.0, 2.0, 3.0]),  # candidate n on member n mod 2
    ],
)
def test_member_cost_hand_computed(how, kappa, expected):
    pred = _pred([[1.0, 2.0, 3.0], [3.0, 2.0, 7.0]])
    assert member_cost(_summed, pred, how, kappa).tolist() == expected


def test_fixed_assigns_members_round_robin():
    pred = _pred([[0.0] * 5, [1.0] * 5, [2.0] * 5])
    assert member_cost(_summed, pred, "fixed").tolist() == [0.0, 1.0, 2.0, 0.0, 1.0]


def test_a_single_model_is_costed_on_its_prediction():
    pred = SimpleNamespace(obs=torch.tensor([1.0, 4.0])[:, None, None])
    for how in ENSEMBLE_COSTS:
        assert member_cost(_summed, pred, how, 3.0).tolist() == [1.0, 4.0]


class BiasedEnsemble:
    """Two point-mass members: an exact one and one whose moves are shifted by ``bias``."""

    def __init__(self, bias):
        self.exact, self.bias = PointMassModel(), torch.tensor(bias)

    def observe(self, obs_hist, act_hist):
        return self.exact.observe(obs_hist, act_hist)

    def rollout(self, o_t, action_seqs, state):
        good = self.exact.rollout(o_t, action_seqs, state).obs
        steps = torch.arange(1, action_seqs.shape[1] + 1, dtype=torch.float32)[:, None]
        obs = torch.stack([good, good + self.bias * steps])  # [2, N, H, 2]
        return SimpleNamespace(obs=obs.mean(0), latent=None, gates=None,
                               members=SimpleNamespace(obs=obs))


@pytest.mark.parametrize("how", ENSEMBLE_COSTS)
def test_mpc_plans_on_the_aggregated_cost(how):
    task, model = ReachTask(), BiasedEnsemble([0.05, 0.0])
    steps = []
    run_episode(PointMassEnv(), model, task, optimizer("icem", num_samples=32), seed=3,
                on_step=steps.append, ensemble_cost=how, kappa=2.0)
    step = steps[0]
    pred = model.rollout(torch.as_tensor(step.obs), step.plan.best_seq[None], {
        "last_obs": torch.as_tensor(step.obs)})
    costs = [task.cost(pred.members.obs[i]).item() for i in range(2)]
    expected = {"mean": (costs[0] + costs[1]) / 2,
                "pessimistic": (costs[0] + costs[1]) / 2 + 2.0 * abs(costs[0] - costs[1]) / 2,
                "fixed": None}[how]
    if expected is not None:  # the best cost the optimizer saw is the aggregate of the members
        assert step.plan.best_cost == pytest.approx(expected, rel=1e-5)
    else:
        assert step.plan.best_cost == pytest.approx(min(costs), rel=1e-5) or \
            step.plan.best_cost == pytest.approx(max(costs), rel=1e-5)


def test_a_single_model_plans_exactly_as_before():
    runs = []
    for kwargs in ({}, {"ensemble_cost": "pessimistic", "kappa": 5.0}, {"ensemble_cost": "fixed"}):
        steps = []
        record = run_episode(PointMassEnv(), PointMassModel(), ReachTask(),
                             optimizer("icem", num_samples=32), seed=3, on_step=steps.append,
                             **kwargs)
        runs.append((record.costs, [s.action.tolist() for s in steps]))
    assert runs[0] == runs[1] == runs[2]


def test_an_unknown_aggregation_is_refused():
    with pytest.raises(ValueError, match="ensemble_cost must be one of mean, pessimistic"):
        run_episode(PointMassEnv(), PointMassModel(), ReachTask(), optimizer("icem"), seed=0,
                    ensemble_cost="median")


def test_mean_is_the_mean_of_the_member_costs_not_the_cost_of_the_mean():
    pred = _pred([[1.0], [3.0]])
    squares = lambda obs: (obs**2).sum(dim=(1, 2))  # noqa: E731
    assert member_cost(squares, pred, "mean").tolist() == [5.0]  # (1 + 9) / 2, not 2 ** 2


def test_rollout_assigned_costs_what_fixed_costs_on_the_full_rollout():
    from world_models.config import default_model_config
    from world_models.ensemble import Ensemble
    from world_models.model import build_model

    members = []
    for seed in range(3):
        torch.manual_seed(seed)
        members.append(build_model(default_model_config("rrc", "gatelord")).eval())
    ens = Ensemble(members)
    seqs, o_t = torch.rand(9, 6, 2) * 2 - 1, torch.rand(4)
    state = ens.observe(o_t[None], torch.zeros(0, 2))
    rows = torch.arange(9)
    direct = member_cost(_summed, ens.rollout(o_t, seqs, state), "fixed")
    assigned = _summed(ens.rollout_assigned(o_t, seqs, state, rows % 3).obs)
    torch.testing.assert_close(assigned, direct, atol=1e-5, rtol=0)


class AssignedBiasedEnsemble(BiasedEnsemble):
    """:class:`BiasedEnsemble` that can roll out each candidate on its own member only."""

    size = 2

    def __init__(self, bias):
        super().__init__(bias)
        self.calls = {"rollout": 0, "rollout_assigned": 0}

    def rollout(self, o_t, action_seqs, state):
        self.calls["rollout"] += 1
        return super().rollout(o_t, action_seqs, state)

    def rollout_assigned(self, o_t, action_seqs, state, assign):
        self.calls["rollout_assigned"] += 1
        good = self.exact.rollout(o_t, action_seqs, state).obs
        steps = torch.arange(1, action_seqs.shape[1] + 1, dtype=torch.float32)[:, None]
        obs = torch.where((assign == 1)[:, None, None], good + self.bias * steps, good)
        return SimpleNamespace(obs=obs, latent=None, gates=None)


def test_fixed_plans_alike_with_and_without_rollout_assigned():
    runs = []
    for model in (BiasedEnsemble([0.05, 0.0]), AssignedBiasedEnsemble([0.05, 0.0])):
        steps = []
        record = run_episode(PointMassEnv(), model, ReachTask(), optimizer("icem", num_samples=32),
                             seed=3, on_step=steps.append, ensemble_cost="fixed")
        runs.append((record.costs, [s.action.tolist() for s in steps]))
    assert runs[0] == runs[1]
    assert model.calls["rollout_assigned"] > 0 and model.calls["rollout"] == 0
