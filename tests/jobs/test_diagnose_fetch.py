"""``gatelord diagnose`` on Fetch Pick&Place: MuJoCo states, the goal bound per episode."""

import json

import pytest
import torch

from cli import main
from environments.fetch import FetchRollout
from environments.oracle import make_oracle
from jobs.diagnose import diagnose_task
from jobs.planning import plan_task

# a reduced budget (iCEM, 8 candidates, 1 iteration, horizon 5): about 5 s for two episodes
SMALL = dict(population=8, iterations=1, horizon=5, elites=4)
SMALL_ARGS = ["--population", "8", "--iterations", "1", "--horizon", "5", "--elites", "4"]


@pytest.fixture(scope="module")
def oracle_run(tmp_path_factory):
    """Two oracle episodes (seeds 0, 1) through the command line, as JSON."""
    out = tmp_path_factory.mktemp("diag") / "fetch.json"
    argv = ["-q", "diagnose", "--task", "fetch", "--model", "oracle", "--episodes", "2"]
    assert main([*argv, *SMALL_ARGS, "--json", str(out)]) == 0
    return json.loads(out.read_text())


def test_oracle_imagines_exactly_what_really_happens(oracle_run, capsys):
    res = oracle_run
    assert res["task"] == "fetch" and res["model"] == "oracle" and res["seeds"] == [0, 1]
    assert res["planner_config"] == {
        "horizon": 5, "num_samples": 8, "num_iterations": 1, "num_elites": 4
    }  # fmt: skip
    for ep in res["episodes"]:
        assert len(ep["plan_checks"]) == ep["steps"]
        for c in ep["plan_checks"]:
            # the same MuJoCo data, the same step function: bit-identical observations
            assert c["imagined_cost"] == c["real_cost"]
            assert c["imagined_success_step"] == c["real_success_step"]
            assert c["diverge_step"] is None and c["max_abs_diff"] == 0.0
        assert ep["verdict"] in ("success", "planner error", "unclear")
        assert ep["model_error_steps"] == [] and ep["misjudged_steps"] == []
        assert (ep["verdict"] == "success") == ep["success"]
        if ep["success"]:  # the last step's plan really reaches the goal at its first step
            assert ep["plan_checks"][-1]["real_success_step"] == 0
        else:
            start = ep["oracle_checks"][0]
            assert start["t"] == 0 and start["why"] == "start"
            # same budget, same seed, same state: the MPC loop's first plan, exactly
            assert start["oracle_cost"] == ep["plan_checks"][0]["real_cost"]
            for c in ep["oracle_checks"]:
                assert c["model_cost"] == c["oracle_cost"]
    assert any(not ep["success"] for ep in res["episodes"])  # the oracle re-plans ran
    summary = res["summary"]
    assert summary["verdicts"]["model error"] == 0 and summary["verdicts"]["both"] == 0
    assert sum(summary["verdicts"].values()) == 2
    assert summary["mean_imagined_cost"] == summary["mean_real_cost"]
    assert summary["steps_diverging"] == 0.0


def test_diagnose_runs_the_episodes_that_plan_runs(oracle_run):
    planned = plan_task("fetch", "oracle", episodes=2, seed=0, **SMALL)
    assert planned["planner_config"] == oracle_run["planner_config"]
    for ep, ref in zip(oracle_run["episodes"], planned["episodes"], strict=True):
        for key in ("seed", "success", "steps", "ended_by"):
            assert ep[key] == ref[key], key
        assert ep["costs"] == ref["costs"]
        assert ep["final_info"]["goal"] == ref["final_info"]["goal"]


class ObjectAtTheGoal:
    """The Fetch oracle, except that it imagines the object on the goal: an imagined success
    at every step, which the real object never reaches."""

    def __init__(self, env):
        self.env = env
        self.oracle = make_oracle(env)

    def observe(self, obs_hist, act_hist):
        return self.oracle.observe(obs_hist, act_hist)

    def rollout(self, o_t, action_seqs, state=None):
        obs = self.oracle.rollout(o_t, action_seqs, state).obs.clone()
        obs[..., 3:6] = torch.as_tensor(self.env.unwrapped.goal, dtype=obs.dtype)
        return FetchRollout(obs)


def test_a_model_that_imagines_the_object_on_the_goal_is_blamed():
    res = diagnose_task(
        "fetch", "object-at-goal", episodes=1, seed=0, make_model=ObjectAtTheGoal, **SMALL
    )
    assert res["model"] == "object-at-goal"
    for ep in res["episodes"]:
        assert not ep["success"]
        assert ep["verdict"] == "model error"
        assert ep["model_error_steps"] == list(range(ep["steps"]))  # every step misleads
        first = ep["plan_checks"][0]
        assert first["imagined_success_step"] == 0 and first["real_success_step"] is None
        assert first["diverge_step"] == 0 and first["diverge_part"] == "object"
        assert first["imagined_cost"] < first["real_cost"]
    assert res["summary"]["verdicts"]["model error"] == 1
    assert res["summary"]["model_error_kinds"]["optimistic"] == 1
    assert res["summary"]["first_divergent_part"] == {"object": ep["steps"]}


class StandStill:
    """A cheap wrong model: it predicts that nothing moves."""

    def observe(self, obs_hist, act_hist):
        return None

    def rollout(self, o_t, action_seqs, state=None):
        n, h, _ = action_seqs.shape
        return FetchRollout(o_t.to(torch.float32).expand(n, h, -1).clone())


def test_the_task_budget_applies_under_the_options():
    """Fetch's ``planner_defaults`` (40 candidates, 3 iterations) as in ``gatelord plan``."""
    res = diagnose_task("fetch", "still", episodes=1, seed=0, horizon=3,
                        make_model=lambda env: StandStill())  # fmt: skip
    assert res["planner_config"] == {"horizon": 3, "num_samples": 40, "num_iterations": 3}
    ep = res["episodes"][0]
    assert not ep["success"] and len(ep["oracle_checks"]) >= 1
    # the model predicts no motion: it never imagines a success, and the plans diverge
    assert all(c["imagined_success_step"] is None for c in ep["plan_checks"])
    assert ep["verdict"] != "success"


def test_rerun_draws_imagined_and_real_plans_in_3d(tmp_path):
    import rerun.chunk as rc

    rrd = tmp_path / "diag.rrd"
    res = diagnose_task("fetch", "oracle", episodes=1, seed=0, rerun=rrd,
                        population=4, iterations=1, horizon=3, elites=2)  # fmt: skip
    steps = res["episodes"][0]["steps"]
    rows, columns = {}, {}
    for chunk in rc.RrdReader(str(rrd)).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        columns.setdefault(chunk.entity_path, set()).update(chunk.to_record_batch().schema.names)
    root = "/episode_000"
    for name in ("gripper", "object"):
        for kind in ("best", "real"):
            assert rows[f"{root}/world/plan/{kind}/{name}"] == steps
            assert "LineStrips3D:strips" in columns[f"{root}/world/plan/{kind}/{name}"]
    for key in ("imagined_cost", "real_cost", "diverge_step"):
        assert rows[f"{root}/diagnose/{key}"] == steps
    assert "Points3D:positions" in columns[f"{root}/world/scene/goal"]
