"""Planning with the fast tanh (``gatelord plan --fast-tanh``, ``PlanJob.fast_tanh``, diagnose):
recorded in the results, its own default label, refused where it does not apply, and planning
as well as the exact tanh within the noise of a few episodes."""

import json
from pathlib import Path

import pytest
import torch

from cli import main
from jobs.diagnose import diagnose_task
from jobs.planning import PlanJob, default_label, plan, plan_task, use_fast_tanh
from world_models import build_model, default_model_config

RRC = str(Path(__file__).resolve().parents[2] / "checkpoints" / "rrc-gatelord.pt")
BUDGET = dict(population=64, iterations=2)


def test_rrc_plans_with_fast_tanh_as_with_the_exact_tanh(tmp_path):
    exact = plan_task("rrc", RRC, episodes=4, seed=100, **BUDGET)
    out = tmp_path / "fast.json"
    argv = ["-q", "plan", "--task", "rrc", "--model", RRC, "--episodes", "4", "--seed", "100",
            "--population", "64", "--iterations", "2", "--fast-tanh", "--json", str(out)]
    assert main(argv) == 0
    fast = json.loads(out.read_text())
    assert "fast_tanh" not in exact and exact["label"] == "gatelord"
    assert fast["fast_tanh"] is True and fast["label"] == "gatelord-fasttanh"
    assert fast["planner_config"] == exact["planner_config"]
    assert fast["seeds"] == exact["seeds"]
    # other numbers, the same planning: successes within the noise of 4 episodes
    assert abs(fast["num_successes"] - exact["num_successes"]) <= 2
    assert fast["num_successes"] >= 1
    # the job's field is the command line's flag
    job = plan(PlanJob(task="rrc", model=RRC, episodes=1, seed=100, fast_tanh=True, **BUDGET))
    assert job["fast_tanh"] is True
    first = {k: v for k, v in job["episodes"][0].items() if k != "ms_per_step"}
    assert first == {k: v for k, v in fast["episodes"][0].items() if k != "ms_per_step"}


def test_diagnose_records_fast_tanh():
    res = diagnose_task("rrc", RRC, episodes=1, seed=100, population=16, iterations=1,
                        elites=4, fast_tanh=True)
    assert res["fast_tanh"] is True and res["model"] == "gatelord"
    assert res["summary"]["num_episodes"] == 1 and len(res["episodes"]) == 1


def test_fast_tanh_is_refused_where_it_does_not_apply():
    with pytest.raises(ValueError, match="applies to a checkpoint model, not to 'oracle'"):
        plan_task("rrc", "oracle", episodes=1, fast_tanh=True)
    torch.manual_seed(0)
    crnn = build_model(default_model_config("rrc", "crnn"))
    with pytest.raises(ValueError, match="no fused rollout for model_type 'crnn'"):
        use_fast_tanh(crnn, {})
    assert crnn.fast_tanh is False
    info = {"model": "gatelord"}
    gatelord = build_model(default_model_config("rrc", "gatelord"))
    use_fast_tanh(gatelord, info)
    assert gatelord.fast_tanh is True and info == {"model": "gatelord", "fast_tanh": True}


def test_default_label_tells_fast_tanh_runs_apart():
    ens = {"model": "gatelord", "ensemble": {"members": 5}}
    assert default_label({"model": "lstm", "fast_tanh": True}, "mean") == "lstm-fasttanh"
    assert default_label({**ens, "fast_tanh": True}, "pessimistic") == (
        "gatelord-ens5-pessimistic-fasttanh")
    assert default_label(ens, "mean") == "gatelord-ens5"
