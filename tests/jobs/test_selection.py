"""Selection for planning (jobs.selection): real RRC runs at toy sizes with a tiny iCEM budget."""

import json
from pathlib import Path

import pytest
import torch

from cli import main
from core.seeds import env_seeds, seed_range
from jobs.cell import cell_dir, read_record, run_cell
from jobs.grid import SweepError
from jobs.planning import plan_task
from jobs.selection import PlanSelection, planning_selector
from jobs.training import TrainJob, resolve_configs, train
from tests.jobs.helpers import make_cells
from world_models.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[2]
TINY = {"population": 16, "iterations": 1, "horizon": 5}  # a few ms per planning step


def _weights(path):
    return torch.load(path, weights_only=True)["state_dict"]


def _same(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_plan_selection_checks_its_settings():
    sel = PlanSelection(every=50)
    assert sel.to_dict() == {
        "every": 50, "episodes": 10, "seed": 10_000, "planner": "icem", "population": None,
        "iterations": None, "horizon": None,
    }  # fmt: skip
    for bad in ({"every": 0}, {"every": 5, "episodes": 0}, {"every": 5, "horizon": 1},
                {"every": 5, "population": 0}, {"every": True}):  # fmt: skip
        with pytest.raises(ValueError, match="PlanSelection"):
            PlanSelection(**bad)
    for seed in (0, 100, 500, 1001, 9999, 20_000):  # reported ranges, refine's, beyond
        with pytest.raises(ValueError, match="must be in 10000-19999"):
            PlanSelection(every=5, seed=seed)
    with pytest.raises(ValueError, match="episodes must be 1 to 1000"):
        PlanSelection(every=5, episodes=1001)
    assert PlanSelection.from_settings({"lr": 0.1}) is None
    got = PlanSelection.from_settings({"select_plan_every": 5, "select_episodes": 3})
    assert got == PlanSelection(every=5, episodes=3)
    with pytest.raises(ValueError, match="select_episodes set without select_plan_every"):
        PlanSelection.from_settings({"select_episodes": 3})


def test_planning_selector_refuses_what_it_cannot_plan(rrc_data):
    job = TrainJob(world="rrc", model="gatelord", data=rrc_data["time"], out="x.pt",
                   train_overrides={"epochs": 4, "eval_every": 2})  # fmt: skip
    model_config, train_config = resolve_configs(job, "time")
    with pytest.raises(ValueError, match="multiple of the evaluation interval"):
        planning_selector(PlanSelection(every=3), "rrc", train_config, model_config)
    with pytest.raises(ValueError, match="'billiard' has no planning task"):
        planning_selector(PlanSelection(every=2), "billiard", train_config, model_config)
    shepherd = resolve_configs(
        TrainJob(world="shepherd", model="gatelord", data=".", out="x.pt"), None
    )[0]
    with pytest.raises(ValueError, match="are not task 'rrc'"):
        planning_selector(PlanSelection(every=2), "rrc", train_config, shepherd)


def test_the_selector_scores_what_gatelord_plan_gets_on_the_selection_seeds():
    """Scoring a model = planning its selection episodes (plan seed 10000) with `plan`."""
    ckpt = ROOT / "checkpoints" / "rrc-gatelord.pt"
    model, meta = load_checkpoint(ckpt, task="rrc")
    model.eval()
    budget = {"population": 32, "iterations": 1, "horizon": 20}  # plans some, fails some
    sel = PlanSelection(every=5, episodes=4, **budget)
    from world_models.train import TrainConfig

    config = TrainConfig(epochs=12, lr=1e-3, gate_lambda=0.0, p_min=0.0, eval_every=1)
    selector = planning_selector(sel, "rrc", config, model.config)
    assert selector.settings["env_seeds"] == [10_000_000, 10_000_003]
    assert selector.score(model, 3) is None  # not a multiple of 5, not the last epoch
    got = selector.score(model, 5)
    results = plan_task("rrc", str(ckpt), episodes=4, seed=10_000, **budget)
    assert results["seeds"] == env_seeds(10_000, 4)
    successes = sum(e["success"] for e in results["episodes"])
    assert 0 < successes < 4  # the comparison below can tell the episodes apart
    assert got == {
        "score": successes, "successes": successes, "episodes": 4,
        "success_rate": successes / 4,
        "mean_steps": sum(e["steps"] for e in results["episodes"]) / 4,
    }  # fmt: skip


def test_train_keeps_the_checkpoint_that_plans_best_and_changes_no_weights(tmp_path, rrc_data):
    common = dict(world="rrc", model="gatelord", data=rrc_data["time"],
                  train_overrides={"epochs": 5, "eval_every": 1})  # fmt: skip
    plain = train(TrainJob(**common, out=tmp_path / "plain" / "model.pt"))
    sel = PlanSelection(every=2, episodes=2, **TINY)
    result = train(TrainJob(**common, out=tmp_path / "sel" / "model.pt", select=sel))
    rounds = [h for h in result["history"] if "selection" in h]
    assert [h["epoch"] for h in rounds] == [2, 4, 5]  # every 2 epochs and the last
    # the kept checkpoint: most successes, then the lowest validation MSE
    best = max(rounds, key=lambda h: (h["selection"]["successes"], -h["val_mse"]))
    assert result["best_epoch"] == best["epoch"] == result["selection"]["epoch"]
    assert result["val_mse"] == best["val_mse"]
    _, meta = load_checkpoint(tmp_path / "sel" / "model.pt")
    summary = meta["summary"]
    assert summary["best_epoch"] == best["epoch"] and summary["selection"] == result["selection"]
    chosen = summary["selection"]
    assert chosen["successes"] == best["selection"]["successes"] and chosen["episodes"] == 2
    assert chosen["rounds"] == 3 and chosen["select_s"] > 0 and chosen["train_s"] > 0
    assert chosen["select_fraction"] == pytest.approx(chosen["select_s"] / chosen["train_s"])
    # the episodes are the selection range's: env seeds 10,000,000 + i
    first, last = chosen["settings"]["env_seeds"]
    assert [first, last] == [10_000_000, 10_000_001]
    assert first in seed_range("selection").env_seeds and last in seed_range("selection").env_seeds
    # the saved checkpoint plans the recorded successes on those episodes
    again = plan_task("rrc", str(tmp_path / "sel" / "model.pt"), episodes=2, seed=10_000, **TINY)
    assert again["seeds"] == [first, last]
    assert sum(e["success"] for e in again["episodes"]) == chosen["successes"]
    # the metrics file holds the rounds; the training itself is the plain run's, bit for bit
    lines = (tmp_path / "sel" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line) for line in lines] == result["history"]
    assert [h["val_mse"] for h in result["history"]] == [h["val_mse"] for h in plain["history"]]
    final_sel = torch.load(tmp_path / "sel" / "model.state.pt", weights_only=True)["model_state"]
    final = torch.load(tmp_path / "plain" / "model.state.pt", weights_only=True)["model_state"]
    assert _same(final_sel, final)
    if best["epoch"] == plain["best_epoch"]:
        assert _same(_weights(tmp_path / "sel" / "model.pt"), _weights(plain["checkpoint"]))
    # without the option nothing of it is recorded
    assert "selection" not in plain and all("selection" not in h for h in plain["history"])
    assert "selection" not in load_checkpoint(plain["checkpoint"])[1]["summary"]


