"""The Fetch data-policy job: scripted bootstrap, expert episodes, distillation, selection."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch

import environments  # noqa: F401  (registers the env ids)
from environments import fetch, fetch_mlp
from jobs import fetch_expert as fx
from jobs import fetch_policy as fp
from tests.jobs.test_fetch_expert import TINY, ScriptedPolicy


@pytest.fixture(scope="module")
def env():
    e = gym.make("FetchPickAndPlacePO-v0").unwrapped
    yield e
    e.close()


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


# ------------------------------------------------------------------------------ the expert


def test_guided_expert_with_a_perfect_policy_succeeds(env):
    expert = fx.GuidedExpert(env, ScriptedPolicy(), TINY, seed=0)
    ep = fp.expert_episode(env, expert, 3, execute="expert")
    assert ep["success"]
    assert ep["states"].shape == (len(ep["actions"]), 25) and ep["goals"].shape[1] == 3
    assert np.all(np.abs(ep["actions"]) <= 1)


# ----------------------------------------------------------------------------- distillation


def test_build_policy_tiny(tmp_path):
    path = tmp_path / "fetch-policy.pt"
    pairs = tmp_path / "pairs.npz"
    config = fp.FetchPolicyConfig(
        out=path,
        scripted_episodes=2,
        expert_episodes=1,
        dagger_rounds=1,
        dagger_episodes=1,
        val_episodes=2,
        test_episodes=2,
        train_steps=5,
        expert=TINY,
        pairs_path=pairs,
        progress=False,
    )
    with pytest.raises(ValueError, match="label"):
        fp.build_fetch_policy(dataclasses.replace(config, label="median"))
    report = fp.build_fetch_policy(config)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fetch-policy.pt", "pairs.npz"]
    assert [s["stage"] for s in report["stages"]] == ["bootstrap", "expert", "dagger-1"]
    assert report["stages"][0]["pairs"] == 2 * fp.EPISODE_STEPS
    boot = report["stages"][0]["pairs"]
    assert report["stages"][2]["total_pairs"] == (
        boot + report["stages"][1]["pairs"] + report["stages"][2]["pairs"]
    )
    summary = report["summary"]
    assert summary["policy_eval_episodes"] == 2
    assert summary["selected_stage"] in ("expert", "dagger-1")
    assert summary["val_seeds"] == f"{fp.VAL_SEED_BASE}..{fp.VAL_SEED_BASE + 1}"
    assert summary["test_seeds"] == f"{fp.TEST_SEED_BASE}..{fp.TEST_SEED_BASE + 1}"
    policy, stored = fetch_mlp.load_policy(path)
    assert stored["summary"] == summary
    assert policy.act(np.zeros(25), np.zeros(3)).shape == (4,)
    with np.load(pairs) as z:
        n = report["stages"][1]["pairs"] + report["stages"][2]["pairs"]
        assert len(z["boot_states"]) == boot and len(z["states"]) == n
        assert set(np.unique(z["stage"])) == {1, 2}
        for k in fx.LABELS:
            assert z[f"label_{k}"].shape == (n, 4)


def test_training_and_evaluation_seeds_are_disjoint():
    assert fp._seed(7, 9, 9_999) < fp.EVAL_SEED_BASE
    assert fp.EVAL_SEED_BASE == fp.VAL_SEED_BASE
    assert fp.VAL_SEED_BASE + 50_000 <= fp.TEST_SEED_BASE  # 50k validation seeds before test
    with pytest.raises(ValueError):
        fp._seed(8, 1, 0)


# ------------------------------------------------------------------------ new rules


def _stage(name, any_, end, clean):
    return {"stage": name, "val": {"success_any": any_, "success_end": end, "clean_grasp": clean}}


def test_select_stage_best_validation_planner_stage():
    stages = [
        _stage("bootstrap", 48, 48, 20),  # never selected, even when it is the best
        _stage("expert", 35, 32, 10),
        _stage("dagger-1", 40, 30, 5),
        _stage("dagger-2", 40, 31, 4),
        _stage("dagger-3", 19, 12, 30),
    ]
    assert fp.select_stage(stages) == 3  # success_any, then success_end
    stages[2] = _stage("dagger-1", 40, 31, 9)
    assert fp.select_stage(stages) == 2  # then clean_grasp
    stages[3] = _stage("dagger-2", 40, 31, 9)
    assert fp.select_stage(stages) == 3  # full tie: the later stage
    with pytest.raises(ValueError):
        fp.select_stage(stages[:1])


def test_expert_episode_records_every_label(env):
    expert = fx.GuidedExpert(env, ScriptedPolicy(), TINY, seed=0)
    ep = fp.expert_episode(env, expert, 3, execute="expert", label="elites")
    assert set(ep["labels"]) == set(fx.LABELS)
    np.testing.assert_array_equal(ep["actions"], ep["labels"]["elites"])
    assert all(v.shape == ep["actions"].shape for v in ep["labels"].values())
    with pytest.raises(ValueError, match="label"):
        fp.expert_episode(env, expert, 3, execute="expert", label="median")


def test_aggregate_weights_bootstrap_pairs():
    def part(n, v):
        return {
            "states": np.full((n, 25), v, np.float32),
            "goals": np.zeros((n, 3), np.float32),
            "actions": np.full((n, 4), v, np.float32),
        }

    boot, ex = part(10, 0.0), [part(3, 1.0), part(2, 1.0)]
    agg = fp.aggregate(boot, ex, 0.5)
    assert len(agg["states"]) == 15
    np.testing.assert_allclose(agg["weight"][:10].sum(), 0.5 * agg["weight"][10:].sum())
    dropped = fp.aggregate(boot, ex, 0.0)
    assert len(dropped["states"]) == 5 and np.all(dropped["actions"] == 1)
    # weighted sampling: with the bootstrap at weight 0.5 a third of the draws are bootstrap
    pol = fetch_mlp.FetchPolicy(hidden=(4,))
    g = torch.Generator().manual_seed(0)
    idx = torch.multinomial(torch.as_tensor(agg["weight"]), 30_000, replacement=True, generator=g)
    assert abs(float((idx < 10).float().mean()) - 1 / 3) < 0.02
    assert np.isfinite(fp.train_bc(pol, agg, steps=3, batch_size=8))


def test_clean_first_grasp_rules():
    t = 12
    states = np.zeros((t + 1, 25))
    contacts = np.zeros((t + 1, 2), bool)
    assert fp.clean_first_grasp(states, contacts) == (False, False)
    contacts[5:] = True
    states[6:, 5] = 0.05  # lifted right after the contact onset, unmoved before it
    assert fp.clean_first_grasp(states, contacts) == (True, True)
    pushed = states.copy()
    pushed[2:5, 3] = 0.01  # pushed 1 cm before the grasp
    assert fp.clean_first_grasp(pushed, contacts) == (True, False)
