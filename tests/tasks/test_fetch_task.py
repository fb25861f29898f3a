"""The Fetch planning task: goal bound per episode, cost on predicted observations."""

import numpy as np
import pytest
import torch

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
