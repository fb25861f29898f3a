import pytest
import torch

from core.worlds import get_world, planning_world_names
from tasks import get_task, register_task, task_names


def test_registry_lists_valid_choices():
    assert task_names() == ("fetch", "rrc", "shepherd")
    expected = "unknown task 'chess'; choose one of fetch, rrc, shepherd"
    with pytest.raises(ValueError, match=expected):
        get_task("chess")


def test_planning_tasks_are_the_planning_worlds_of_the_world_registry():
    assert sorted(planning_world_names()) == list(task_names())
    for name in task_names():
        task, world = get_task(name), get_world(name)
        assert (task.name, task.env_id) == (world.name, world.env_id)
        assert (task.obs_dim, task.act_dim) == (world.obs_dim, world.act_dim)
    with pytest.raises(ValueError, match="'billiard' is not a planning world"):
        register_task("billiard", lambda: get_task("rrc"))
    assert "billiard" not in task_names()


def test_rrc_cost_is_summed_robot_goal_distance():
    task = get_task("rrc")
    pred = torch.zeros(2, 3, 4)
    pred[0, :, 2:] = torch.tensor([0.5, -0.5])  # at the goal
    pred[1, :, 2:] = torch.tensor([0.5 - 0.3, -0.5 + 0.4])  # 0.5 away
    torch.testing.assert_close(task.cost(pred), torch.tensor([0.0, 1.5]))
    assert (task.horizon, task.episode_steps) == (50, 50)


def test_shepherd_cost_clips_and_penalises_sheep_above_gate_or_masked():
    task = get_task("shepherd")
    pred = torch.zeros(4, 1, 7)
    pred[0, 0, 2:6] = torch.tensor([0.5, -0.5, 0.5, -0.8])  # released, 0.3 from the cage
    pred[1, 0, 2:6] = torch.tensor([0.0, 1.5, 0.5, -0.8])  # masked: 2 + dist > 2 -> clipped
    pred[2, 0, 2:6] = torch.tensor([0.5, 0.1, 0.5, 0.0])  # above the gate, 0.1 away -> 2
    pred[3, 0, 2:6] = torch.tensor([0.5, -0.5, 0.5, -0.5])  # in the cage
    torch.testing.assert_close(task.cost(pred), torch.tensor([0.3, 2.0, 2.0, 0.0]))
    with pytest.raises(ValueError, match=r"\[N, H, obs_dim=7\]"):
        task.cost(torch.zeros(2, 3, 4))


def test_planning_envs_use_scaled_radii_and_limits():
    rrc_env = get_task("rrc").make_env()
    assert rrc_env.unwrapped.control_radius == pytest.approx(0.15)
    assert rrc_env.unwrapped.goal_radius == pytest.approx(0.15)
    shp = get_task("shepherd").make_env()
    assert shp.unwrapped.lever_radius == pytest.approx(0.3)
    assert shp.unwrapped.cage_radius == pytest.approx(0.15)
    _, info = shp.reset(seed=0)
    assert info["cage_carried"]
    for _ in range(60):
        *_, trunc, _ = shp.step(shp.action_space.sample())
    assert trunc
    assert get_task("shepherd").success({"caught": True})
