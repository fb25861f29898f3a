"""The Fetch planning task: goal bound per episode, cost on predicted observations."""

import numpy as np
import pytest
import torch

from environments import fetch
from jobs.planning import plan_task
from tasks import get_task
from tasks.fetch import GRIPPER_WEIGHT


def _obs(gripper, obj):
    gripper, obj = np.asarray(gripper, float), np.asarray(obj, float)
    return np.concatenate([gripper, obj, obj - gripper, [0.02, 0.02]])


def test_spec_numbers():
    task = get_task("fetch")
    assert (task.horizon, task.episode_steps, task.obs_dim, task.act_dim) == (30, 50, 11, 4)
    assert task.planner_defaults == {"num_samples": 40, "num_iterations": 3}
    assert task.success_key == "is_success"
    assert GRIPPER_WEIGHT == 0.1


def test_cost_hand_computed_after_binding_the_goal():
    task = get_task("fetch")
    with pytest.raises(ValueError, match="goal"):
        task.cost(torch.zeros(1, 2, 11))
    bound = task.for_episode({"goal": np.array([1.0, 1.0, 1.3])})
    # object 0.3 below the goal, gripper 0.5 from the object: 0.3 + 0.1 * 0.5 per step
    o1 = _obs([1.3, 1.4, 1.0], [1.0, 1.0, 1.0])
    o2 = _obs([1.0, 1.0, 1.3], [1.0, 1.0, 1.3])  # at the goal, held: cost 0
    pred = torch.tensor(np.stack([o1, o2])[None], dtype=torch.float32)
    torch.testing.assert_close(bound.step_cost(pred), torch.tensor([[0.35, 0.0]]))
    torch.testing.assert_close(bound.cost(pred), torch.tensor([0.35]))
    with pytest.raises(ValueError, match="goal"):
        task.for_episode({})
    assert get_task("rrc").for_episode({}) is not None  # fixed-goal tasks ignore the info


def test_plan_fetch_oracle_uses_task_budget_and_overrides(tmp_path):
    res = plan_task("fetch", "oracle", episodes=1, population=6, horizon=3, iterations=1,
                    elites=3, seed=5)  # fmt: skip
    assert res["planner_config"] == {
        "horizon": 3, "num_samples": 6, "num_iterations": 1, "num_elites": 3
    }  # fmt: skip
    ep = res["episodes"][0]
    assert 1 <= ep["steps"] <= 50 and res["task"] == "fetch"
    assert {"goal", "state", "grasped"} <= set(ep["final_info"])


def test_rerun_recording_is_3d(tmp_path):
    import rerun.chunk as rc

    rrd = tmp_path / "fetch.rrd"
    plan_task("fetch", "oracle", episodes=1, population=4, horizon=3, iterations=1, elites=2,
              seed=1, rerun=rrd)  # fmt: skip
    columns = {}
    for chunk in rc.RrdReader(str(rrd)).stream():
        columns.setdefault(chunk.entity_path, set()).update(chunk.to_record_batch().schema.names)
    root = "/episode_000/world"
    for name in ("gripper", "object"):
        assert "Points3D:positions" in columns[f"{root}/true/{name}"]
        assert "LineStrips3D:strips" in columns[f"{root}/plan/best/{name}"]
    assert "Points3D:positions" in columns[f"{root}/scene/goal"]
    assert "Boxes3D:half_sizes" in columns[f"{root}/scene/table"]


# --- success on observations and simulator states (gatelord diagnose) ----------------------
def _success(task, obj, goal):
    obs = torch.tensor(_obs([1.3, 0.75, 0.6], obj)[None, None])  # float64 [1, 1, 11]
    bound = task.for_episode({"goal": np.asarray(goal, dtype=np.float64)})
    return bool(bound.predicts_success(obs, torch.zeros(1, 1, 4))[0, 0])


