import json
import math
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

from planner import (
    EpisodeRecord,
    make_optimizer,
    run_episode,
    run_episodes,
    summarize,
    wilson_interval,
)

GOAL = np.array([0.4, 0.3], dtype=np.float32)
SPEED = 0.1


class PointMassEnv(gym.Env):
    """pos += 0.1 * a, a in [-1, 1]^2, pos clipped to [-1, 1]^2; starts near (-0.5, -0.5)."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = (np.float32(-0.5) + self.np_random.uniform(-0.1, 0.1, 2)).astype(np.float32)
        return self.pos.copy(), self._info()

    def step(self, action):
        assert action.dtype == np.float32 and self.action_space.contains(action)
        self.pos = np.clip(self.pos + SPEED * action, -1.0, 1.0).astype(np.float32)
        return self.pos.copy(), -self._info()["dist"], False, False, self._info()

    def _info(self):
        return {"dist": float(np.linalg.norm(self.pos - GOAL)), "pos": self.pos.copy()}


class PointMassModel:
    """Exact torch model of the point mass; records what it was called with."""

    def __init__(self, with_latent=False):
        self.observed = []
        self.rollouts = 0
        self.with_latent = with_latent

    def observe(self, obs_hist, act_hist):
        self.observed.append((obs_hist.clone(), act_hist.clone()))
        return {"last_obs": obs_hist[-1].clone()}

    def rollout(self, o_t, action_seqs, state):
        assert torch.equal(o_t, state["last_obs"])
        self.rollouts += 1
        pos, preds = o_t.expand(action_seqs.shape[0], -1), []
        for t in range(action_seqs.shape[1]):
            pos = (pos + SPEED * action_seqs[:, t]).clamp(-1.0, 1.0)
            preds.append(pos)
        obs = torch.stack(preds, dim=1)  # [N, H, 2]
        latent = obs.flip(-1) if self.with_latent else None
        return SimpleNamespace(obs=obs, latent=latent, gates=None)


class ReachTask:
    episode_steps = 30
    horizon = 8

    def cost(self, pred_obs):
        return torch.linalg.norm(pred_obs - torch.as_tensor(GOAL), dim=-1).sum(dim=1)

    def success(self, info):
        return info["dist"] < 0.05


def optimizer(kind, seed=0, **fields):
    return make_optimizer(
        kind,
        horizon=ReachTask.horizon,
        action_low=-torch.ones(2),
        action_high=torch.ones(2),
        generator=torch.Generator().manual_seed(seed),
        **fields,
    )


@pytest.mark.parametrize(
    ("kind", "fields"),
    [("icem", {"num_samples": 64}), ("cem", {"num_samples": 64}), ("random_shooting", {})],
)
def test_point_mass_reaches_goal(kind, fields):
    env, model = PointMassEnv(), PointMassModel()
    record = run_episode(env, model, ReachTask(), optimizer(kind, **fields), seed=3)
    assert record.success and record.ended_by == "success"
    # about 1.2 to go at <= 0.14 per step: at least 9 steps, and not many more
    assert 9 <= record.steps <= 20
    assert record.final_info["dist"] < 0.05
    assert len(record.costs) == record.steps
    assert record.ms_per_step > 0
    json.dumps(record.to_dict())


def test_history_passed_to_observe_and_step_records():
    env, model = PointMassEnv(), PointMassModel(with_latent=True)
    steps = []
    record = run_episode(
        env,
        model,
        ReachTask(),
        optimizer("icem", num_samples=32),
        seed=0,
        on_step=steps.append,
        record_predictions=True,
    )
    assert [s.t for s in steps] == list(range(record.steps))
    assert len(model.observed) == record.steps
    for t, (obs_hist, act_hist) in enumerate(model.observed):
        assert obs_hist.shape == (t + 1, 2) and act_hist.shape == (t, 2)
        assert np.array_equal(obs_hist[-1].numpy(), steps[t].obs)
        for k in range(t):
            assert np.array_equal(act_hist[k].numpy(), steps[k].action)
            assert np.array_equal(obs_hist[k + 1].numpy(), steps[k].next_obs)
    for s in steps:
        assert s.action.dtype == np.float32
        assert np.array_equal(s.action, s.plan.action.numpy())
        pred = s.prediction
        assert pred.action_seqs.shape == (4, ReachTask.horizon, 2)
        assert torch.equal(pred.action_seqs[0], s.plan.best_seq)
        assert torch.equal(pred.action_seqs[1:], s.plan.elites[:3])
        assert pred.obs.shape == (4, ReachTask.horizon, 2)
        assert pred.latent.shape == (4, ReachTask.horizon, 2) and pred.gates is None
        # the exact model predicts the executed step of the best sequence
        assert np.allclose(pred.obs[0, 0].numpy(), s.next_obs, atol=1e-6)
        assert s.plan_ms > 0 and s.success == (s.info["dist"] < 0.05)
    assert steps[-1].success


def test_predictions_are_off_by_default():
    env, model = PointMassEnv(), PointMassModel()
    steps = []
    run_episode(
        env, model, ReachTask(), optimizer("cem", num_samples=32), seed=0, on_step=steps.append
    )
    assert all(s.prediction is None for s in steps)
    assert model.rollouts == 3 * len(steps)  # CEM: one rollout per iteration, nothing extra


def test_random_agent_never_rolls_out():
    env, model = PointMassEnv(), PointMassModel()
    record = run_episode(env, model, ReachTask(), optimizer("random"), seed=1)
    assert model.rollouts == 0
    assert record.steps == ReachTask.episode_steps and not record.success
    assert record.ended_by == "max_steps"
    assert all(math.isnan(c) for c in record.costs)
    assert record.to_dict()["costs"] == [None] * record.steps
    json.dumps(record.to_dict(), allow_nan=False)


def test_episode_depends_only_on_its_seed():
    def actions(seed, opt):
        steps = []
        run_episode(
            PointMassEnv(), PointMassModel(), ReachTask(), opt, seed=seed, on_step=steps.append
        )
        return np.stack([s.action for s in steps])

    opt = optimizer("icem", num_samples=32)
    a = actions(5, opt)
    actions(6, opt)  # another episode in between
    b = actions(5, opt)
    assert np.array_equal(a, b)
    assert not np.array_equal(a[:3], actions(6, opt)[:3])


class TruncatingEnv(PointMassEnv):
    def step(self, action):
        obs, reward, terminated, _, info = super().step(action)
        return obs, reward, terminated, True, info


def test_stops_when_env_truncates():
    record = run_episode(
        TruncatingEnv(), PointMassModel(), ReachTask(), optimizer("random"), seed=0
    )
    assert record.steps == 1 and record.ended_by == "truncated" and not record.success


def test_action_size_mismatch_is_rejected():
    opt = make_optimizer(
        "random",
        horizon=8,
        action_low=-torch.ones(3),
        action_high=torch.ones(3),
        generator=torch.Generator(),
    )
    with pytest.raises(ValueError, match=r"action_space has shape \(2,\).*act_dim=3"):
        run_episode(PointMassEnv(), PointMassModel(), ReachTask(), opt, seed=0)


def test_run_episodes_and_summarize():
    seen = []
    records = run_episodes(
        PointMassEnv(),
        PointMassModel(),
        ReachTask(),
        optimizer("icem", num_samples=32),
        seeds=[0, 1, 2],
        on_episode=seen.append,
    )
    assert [r.seed for r in records] == [0, 1, 2] and seen == records
    summary = summarize(records)
    assert summary["num_episodes"] == 3 and summary["num_successes"] == 3
    assert summary["success_rate"] == 1.0
    assert summary["success_ci95"] == pytest.approx(list(wilson_interval(3, 3)))
    total_ms = sum(r.ms_per_step * r.steps for r in records)
    assert summary["ms_per_step"] == pytest.approx(total_ms / sum(r.steps for r in records))
    json.dumps(summary)
    with pytest.raises(ValueError, match="at least one EpisodeRecord"):
        summarize([])


def _record(success):
    return EpisodeRecord(
        seed=0,
        success=success,
        steps=10,
        ended_by="x",
        total_reward=0.0,
        ms_per_step=2.0,
        costs=[],
        final_info={},
    )


def test_summarize_counts_failures():
    summary = summarize([_record(True)] * 8 + [_record(False)] * 2)
    assert summary["success_rate"] == 0.8
    assert summary["success_ci95"] == pytest.approx([0.4902, 0.9433], abs=1e-4)


def test_wilson_interval_hand_computed():
    # p = 0.8, n = 10, z = 1.96: centre = (0.8 + 0.19208) / 1.38416 = 0.716738,
    # half = 1.96 / 1.38416 * sqrt(0.016 + 0.009604) = 0.226580
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.716738 - 0.226580, abs=1e-5)
    assert hi == pytest.approx(0.716738 + 0.226580, abs=1e-5)
    # no successes: lo = 0, hi = (z^2 / n) / (1 + z^2 / n) = 0.38416 / 1.38416
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.38416 / 1.38416), abs=1e-9)
    assert wilson_interval(10, 10) == pytest.approx((1.0 / 1.38416, 1.0), abs=1e-9)
    lo99, hi99 = wilson_interval(8, 10, z=2.576)
    assert lo99 < lo and hi99 > hi


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((1, 0), "n must be >= 1"),
        ((11, 10), r"successes must be in \[0, n=10\]"),
        ((1, 10, 0.0), "z must be > 0"),
    ],
)
def test_wilson_interval_validation(args, match):
    with pytest.raises(ValueError, match=match):
        wilson_interval(*args)


class ObsOnlyModel(PointMassModel):
    """The point mass with ``predict_obs`` (the observations of ``rollout``)."""

    def __init__(self, members=False):
        super().__init__()
        self.predicted = 0
        if members:  # looks like an ensemble: predict_obs must not be used
            self.members = ()

    def predict_obs(self, o_t, action_seqs, state):
        self.predicted += 1
        return self.rollout(o_t, action_seqs, state).obs


def _episode(model, seed=4):
    record = run_episode(PointMassEnv(), model, ReachTask(), optimizer("icem", num_samples=32),
                         seed=seed)  # fmt: skip
    return {k: v for k, v in record.to_dict().items() if k != "ms_per_step"}


def test_a_single_model_is_costed_on_predict_obs_with_the_same_results():
    reference, obs_only, ensemble_like = PointMassModel(), ObsOnlyModel(), ObsOnlyModel(True)
    expected = _episode(reference)
    assert _episode(obs_only) == expected == _episode(ensemble_like)
    assert obs_only.predicted == obs_only.rollouts == reference.rollouts > 0
    assert ensemble_like.predicted == 0