def test_gatelord_train_select_options(tmp_path, rrc_data, capsys):
    out = tmp_path / "run" / "model.pt"
    argv = ["-q", "train", "--task", "rrc", "--model", "gatelord", "--data",
            str(rrc_data["time"]), "--out", str(out), "--epochs", "10"]  # fmt: skip
    assert main([*argv, "--select-episodes", "2"]) == 2
    assert "--select-episodes: only with --select-plan-every N" in capsys.readouterr().err
    assert main([*argv, "--select-plan-every", "5", "--select-seed", "100"]) == 2
    assert "must be in 10000-19999" in capsys.readouterr().err
    assert main([*argv, "--select-plan-every", "3"]) == 2  # eval_every is 5
    assert "multiple of the evaluation interval (5 epochs)" in capsys.readouterr().err
    assert not out.exists()
    tiny = ["--select-population", "16", "--select-iterations", "1", "--select-horizon", "5"]
    assert main([*argv, "--select-plan-every", "5", "--select-episodes", "1",
                 "--select-seed", "10001", *tiny]) == 0  # fmt: skip
    assert "selected for planning:" in capsys.readouterr().out
    selection = load_checkpoint(out)[1]["summary"]["selection"]
    assert selection["rounds"] == 2 and selection["episodes"] == 1
    assert selection["settings"]["env_seeds"] == [10_001_000, 10_001_000]
    assert selection["settings"]["planner_config"] == {
        "horizon": 5, "num_samples": 16, "num_iterations": 1,
    }  # fmt: skip


def test_sweep_setting_select_plan_every(tmp_path, rrc_data):
    (plain,) = make_cells(rrc_data)
    assert plain.selection() is None and "selection" not in plain.stage_settings()["train"]
    select = {"select_plan_every": 1, "select_episodes": 1, "eval_every": 1,
              **{f"select_{k}": v for k, v in TINY.items()}}  # fmt: skip
    (cell,) = make_cells(rrc_data, **select)
    (unselected,) = make_cells(rrc_data, eval_every=1)
    assert cell.stage_settings()["train"]["selection"] == cell.selection().to_dict()
    assert cell.hashes()["train"] != unselected.hashes()["train"]
    for bad, msg in (
        ({"select_episodes": 2}, "select_episodes set without select_plan_every"),
        ({"select_plan_every": 2}, r"multiple of eval_every \(5\)"),
        ({"select_plan_every": 1, "eval_every": 1, "select_seed": 400}, "10000-19999"),
        ({"plan_episodes": 2, "plan_seed": 10_000}, "plan_seed 10000 is in the selection range"),
    ):
        with pytest.raises(SweepError, match=msg):
            make_cells(rrc_data, **bad)
    outcome = run_cell(cell, tmp_path)
    assert outcome["status"] == "done", outcome
    record = read_record(cell_dir(tmp_path, cell))
    stage = record["stages"]["train"]
    assert stage["selection"]["epoch"] == stage["best_epoch"] == 1
    assert stage["selection"]["rounds"] == 1 and stage["selection"]["episodes"] == 1
    assert record["resolved"]["train"]["selection"]["every"] == 1
    meta = load_checkpoint(cell_dir(tmp_path, cell) / "model.pt")[1]
    assert meta["summary"]["selection"]["settings"]["env_seeds"] == [10_000_000, 10_000_000]
