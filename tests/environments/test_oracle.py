"""The batched simulators (the `oracle`) equal the Gymnasium envs step for step."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import environments
from environments.datasets import rrc_actions, shepherd_actions
from environments.oracle import OracleModel

SEEDS = range(64)


def toward(agent, target):
    return np.clip((np.asarray(target) - agent) / 0.1, -1, 1)


class ScriptedShepherd:
    """Fetch the cage, put it under the sheep near the top, then run to the lever."""

    def __init__(self):
        self.placed = False

    def __call__(self, obs, info, state):
        agent, cage = state.agent[0].numpy(), state.cage[0].numpy()
        spot = np.array([state.sheep[0, 0].item(), -0.15])
        if self.placed:
            return np.array([*toward(agent, (-0.85, -0.05)), -1.0], np.float32)
        if not info["cage_carried"]:
            near = np.abs(agent - cage).max() < 0.05
            return np.array([*toward(agent, cage), 1.0 if near else -1.0], np.float32)
        if np.abs(agent - spot).max() < 0.02:
            self.placed = True
            return np.array([0.0, 0.0, -1.0], np.float32)
        return np.array([*toward(agent, spot), 1.0], np.float32)


def compare(env, actions, policy=None):
    """Max |env obs - oracle obs| over one episode; also returns the info trace."""
    obs, info = env.reset(seed=env.seed_)
    oracle = OracleModel(env)
    state = oracle.observe(None, None)
    taken, real, infos = [], [], []
    for t in range(actions.shape[0]):
        a = actions[t] if policy is None else policy(obs, info, env.unwrapped.get_state())
        obs, *_, info = env.step(a)
        taken.append(a)
        real.append(obs)
        infos.append(info)
    pred = oracle.rollout(torch.from_numpy(real[0]), torch.tensor(np.stack(taken))[None], state)
    return np.abs(pred.obs[0].numpy() - np.stack(real)).max(), infos


def make(env_id, seed, **kw):
    env = gym.make(env_id, max_episode_steps=None, **kw).unwrapped
    env.seed_ = seed
    return env


def test_rrc_oracle_matches_env_for_64_seeds_and_both_policies():
    g = torch.Generator().manual_seed(0)
    onsets = 0
    for policy in ("random", "time"):
        acts = rrc_actions(policy, len(SEEDS), 100, g).numpy()
        for seed in SEEDS:
            err, infos = compare(make("RobotRemoteControl-v0", seed), acts[seed])
            assert err <= 1e-5, (policy, seed, err)
            onsets += infos[-1]["controlled"]
    assert onsets >= 3  # control onset events are covered


def test_rrc_oracle_matches_env_through_control_onset():
    # drive straight to the computer from a few starts: onset is guaranteed
    for seed in range(8):
        env = make("RobotRemoteControl-v0", seed)
        obs, _ = env.reset(seed=seed)

        def policy(obs, info, state):
            if info["controlled"]:
                return np.array([0.3, -0.8], np.float32)
            return toward(obs[:2], (0.5, 0.5)).astype(np.float32)

        err, infos = compare(env, np.zeros((100, 2), np.float32), policy)
        assert infos[-1]["controlled"] and err <= 1e-5


def test_shepherd_oracle_matches_env_for_64_seeds_of_the_data_policy():
    g = torch.Generator().manual_seed(1)
    acts = shepherd_actions(len(SEEDS), 100, g).numpy()
    seen = {"gate_open": 0, "occluded": 0, "reappeared": 0}
    for seed in SEEDS:
        err, infos = compare(make("Shepherd-v0", seed), acts[seed])
        assert err <= 1e-5, (seed, err)
        vis = [i["sheep_visible"] for i in infos]
        seen["gate_open"] += infos[-1]["gate_open"]
        seen["occluded"] += not all(vis)
        seen["reappeared"] += (not all(vis)) and vis[-1]
    assert all(v >= 3 for v in seen.values()), seen


@pytest.mark.parametrize("planning", [False, True])
def test_shepherd_oracle_matches_env_through_catching(planning):
    caught = 0
    for seed in range(16):
        env = make("Shepherd-v0", seed, planning=planning)
        err, infos = compare(env, np.zeros((100, 3), np.float32), policy=ScriptedShepherd())
        assert err <= 1e-5, (seed, err)
        caught += infos[-1]["caught"]
    assert caught >= 4


def test_oracle_rollout_broadcasts_a_batch1_state_over_candidates():
    env = make("Shepherd-v0", 0)
    obs, _ = env.reset(seed=0)
    oracle = OracleModel(env)
    seqs = torch.rand(7, 5, 3) * 2 - 1
    pred = oracle.rollout(torch.from_numpy(obs), seqs, oracle.observe(None, None))
    assert pred.obs.shape == (7, 5, 7) and pred.latent is None and pred.gates is None
    one = oracle.rollout(torch.from_numpy(obs), seqs[3:4], oracle.observe(None, None))
    torch.testing.assert_close(one.obs[0], pred.obs[3])
    with pytest.raises(ValueError, match=r"\[N, H, act_dim=3\]"):
        oracle.rollout(torch.from_numpy(obs), seqs[..., :2], None)


def test_rrc_oracle_state_none_starts_without_control():
    env = make("RobotRemoteControl-v0", 0)
    obs, _ = env.reset(seed=0)
    oracle = OracleModel(env)
    seqs = torch.zeros(2, 3, 2)
    a = oracle.rollout(torch.from_numpy(obs), seqs, None).obs
    b = oracle.rollout(torch.from_numpy(obs), seqs, oracle.observe(None, None)).obs
    torch.testing.assert_close(a, b)


def test_env_ids_registered():
    assert set(environments.ENV_IDS) == {"rrc", "shepherd", "fetch", "billiard"}
