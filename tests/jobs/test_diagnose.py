import json

import pytest
import torch

from cli import main
from environments.oracle import OracleModel, OracleRollout
from jobs.diagnose import (
    OracleCheck,
    PlanCheck,
    diagnose_task,
    first_divergence,
    is_model_error,
    verdict,
)
from tasks.base import get_task

SMALL = dict(population=16, iterations=1, elites=4)  # a reduced planner budget: seconds per run
# Shepherd also with a shorter horizon: faster, and the oracle then fails some episodes
BUDGET = {"rrc": SMALL, "shepherd": SMALL | dict(horizon=40)}


# --- the verdict on hand-made records -------------------------------------------------------
def plan_check(t=0, imagined=None, real=None, diverge=None):
    return PlanCheck(
        t=t, planned_cost=1.0, imagined_cost=1.0, real_cost=2.0,
        imagined_success_step=imagined, real_success_step=real,
        diverge_step=diverge, diverge_part=None if diverge is None else "sheep",
        max_abs_diff=0.0 if diverge is None else 1.0,
    )  # fmt: skip


def oracle_check(t=0, success=None, imagined=False, model_cost=1.5):
    return OracleCheck(
        t=t, why="start", oracle_cost=1.0, oracle_success_step=success,
        imagined_success=imagined, model_cost=model_cost, model_best_cost=2.0,
    )  # fmt: skip


MODEL_ERROR = plan_check(t=3, imagined=5, real=None, diverge=2)
PLANNER_ERROR = oracle_check(t=0, success=40, imagined=False)  # the model prefers it (1.5 < 2)
MISJUDGED = oracle_check(t=0, success=40, imagined=False, model_cost=3.0)  # the model does not


@pytest.mark.parametrize(
    ("success", "checks", "oracle", "expected"),
    [
        (True, [MODEL_ERROR], [PLANNER_ERROR], "success"),
        (False, [plan_check(), MODEL_ERROR], [oracle_check()], "model error"),
        (False, [plan_check()], [PLANNER_ERROR], "planner error"),
        (False, [plan_check(), MODEL_ERROR], [PLANNER_ERROR], "both"),
        (False, [plan_check()], [oracle_check()], "unclear"),
        (False, [], [], "unclear"),
        # an imagined success that really fails without diverging observations: not the model
        (False, [plan_check(imagined=5, real=None, diverge=None)], [], "unclear"),
        # diverging only after the imagined success: not the model's fault either
        (False, [plan_check(imagined=5, real=None, diverge=6)], [], "unclear"),
        # the plan really succeeds too: no model error
        (False, [plan_check(imagined=5, real=7, diverge=2)], [], "unclear"),
        # the oracle succeeds, but the model's best also looked like success: no planner error
        (False, [plan_check()], [oracle_check(success=40, imagined=True)], "unclear"),
        # the oracle's real solution is rated worse than the model's failing plan: the model
        (False, [plan_check()], [MISJUDGED], "model error"),
        (False, [plan_check()], [MISJUDGED, PLANNER_ERROR], "both"),
        # equal imagined cost counts as preferring the oracle's plan: the planner
        (False, [plan_check()], [oracle_check(success=40, model_cost=2.0)], "planner error"),
    ],
)
def test_verdict_branches(success, checks, oracle, expected):
    assert verdict(success, checks, oracle) == expected


def test_model_error_needs_divergence_by_the_imagined_success():
    assert is_model_error(plan_check(imagined=5, diverge=5))
    assert not is_model_error(plan_check(imagined=5, diverge=6))
    assert is_model_error(plan_check(imagined=0, diverge=0))


def test_first_divergence_names_step_and_part():
    task = get_task("shepherd")
    real = torch.zeros(6, 7)
    pred = real.clone()
    pred[1, 0] = 0.049  # agent, below the threshold
    pred[3, 0] = 0.051  # agent, above
    pred[3, 3] = 0.3  # sheep, larger: the part named
    assert first_divergence(task, pred, real, 0.05) == (3, "sheep", pytest.approx(0.3))
    assert first_divergence(task, pred, real, 0.5) == (None, None, pytest.approx(0.3))
    pred[0, 6] = float("nan")  # NaN counts as diverged
    step, part, _ = first_divergence(task, pred, real, 0.05)
    assert (step, part) == (0, "wall")


