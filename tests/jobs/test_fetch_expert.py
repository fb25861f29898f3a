"""The guided expert (policy-guided iCEM on the ground truth) and the expert as a data source."""

import dataclasses
import hashlib
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch

import environments  # noqa: F401  (registers the env ids)
from environments import fetch_data as fd
from environments import fetch_mlp
from environments.datasets import load_dataset
from environments.fetch import FetchPickAndPlacePOEnv
from jobs import fetch_expert as fx
from jobs.fetch_policy import scripted_action
from planner.icem import ICEM, ICEMConfig

TINY = fx.ExpertConfig(num_samples=8, horizon=4, num_iterations=1, num_elites=2)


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
            return scripted_action(state, goal)
        return np.stack([scripted_action(s, goal) for s in state])


# ------------------------------------------------------------------------------- task cost


def test_task_costs_are_the_fetch_task_cost_summed(monkeypatch):
    import tasks.fetch

    rng = np.random.default_rng(3)
    obs, goal = rng.normal(size=(16, 12, 11)), rng.normal(size=3)
    to_goal = np.linalg.norm(obs[..., 3:6] - goal, axis=-1)
    to_object = np.linalg.norm(obs[..., 6:9], axis=-1)
    costs = fx.task_costs(obs, goal)
    assert costs.shape == (16,) and costs.dtype == np.float64
    np.testing.assert_array_equal(costs, (to_goal + 0.1 * to_object).sum(-1))
    # one definition: the expert reads the task's weight, it keeps no copy of its own
    monkeypatch.setattr(tasks.fetch, "GRIPPER_WEIGHT", 0.5)
    np.testing.assert_array_equal(fx.task_costs(obs, goal), (to_goal + 0.5 * to_object).sum(-1))


# ---------------------------------------------------------------------------- guidance rule


def test_guidance_weight_grows_when_policy_is_nearly_best():
    w = fx.update_guidance_weight(0.05, 1.05, 1.0, tolerance=0.1, factor=2, low=1e-3, high=0.3)
    assert w == pytest.approx(0.1)
    assert fx.update_guidance_weight(0.2, 1.0, 1.0, factor=2, high=0.3) == pytest.approx(0.3)


def test_guidance_weight_shrinks_when_policy_is_much_worse():
    w = fx.update_guidance_weight(0.05, 1.2, 1.0, tolerance=0.1, factor=2, low=1e-3, high=0.3)
    assert w == pytest.approx(0.025)
    assert fx.update_guidance_weight(0.0015, 5.0, 1.0, factor=2, low=1e-3) == pytest.approx(1e-3)
    assert fx.update_guidance_weight(0.05, float("nan"), 1.0, factor=2) == pytest.approx(0.025)


# ------------------------------------------------------------------------------ the expert


def test_guided_expert_proposal_joins_population_and_plan_is_no_worse(env):
    _, info = env.reset(seed=2)
    expert = fx.GuidedExpert(env, ScriptedPolicy(), TINY, seed=0)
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


def test_plain_expert_without_policy(env):
    env.reset(seed=0)
    expert = fx.GuidedExpert(env, None, TINY, seed=0)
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


def test_plan_labels_are_best_mean_and_elite_mean():
    opt = _icem()
    res = opt.plan(_cost)
    labels = fx.plan_labels(res)
    assert set(labels) == set(fx.LABELS)
    np.testing.assert_array_equal(labels["best"], res.action.numpy().astype(np.float32))
    np.testing.assert_allclose(labels["mean"], res.mean[0].clamp(-1, 1).numpy(), atol=1e-6)
    np.testing.assert_allclose(labels["elites"], res.elites[:, 0].mean(0).numpy(), atol=1e-6)
    assert all(v.dtype == np.float32 and v.shape == (2,) for v in labels.values())


# ----------------------------------------------------------------------- as a data source
@pytest.fixture(scope="module")
def expert(tmp_path_factory):
    """(checkpoint of an untrained FetchPolicy, a tiny ExpertConfig: ~1 s per episode).

    The guidance starts weak (1e-3, factor 10) so that random candidates win some plans: then
    the weight, the warm start and the planner's seed each change the episode when not reset
    (each of the three resets left out makes the determinism test below fail).
    """
    ckpt = tmp_path_factory.mktemp("expert") / "policy.pt"
    fetch_mlp.save_policy(fetch_mlp.FetchPolicy(), ckpt)
    tiny = fx.ExpertConfig(
        num_samples=6,
        horizon=4,
        num_iterations=1,
        num_elites=4,
        num_noisy_proposals=1,
        guidance_init=1e-3,
        guidance_min=1e-4,
        guidance_max=1.0,
        guidance_factor=10.0,
    )
    return ckpt, tiny


