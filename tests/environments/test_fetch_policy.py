"""The Fetch expert (guided iCEM), the scripted bootstrap and the distilled policy."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import environments  # noqa: F401  (registers the env ids)
from environments import fetch
from environments import fetch_policy as fp
from planner.icem import ICEM, ICEMConfig

TINY = fp.ExpertConfig(num_samples=8, horizon=4, num_iterations=1, num_elites=2)


@pytest.fixture(scope="module")
def env():
    e = gym.make("FetchPickAndPlacePO-v0").unwrapped
    yield e
    e.close()


class ScriptedPolicy:
    """The scripted controller behind the policy interface (a 'perfect' policy)."""

    def act(self, state, goal):
        state = np.asarray(state)
        if state.ndim == 1:
            return fp.scripted_action(state, goal)
        return np.stack([fp.scripted_action(s, goal) for s in state])


# ------------------------------------------------------------------------------ simulator


def test_rollout_states_equal_env_info_state(env):
    _, info = env.reset(seed=5)
    assert np.array_equal(fetch.full_state(env.mj_model, env.mj_data, env.ids), info["state"])
    sim = fetch.FetchSimulator(env.mj_model)
    snap = sim.snapshot(env.mj_data)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (2, 12, 4)).astype(np.float32)
    acts[1] = [fp.scripted_action(info["state"], info["goal"])] * 12  # touches the object
    obs, states = sim.rollout(snap, acts, return_states=True)
    assert np.array_equal(obs, sim.rollout(snap, acts))
    for i in range(2):
        env.reset(seed=5)
        for t in range(12):
            _, _, _, _, info = env.step(acts[i, t])
            np.testing.assert_allclose(states[i, t], info["state"], rtol=0, atol=1e-12)


# --------------------------------------------------------------------------------- policy


def test_policy_act_shapes_dtypes_and_bounds():
    pol = fp.FetchPolicy(hidden=(16,))
    a = pol.act(np.zeros(25), np.ones(3))
    assert a.shape == (4,) and a.dtype == np.float32
    b = pol.act(np.random.default_rng(0).normal(size=(7, 25)), np.ones((7, 3)))
    assert b.shape == (7, 4) and b.dtype == np.float32
    assert np.all(np.abs(b) <= 1)
    c = pol.act(np.zeros((3, 25)), np.ones(3))  # one goal for a batch
    assert c.shape == (3, 4)
    np.testing.assert_allclose(c[0], a, atol=1e-6)


def test_policy_save_load_round_trip_and_refusals(tmp_path):
    pol = fp.FetchPolicy(hidden=(8, 8))
    rng = np.random.default_rng(1)
    pol.set_normalization(rng.normal(size=(20, 25)), rng.normal(size=(20, 3)))
    path = tmp_path / "p.pt"
    fp.save_policy(pol, path, {"a": 1, "b": [0.5, "x"]})
    loaded, report = fp.load_policy(path)
    assert report == {"a": 1, "b": [0.5, "x"]}
    s, g = rng.normal(size=(5, 25)), rng.normal(size=(5, 3))
    assert np.array_equal(loaded.act(s, g), pol.act(s, g))
    assert list(tmp_path.iterdir()) == [path]  # no temp file left
    bad = tmp_path / "bad.pt"
    torch.save({"state_dict": {}}, bad)
    with pytest.raises(ValueError, match="bad.pt"):
        fp.load_policy(bad)
    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt"):
        fp.load_policy(junk)


# ------------------------------------------------------------------------------- scripted


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_scripted_controller_grasps_and_lifts(env, seed):
    _, info = env.reset(seed=seed)
    z0, goal = info["state"][5], info["goal"]
    lifted_in_grasp = success = False
    for _ in range(50):
        _, _, _, _, info = env.step(fp.scripted_action(info["state"], goal))
        lifted_in_grasp |= info["grasped"] and info["state"][5] > z0 + 0.03
        success |= info["is_success"]
    assert lifted_in_grasp and success


# ---------------------------------------------------------------------------- guidance rule


def test_guidance_weight_grows_when_policy_is_nearly_best():
    w = fp.update_guidance_weight(0.05, 1.05, 1.0, tolerance=0.1, factor=2, low=1e-3, high=0.3)
    assert w == pytest.approx(0.1)
    assert fp.update_guidance_weight(0.2, 1.0, 1.0, factor=2, high=0.3) == pytest.approx(0.3)


def test_guidance_weight_shrinks_when_policy_is_much_worse():
    w = fp.update_guidance_weight(0.05, 1.2, 1.0, tolerance=0.1, factor=2, low=1e-3, high=0.3)
    assert w == pytest.approx(0.025)
    assert fp.update_guidance_weight(0.0015, 5.0, 1.0, factor=2, low=1e-3) == pytest.approx(1e-3)
    assert fp.update_guidance_weight(0.05, float("nan"), 1.0, factor=2) == pytest.approx(0.025)


# ------------------------------------------------------------------------------ the expert


def test_guided_expert_proposal_joins_population_and_plan_is_no_worse(env):
    _, info = env.reset(seed=2)
    expert = fp.GuidedExpert(env, ScriptedPolicy(), TINY, seed=0)
    expert.reset(0)
    seen = []
    rollout = expert.sim.rollout

    def spy(state, actions, **kw):
        seen.append(np.array(actions))
        return rollout(state, actions, **kw)

    expert.sim.rollout = spy
    snapshot = expert.sim.snapshot(env.mj_data)
    proposal, _ = expert.policy_rollout(snapshot, info["goal"])
    a = expert.plan()
    assert a.shape == (4,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
    assert any(np.array_equal(row, proposal) for row in seen[0])
    n_noisy = sum(
        np.abs(row - proposal).max() > 0 and np.abs(row - proposal).max() < 1.0 for row in seen[0]
    )
    assert n_noisy >= TINY.num_noisy_proposals
    last = expert.last
    assert last["plan_task"] <= last["policy_task"] + 1e-12
    assert last["best_task"] <= last["plan_task"]
    assert last["num_evaluated"] == TINY.num_samples + 1 + TINY.num_noisy_proposals + 1


def test_guided_expert_with_a_perfect_policy_succeeds(env):
    expert = fp.GuidedExpert(env, ScriptedPolicy(), TINY, seed=0)
    ep = fp.expert_episode(env, expert, 3, execute="expert")
    assert ep["success"]
    assert ep["states"].shape == (len(ep["actions"]), 25) and ep["goals"].shape[1] == 3
    assert np.all(np.abs(ep["actions"]) <= 1)


def test_plain_expert_without_policy(env):
    env.reset(seed=0)
    expert = fp.GuidedExpert(env, None, TINY, seed=0)
    a = expert.plan()
    assert a.shape == (4,) and np.all(np.abs(a) <= 1)
    assert expert.last["weight"] == 0.0


# ------------------------------------------------------------------------- the planner hook


def _icem(seed=0):
    cfg = ICEMConfig(horizon=5, num_samples=16, num_elites=4, num_iterations=2)
    return ICEM(cfg, -torch.ones(2), torch.ones(2), torch.Generator().manual_seed(seed))


def _cost(seqs):
    return ((seqs - 0.3) ** 2).sum(dim=(1, 2))


def test_icem_without_proposals_is_unchanged():
    a, b = _icem(), _icem()
    for _ in range(3):
        ra, rb = a.plan(_cost), b.plan(_cost, proposals=None)
        assert torch.equal(ra.best_seq, rb.best_seq) and ra.best_cost == rb.best_cost
        assert ra.num_evaluated == rb.num_evaluated


def test_icem_proposals_join_first_iteration_only_and_draw_no_randomness():
    a, b = _icem(), _icem()
    seen_a, seen_b = [], []
    a.plan(lambda s: seen_a.append(s.clone()) or _cost(s))
    opt = torch.full((2, 5, 2), 0.3)
    opt[1] = 5.0  # clipped into the bounds
    res = b.plan(lambda s: seen_b.append(s.clone()) or _cost(s), proposals=opt)
    assert torch.equal(seen_b[0][: len(seen_a[0])], seen_a[0])  # same samples, then proposals
    assert torch.equal(seen_b[0][len(seen_a[0]) :], torch.stack([opt[0], torch.ones(5, 2)]))
    assert len(seen_b[1]) == len(seen_a[1])
    assert res.best_cost == pytest.approx(0.0)
    assert torch.allclose(res.best_seq, opt[0])
    with pytest.raises(ValueError, match="proposals"):
        _icem().plan(_cost, proposals=torch.zeros(2, 4, 2))


# ----------------------------------------------------------------------------- distillation


def test_build_policy_tiny(tmp_path):
    path = tmp_path / "fetch-policy.pt"
    report = fp.build_policy(
        path,
        scripted_episodes=2,
        expert_episodes=1,
        dagger_rounds=1,
        dagger_episodes=1,
        eval_episodes=2,
        train_steps=5,
        expert=TINY,
        progress=False,
    )
    assert [s["stage"] for s in report["stages"]] == ["bootstrap", "expert", "dagger-1"]
    assert report["stages"][0]["pairs"] == 2 * fp.EPISODE_STEPS
    assert report["stages"][2]["total_pairs"] == (
        report["stages"][1]["pairs"] + report["stages"][2]["pairs"]
    )
    assert report["summary"]["policy_eval_episodes"] == 2
    policy, stored = fp.load_policy(path)
    assert stored["summary"] == report["summary"]
    assert policy.act(np.zeros(25), np.zeros(3)).shape == (4,)


def test_training_and_evaluation_seeds_are_disjoint():
    assert fp._seed(7, 9, 9_999) < fp.EVAL_SEED_BASE
    with pytest.raises(ValueError):
        fp._seed(8, 1, 0)