def test_goal_success_is_strictly_within_0_05_as_the_env():
    """The env's ``_is_success`` is ``goal_distance < distance_threshold`` (0.05): pinned here
    on the same numbers for both, an object exactly 0.05 m away is no success."""
    import gymnasium as gym

    task = get_task("fetch")
    inner = gym.make("FetchPickAndPlacePO-v0").unwrapped._inner
    assert inner.distance_threshold == fetch.SUCCESS_DISTANCE == 0.05

    def env_says(obj, goal):
        return bool(inner._is_success(np.asarray(obj, float), np.asarray(goal, float)))

    zero = [0.0, 0.0, 0.0]
    just_in, just_out = np.nextafter(0.05, 0.0), np.nextafter(0.05, 1.0)
    cases = [([0.05, 0, 0], False), ([0, 0, -0.05], False), ([just_in, 0, 0], True),
             ([0, just_out, 0], False), ([0.03, 0.0399, 0.0], True), ([0.03, 0.0401, 0], False),
             (zero, True)]  # fmt: skip
    for obj, expected in cases:
        assert env_says(obj, zero) is expected, obj
        assert _success(task, obj, zero) is expected, obj
    # a realistic goal: the two agree for distances a few ulps around 0.05, either way
    goal = np.array([1.3, 0.75, 0.55])
    below = above = goal[2] + 0.05
    zs = []
    for _ in range(4):
        below, above = np.nextafter(below, 0.0), np.nextafter(above, 2.0)
        zs += [below, above]
    answers = set()
    for z in zs:
        o = [goal[0], goal[1], z]
        answers.add(env_says(o, goal))
        assert _success(task, o, goal) is env_says(o, goal), z
    assert answers == {True, False}  # the boundary lies among them
    # the unbound task has no goal to succeed at
    with pytest.raises(ValueError, match="for_episode"):
        task.predicts_success(torch.zeros(1, 1, 11), torch.zeros(1, 1, 4))
    with pytest.raises(ValueError, match="for_episode"):
        task.true_success(None, None)


def test_for_episode_binds_success_hand_computed():
    task = get_task("fetch")
    bound = task.for_episode({"goal": np.array([1.0, 1.0, 1.3])})
    assert bound.goal_success is task.goal_success and task.obs_success is None
    # object 0.04 and 0.06 below the goal, then on it (float32 predictions)
    objs = [[1.0, 1.0, 1.26], [1.0, 1.0, 1.24], [1.0, 1.0, 1.3]]
    pred = torch.tensor(np.stack([_obs([1.2, 1.0, 1.3], o) for o in objs])[None]).float()
    hits = bound.predicts_success(pred, torch.zeros(1, 3, 4))
    assert hits.tolist() == [[True, False, True]]
    other = task.for_episode({"goal": np.array([1.0, 1.0, 1.24])})  # a second episode's goal
    # 0.02 m, 0 m and 0.06 m from it
    assert other.predicts_success(pred, torch.zeros(1, 3, 4)).tolist() == [[True, True, False]]


def test_true_success_reads_the_simulator_state_as_the_env_info():
    import gymnasium as gym

    task = get_task("fetch")
    env = gym.make("FetchPickAndPlacePO-v0")
    sim = env.unwrapped.simulator()
    seen = set()
    for seed in (0, 1, 2, 78, 84):  # 78 and 84 put the goal next to the object: success at t = 0
        _, info = env.reset(seed=seed)
        bound = task.for_episode(info)
        state = env.unwrapped.get_state()
        ok = bound.true_success(sim, state)
        assert ok.shape == (1,) and ok.dtype == torch.bool
        assert bool(ok[0]) is info["is_success"], seed
        seen.add(info["is_success"])
        if seed < 3:  # and along a few random steps, batched states too
            rng = np.random.default_rng(seed)
            for a in rng.uniform(-1, 1, (10, 4)).astype(np.float32):
                state = sim.step(state, torch.from_numpy(a)[None])
                info = env.step(a)[4]
                assert bool(bound.true_success(sim, state)[0]) is info["is_success"]
            two = sim.step(state, torch.zeros(2, 4))
            assert bound.true_success(sim, two).shape == (2,)
    assert seen == {True, False}
    # the object's own position as the goal: success; 0.05 m above it: not
    state = env.unwrapped.get_state()
    obj = fetch.observe(state, env.unwrapped.ids)[3:6]
    assert bool(task.for_episode({"goal": obj}).true_success(sim, state)[0])
    assert not bool(task.for_episode({"goal": obj + [0, 0, 0.05]}).true_success(sim, state)[0])
    env.close()


def test_cost_numpy_path_is_the_expert_float64_formula():
    """The numpy path (the data expert's) is bit-identical to the formula it replaced."""
    from tasks.fetch import goal_cost

    rng = np.random.default_rng(0)
    for _ in range(50):
        n, h = rng.integers(1, 40, size=2)
        scale = 10.0 ** rng.uniform(-3, 1)
        obs, goal = rng.normal(size=(n, h, 11)) * scale, rng.normal(size=3) * scale
        # the expert's former numpy copy of the cost, with its own weight 0.1
        to_goal = np.linalg.norm(obs[..., 3:6] - goal, axis=-1)
        to_object = np.linalg.norm(obs[..., 6:9], axis=-1)
        cost = goal_cost(obs, goal)
        assert isinstance(cost, np.ndarray) and cost.dtype == np.float64
        np.testing.assert_array_equal(cost, to_goal + 0.1 * to_object)
        # the torch path (the planning task's) agrees to rounding
        torch_cost = goal_cost(torch.from_numpy(obs), torch.from_numpy(goal))
        np.testing.assert_allclose(cost, torch_cost.numpy(), rtol=1e-14, atol=0)