# --- success read from observations ---------------------------------------------------------
def shepherd_obs(agent=(0.5, -0.5), sheep=(0.5, -0.5), cage=(0.5, -0.5)):
    """One observation step ``[1, 1, 7]`` from observation coordinates."""
    return torch.tensor([[[*agent, *sheep, *cage, 0.5]]])


@pytest.mark.parametrize(
    ("obs", "grasp", "expected"),
    [
        (shepherd_obs(sheep=(0.57, -0.5)), -1.0, True),  # 0.14 arena units from the cage
        (shepherd_obs(sheep=(0.58, -0.5)), -1.0, False),  # 0.16 arena units
        (shepherd_obs(sheep=(0.5, -0.36)), -1.0, True),  # 0.14 below
        (shepherd_obs(sheep=(0.5, -0.34)), -1.0, False),  # 0.16
        (shepherd_obs(), 1.0, False),  # the agent holds the cage
        (shepherd_obs(agent=(0.0, -0.5)), 1.0, True),  # grasping, but too far from the cage
        (shepherd_obs(sheep=(0.0, 1.5), cage=(0.0, 1.5)), -1.0, False),  # masked sheep
    ],
)
def test_shepherd_predicts_success(obs, grasp, expected):
    act = torch.tensor([[[0.0, 0.0, grasp]]])
    assert bool(get_task("shepherd").predicts_success(obs, act)[0, 0]) is expected


@pytest.mark.parametrize(("dy", "expected"), [(0.14, True), (0.16, False)])
def test_rrc_predicts_success_within_0_15_of_the_goal(dy, expected):
    obs = torch.tensor([[[0.0, 0.0, 0.5, -0.5 + dy]]])  # robot at goal (2.5, -0.5) + dy
    assert bool(get_task("rrc").predicts_success(obs, torch.zeros(1, 1, 2))[0, 0]) is expected


def test_predicts_success_checks_shapes():
    with pytest.raises(ValueError, match=r"action_seqs must be \[N, H, act_dim=3\]"):
        get_task("shepherd").predicts_success(shepherd_obs(), torch.zeros(1, 1, 2))


# --- whole episodes -------------------------------------------------------------------------
@pytest.mark.parametrize("task_name", ["shepherd", "rrc"])
def test_oracle_imagines_what_really_happens_and_is_never_a_model_error(task_name):
    res = diagnose_task(task_name, "oracle", episodes=2, seed=0, **BUDGET[task_name])
    json.loads(json.dumps(res))
    assert res["kind"] == "diagnose" and res["model"] == "oracle" and res["seeds"] == [0, 1]
    for ep in res["episodes"]:
        assert len(ep["plan_checks"]) == ep["steps"]
        for c in ep["plan_checks"]:
            assert abs(c["imagined_cost"] - c["real_cost"]) <= 1e-6
            assert c["imagined_success_step"] == c["real_success_step"]
            assert c["diverge_step"] is None and c["max_abs_diff"] <= 1e-6
        assert ep["verdict"] in ("success", "planner error", "unclear")
        assert ep["model_error_steps"] == []
        assert (ep["verdict"] == "success") == ep["success"]
        if not ep["success"]:
            start = ep["oracle_checks"][0]
            assert start["t"] == 0 and start["why"] == "start"
            # same budget, same seed, same state: the MPC loop's first plan, exactly
            assert start["oracle_cost"] == pytest.approx(ep["plan_checks"][0]["real_cost"])
            for c in ep["oracle_checks"]:
                assert c["model_cost"] == pytest.approx(c["oracle_cost"])
    if task_name == "shepherd":  # the small budget fails episodes, so the oracle re-plans run
        assert any(ep["oracle_checks"] for ep in res["episodes"])
    summary = res["summary"]
    assert summary["verdicts"]["model error"] == 0 and summary["verdicts"]["both"] == 0
    assert sum(summary["verdicts"].values()) == 2
    assert summary["mean_imagined_cost"] == pytest.approx(summary["mean_real_cost"])


class MisplacedObject:
    """The oracle, except that it imagines one object (Shepherd: the sheep, RRC: the robot)
    where it is not: the sheep inside the cage, the robot on the goal."""

    def __init__(self, env, task_name):
        self.oracle = OracleModel(env)
        self.task_name = task_name

    def observe(self, obs_hist, act_hist):
        return self.oracle.observe(obs_hist, act_hist)

    def rollout(self, o_t, action_seqs, state=None):
        obs = self.oracle.rollout(o_t, action_seqs, state).obs.clone()
        if self.task_name == "shepherd":
            obs[..., 2:4] = obs[..., 4:6]  # the sheep sits in the cage
        else:
            obs[..., 2:4] = obs.new_tensor([0.5, -0.5])  # the robot sits on the goal
        return OracleRollout(obs)


