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
    pairs = tmp_path / "pairs.npz"
    report = fp.build_policy(
        path,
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
    policy, stored = fp.load_policy(path)
    assert stored["summary"] == summary
    assert policy.act(np.zeros(25), np.zeros(3)).shape == (4,)
    with np.load(pairs) as z:
        n = report["stages"][1]["pairs"] + report["stages"][2]["pairs"]
        assert len(z["boot_states"]) == boot and len(z["states"]) == n
        assert set(np.unique(z["stage"])) == {1, 2}
        for k in fp.LABELS:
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


def test_plan_labels_are_best_mean_and_elite_mean():
    opt = _icem()
    res = opt.plan(_cost)
    labels = fp.plan_labels(res)
    assert set(labels) == set(fp.LABELS)
    np.testing.assert_array_equal(labels["best"], res.action.numpy().astype(np.float32))
    np.testing.assert_allclose(labels["mean"], res.mean[0].clamp(-1, 1).numpy(), atol=1e-6)
    np.testing.assert_allclose(labels["elites"], res.elites[:, 0].mean(0).numpy(), atol=1e-6)
    assert all(v.dtype == np.float32 and v.shape == (2,) for v in labels.values())


def test_expert_episode_records_every_label(env):
    expert = fp.GuidedExpert(env, ScriptedPolicy(), TINY, seed=0)
    ep = fp.expert_episode(env, expert, 3, execute="expert", label="elites")
    assert set(ep["labels"]) == set(fp.LABELS)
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
    pol = fp.FetchPolicy(hidden=(4,))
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
