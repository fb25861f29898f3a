import json

import numpy as np
import pytest

from core.files import write_json
from jobs.planning import plan_task


def read_rrd(path):
    import rerun.chunk as rc

    entities = {}
    for chunk in rc.RrdReader(str(path)).stream():
        entities.setdefault(chunk.entity_path, 0)
        entities[chunk.entity_path] += chunk.num_rows
    return entities


def test_oracle_plans_rrc_and_logs_rerun(tmp_path):
    rrd = tmp_path / "ep.rrd"
    res = plan_task("rrc", "oracle", episodes=2, seed=0, population=64, rerun=rrd)
    assert res["task"] == "rrc" and res["model"] == "oracle" and res["num_episodes"] == 2
    assert res["success_rate"] == 1.0  # the oracle reaches the goal
    lo, hi = res["success_ci95"]
    assert lo < 1.0 <= hi
    assert res["ms_per_step"] > 0
    json.loads(json.dumps(res))
    ents = read_rrd(rrd)
    steps = res["episodes"][0]["steps"]
    for name in ("agent", "robot"):
        assert ents[f"/episode_000/world/true/{name}"] == steps + 1
        assert ents[f"/episode_000/world/plan/best/{name}"] == steps
        assert f"/episode_000/world/plan/elites/{name}" in ents
    for name in ("computer", "goal", "agent_room", "robot_room"):
        assert f"/episode_000/world/scene/{name}" in ents
    assert ents["/episode_000/plan/best_cost"] == steps
    assert ents["/episode_000/env/controlled"] == steps
    assert "/episode_001/world/true/robot" in ents


def test_random_baseline_and_json(tmp_path):
    res = plan_task("shepherd", "random", episodes=2, seed=1)
    assert res["planner"] == "random" and res["model"] == "random"
    assert all(e["steps"] == 60 or e["success"] for e in res["episodes"])
    path = write_json(tmp_path / "r.json", res)
    assert json.loads(path.read_text())["success_rate"] == res["success_rate"]


@pytest.mark.parametrize(
    "kwargs,msg",
    [
        (dict(horizon=1), "horizon must be >= 2"),
        (dict(population=5), r"population \(5\) must be >= the number of elites \(10\)"),
        (dict(episodes=0), "episodes must be a positive integer"),
        (
            dict(planner="mppi"),
            "unknown planner 'mppi'; choose one of cem, icem, random, random_shooting",
        ),
    ],
)
def test_bad_settings_are_refused_before_work(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        plan_task("rrc", "oracle", **kwargs)


def test_unknown_task_and_missing_model():
    with pytest.raises(ValueError, match="choose one of fetch, rrc, shepherd"):
        plan_task("chess", "oracle")
    with pytest.raises(ValueError, match="does not exist"):
        plan_task("rrc", "no/such/file.pt")


def test_shepherd_positions_mask_the_hidden_sheep():
    from tasks import get_task

    obs = np.array([[0.0, -0.5, 0.0, 1.5, 0.5, -0.5, 0.4]], np.float32)
    pos = get_task("shepherd").visuals.positions(obs)
    assert np.isnan(pos["sheep"]).all()
    np.testing.assert_allclose(pos["cage"], [[2.0, -0.5]])