def test_expert_episode_depends_only_on_its_seed(expert):
    ckpt, tiny = expert
    env = FetchPickAndPlacePOEnv()
    actor = fx.ExpertSource(ckpt, tiny).make_actor(env)
    fast = fd.FastFetchStep(env)
    noise = 0.3 * fd.colored_noise(np.random.default_rng(0))
    first = fd.run_episode(env, fast, actor, 7, noise)
    assert actor.expert.weight != tiny.guidance_init  # the episode moved the guidance weight
    fd.run_episode(env, fast, actor, 8, noise)
    again = fd.run_episode(env, fast, actor, 7, noise)
    # the expert plans from env.unwrapped.mj_data: the fast step must advance that same data
    assert fast.data is env.unwrapped.mj_data
    slow = fd.run_episode(env, None, actor, 7, noise)
    for a, b, c in zip(first, again, slow, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    with pytest.raises(ValueError, match="not the one the expert reads"):
        actor.begin_episode(FetchPickAndPlacePOEnv(), 7)
    env.close()


def test_expert_shard_and_fingerprint(expert):
    ckpt, tiny = expert
    source = fx.ExpertSource(ckpt, tiny)
    assert pickle.loads(pickle.dumps(source)) == source
    digest = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    assert source.fingerprint.startswith(f"expert-v1 sha256:{digest} config:")
    assert '"horizon": 4' in source.fingerprint and '"num_samples": 6' in source.fingerprint
    other = fx.ExpertSource(ckpt, dataclasses.replace(tiny, horizon=5))
    assert other.fingerprint != source.fingerprint
    assert fx.ExpertSource(ckpt).fingerprint == fx.ExpertSource(ckpt, type(tiny)()).fingerprint
    with pytest.raises(ValueError, match="does not exist"):
        _ = fx.ExpertSource(ckpt.with_name("none.pt")).fingerprint
    # through the per-process actor cache: the episode of seed 501 alone and after seed 500
    src = (fd.PolicySource("expert", source),)
    alone = fd.generate_shard(fd.ShardSpec("train", 0, 501, 1, src, (0.25,)))
    after = fd.generate_shard(fd.ShardSpec("train", 0, 500, 2, src, (0.25,)))
    for key in alone:
        if key != "seconds":
            np.testing.assert_array_equal(alone[key][0], after[key][1])


def test_expert_share_in_dataset(tmp_path, expert):
    ckpt, tiny = expert
    assert fx.policy_sources(ckpt) == (fd.source_from_path(ckpt),)  # share 0: as before
    assert [s.name for s in fx.policy_sources(ckpt, 1.0)] == ["expert"]
    with pytest.raises(ValueError, match="expert_share"):
        fx.policy_sources(ckpt, 1.5)
    sources = fx.policy_sources(ckpt, expert_share=0.5, expert=tiny)
    assert [(s.name, s.weight) for s in sources] == [("distilled", 0.5), ("expert", 0.5)]
    config = fd.FetchDataConfig(
        dataset="diverse", sources=sources, sizes=(3, 1, 1), shard_episodes=3, seed=1
    )
    fd.generate_fetch_dataset(config, tmp_path / "e")
    meta, splits = load_dataset(tmp_path / "e")
    assert meta["policy"] == "distilled+expert"
    assert meta["sources"][1]["name"] == "expert" and meta["sources"][1]["weight"] == 0.5
    assert meta["sources"][1]["fingerprint"].startswith("expert-v1 sha256:")
    assert '"horizon": 4' in meta["sources"][1]["fingerprint"]
    data = splits["train"]
    stats = meta["statistics"]["train"]
    assert set(stats["source_share"]) == {"distilled", "expert"}
    assert stats["source_share"]["expert"] == (data["source"] == 1).mean()
    i = int(np.argmax(data["source"] == 1))
    assert data["source"][i] == 1  # an expert episode, which replays exactly through env.step
    np.testing.assert_array_equal(fd.replay(data, i).astype(np.float32), data["obs"][i])