@pytest.mark.parametrize(("task_name", "part"), [("shepherd", "sheep"), ("rrc", "robot")])
def test_a_model_that_misplaces_an_object_is_blamed(task_name, part):
    res = diagnose_task(
        task_name, "misplaced", episodes=2, seed=0,
        make_model=lambda env: MisplacedObject(env, task_name), **BUDGET[task_name],
    )  # fmt: skip
    assert res["model"] == "misplaced"
    for ep in res["episodes"]:
        assert not ep["success"]
        assert ep["verdict"] == "model error"
        assert ep["model_error_steps"]
        first = ep["plan_checks"][ep["model_error_steps"][0]]
        assert first["imagined_success_step"] is not None and first["real_success_step"] is None
        assert first["diverge_part"] == part
        assert first["imagined_cost"] < first["real_cost"]
    assert res["summary"]["verdicts"]["model error"] == 2
    assert res["summary"]["first_divergent_part"].get(part, 0) > 0


def test_rerun_logs_imagined_and_real_best_plans(tmp_path):
    from tests.jobs.test_planning import read_rrd

    rrd = tmp_path / "diag.rrd"
    res = diagnose_task("rrc", "oracle", episodes=1, seed=0, rerun=rrd, **SMALL)
    steps = res["episodes"][0]["steps"]
    ents = read_rrd(rrd)
    for name in ("agent", "robot"):
        assert ents[f"/episode_000/world/plan/best/{name}"] == steps
        assert ents[f"/episode_000/world/plan/real/{name}"] == steps
    for key in ("imagined_cost", "real_cost", "diverge_step"):
        assert ents[f"/episode_000/diagnose/{key}"] == steps


# --- bad input and the command line ---------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "msg"),
    [
        (dict(task_name="chess"), "unknown task 'chess'"),
        (dict(episodes=0), "episodes must be a positive integer, got 0"),
        (dict(model_spec="random"), "got 'random'"),
        (dict(planner="random"), "unknown planner 'random'"),
        (dict(threshold=0.0), "threshold must be > 0, got 0.0"),
        (dict(population=3), r"population \(3\) must be >= the number of elites \(10\)"),
        (dict(model_spec="nope.pt"), "'nope.pt' does not exist"),
    ],
)
def test_bad_settings_raise_naming_the_value(kwargs, msg):
    args = dict(task_name="rrc", model_spec="oracle") | kwargs
    with pytest.raises(ValueError, match=msg):
        diagnose_task(args.pop("task_name"), args.pop("model_spec"), **args)


def test_cli_writes_json_and_prints_summary_and_table(tmp_path, capsys):
    out = tmp_path / "diag.json"
    argv = ["-q", "diagnose", "--task", "rrc", "--model", "oracle", "--episodes", "2"]
    argv += ["--population", "16", "--iterations", "1", "--elites", "4", "--json", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    res = json.loads(out.read_text())
    assert res["schema_version"] == 1 and res["kind"] == "diagnose" and res["task"] == "rrc"
    assert len(res["episodes"]) == 2 and sum(res["summary"]["verdicts"].values()) == 2
    wins = res["summary"]["num_successes"]
    assert f"rrc oracle (icem): {wins}/2 episodes succeeded; failures: model error 0" in printed
    assert "| verdict | episodes | share |" in printed
    assert f"| success | {wins} | {wins / 2:.2f} |" in printed


@pytest.mark.parametrize(
    ("argv", "msg"),
    [
        (["diagnose", "--task", "chess", "--model", "oracle"], "'chess'"),
        (["diagnose", "--task", "rrc", "--model", "oracle", "--episodes", "0"], "got 0"),
        (["diagnose", "--task", "rrc", "--model", "oracle", "--planner", "random"], "'random'"),
    ],
)
def test_cli_rejects_bad_choices_naming_them(argv, msg, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert msg in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "msg"),
    [
        (["diagnose", "--task", "rrc", "--model", "random"], "got 'random'"),
        (["diagnose", "--task", "rrc", "--model", "nope.pt"], "does not exist"),
        (["diagnose", "--task", "rrc", "--model", "oracle", "--threshold", "0"], "got 0.0"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(argv, msg, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert msg in err[-1] and "Traceback" not in "\n".join(err)
