"""gatelord ensemble (files and sweep cells) and planning with the ensemble file."""

from __future__ import annotations

import json

import pytest
import torch

from cli import main
from jobs.ensemble import EnsembleJob, build_ensemble
from jobs.grid import SweepError, SweepSpec
from jobs.planning import plan_task
from tests.jobs.helpers import FAST
from world_models.checkpoint import load_checkpoint
from world_models.ensemble import Ensemble

CELLS = [f"archive/sweeps/planning/shepherd-gatelord-plan-s{s}/model.pt" for s in range(3)]
TINY = {"episodes": 1, "population": 16, "horizon": 5, "iterations": 1, "elites": 4}


def test_the_verb_builds_from_files_and_refuses_a_mix(tmp_path, capsys):
    assert main(["ensemble", "--out", str(tmp_path / "e.pt"), *CELLS[:2]]) == 0
    assert "2 gatelord members of shepherd, seeds [0, 1]" in capsys.readouterr().out
    assert main(["ensemble", "--out", str(tmp_path / "bad.pt"), CELLS[0],
                 "checkpoints/shepherd-lstm.pt"]) == 2
    assert "differ in model_type" in capsys.readouterr().err
    assert not (tmp_path / "bad.pt").exists()
    assert main(["ensemble", "--out", str(tmp_path / "x.pt"), "--train"]) == 2


def test_members_trained_as_sweep_cells(tmp_path, rrc_data, capsys):
    sweep, out = tmp_path / "sweep", tmp_path / "ens.pt"
    argv = ["ensemble", "--out", str(out), "--sweep", str(sweep), "--tasks", "rrc",
            "--models", "gru", "--seeds", "0-1", "--data", str(rrc_data["time"]),
            "--gen-data", str(rrc_data["random"]), "--backend", "local",
            *[f"--set={k}={v}" for k, v in FAST.items()]]
    assert main(argv) == 2  # refused: the cells are not trained yet
    assert "cells not done" in capsys.readouterr().err and not out.exists()
    assert main([*argv, "--dry-run"]) == 0
    assert "2 cells: 0 done, 0 stale, 0 partial, 2 new" in capsys.readouterr().out
    assert main([*argv, "--train"]) == 0
    model, info = load_checkpoint(out)
    assert isinstance(model, Ensemble) and info["summary"]["seeds"] == [0, 1]
    assert [m["source"] for m in info["members"]] == [
        str(sweep / f"rrc-gru-base-s{s}" / "model.pt") for s in (0, 1)]
    spec = SweepSpec(tasks=("rrc",), models=("gru", "lstm"), seeds=(0,),
                     data={"rrc": str(rrc_data["time"])}, settings=FAST)
    with pytest.raises(SweepError, match="one task, model type and variant"):
        build_ensemble(EnsembleJob(out=tmp_path / "x.pt", sweep=sweep, spec=spec))


def test_plan_with_an_ensemble_records_its_aggregation(tmp_path):
    ens = build_ensemble(EnsembleJob(out=tmp_path / "e.pt", members=tuple(CELLS)))["out"]
    res = plan_task("shepherd", ens, **TINY, ensemble_cost="pessimistic", kappa=0.5)
    assert res["ensemble"]["members"] == 3 and res["ensemble"]["cost"] == "pessimistic"
    assert res["ensemble"]["kappa"] == 0.5 and res["ensemble"]["member_seeds"] == [0, 1, 2]
    assert res["label"] == "gatelord-ens3-pessimistic" and res["model"] == "gatelord"
    json.dumps(res)
    single = plan_task("shepherd", CELLS[0], **TINY)
    assert "ensemble" not in single and single["label"] == "gatelord"
    assert plan_task("shepherd", ens, **TINY)["label"] == "gatelord-ens3"
    with pytest.raises(ValueError, match="ensemble cost must be one of"):
        plan_task("shepherd", ens, **TINY, ensemble_cost="max")


def test_a_single_model_plans_bit_identically_whatever_the_ensemble_flags():
    a = plan_task("rrc", "checkpoints/rrc-gatelord.pt", **TINY, seed=2)
    b = plan_task("rrc", "checkpoints/rrc-gatelord.pt", **TINY, seed=2,
                  ensemble_cost="fixed", kappa=3.0)
    strip = ("wall_s", "ms_per_step")
    for r in (a, b):
        for key in strip:
            r.pop(key)
        for e in r["episodes"]:
            e.pop("ms_per_step")
    assert a == b


def test_copies_of_one_model_predict_alike():
    ens = Ensemble([load_checkpoint("checkpoints/rrc-gatelord.pt")[0]] * 2)
    seqs, o_t = torch.randn(8, 5, 2), torch.randn(4)
    pred = ens.rollout(o_t, seqs)
    torch.testing.assert_close(pred.members.obs[0], pred.members.obs[1], atol=0, rtol=0)


def test_diagnose_reports_member_disagreement_and_records_every_member(tmp_path):
    from jobs.diagnose import diagnose_task, summary_line
    from jobs.recording import member_disagreement
    from tests.jobs.test_planning import read_rrd

    ens = build_ensemble(EnsembleJob(out=tmp_path / "e.pt", members=tuple(CELLS)))["out"]
    rrd = tmp_path / "d.rrd"
    res = diagnose_task("shepherd", ens, episodes=1, population=16, horizon=5, iterations=1,
                        elites=4, rerun=rrd)
    episode = res["episodes"][0]
    spread = episode["member_disagreement"]
    assert len(spread) == episode["steps"] and all(d > 0 for d in spread)
    assert episode["mean_member_disagreement"] == pytest.approx(sum(spread) / len(spread))
    assert res["summary"]["mean_member_disagreement"] == pytest.approx(sum(spread) / len(spread))
    assert res["ensemble"]["members"] == 3 and "member disagreement" in summary_line(res)
    ents = read_rrd(rrd)
    for i in range(3):
        assert ents[f"/episode_000/world/plan/members/m{i}/agent"] == episode["steps"]
    assert ents["/episode_000/plan/member_std"] == episode["steps"]
    single = diagnose_task("shepherd", CELLS[0], episodes=1, population=16, horizon=5,
                           iterations=1, elites=4)
    assert "member_disagreement" not in single["episodes"][0]
    assert "mean_member_disagreement" not in single["summary"]
    # the disagreement by hand: members (0, 2) and (0, 0) per step -> std 1 and 0 -> 0.5
    obs = torch.tensor([[[0.0, 0.0]], [[2.0, 0.0]]])  # [K=2, H=1, D=2]
    assert member_disagreement(obs) == pytest.approx(0.5)


def _perturbed_member(tmp_path, source, scale, seed):
    from world_models.checkpoint import save_checkpoint

    model, info = load_checkpoint(source)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))
    summary = {**info["summary"], "seed": seed}
    return save_checkpoint(tmp_path / f"m{seed}.pt", model, task=info["task"], summary=summary)


def test_evaluate_scores_the_member_mean_and_each_member(tmp_path, rrc_data):
    from jobs.data import load_sequences
    from jobs.evaluation import EvaluateJob, evaluate
    from world_models.evaluate import predict

    files = [_perturbed_member(tmp_path, "checkpoints/rrc-gatelord.pt", 0.05, s) for s in (1, 2)]
    ens = build_ensemble(EnsembleJob(out=tmp_path / "e.pt", members=tuple(files)))["out"]
    res = evaluate(EvaluateJob(checkpoint=ens, data=rrc_data["time"], size=16))
    data = load_sequences(rrc_data["time"], "test", "rrc", 16)[0]
    members = [load_checkpoint(f)[0] for f in files]
    mean = torch.stack([predict(m, data).pred_obs for m in members]).mean(0)
    by_hand = (mean.double() - data.obs[:, 1:].double()).pow(2).mean().item()
    assert res["splits"]["test"]["mse"] == pytest.approx(by_hand, rel=1e-4)
    own = [(predict(m, data).pred_obs.double() - data.obs[:, 1:].double()).pow(2).mean().item()
           for m in members]
    assert [m["mse"]["test"] for m in res["members"]] == pytest.approx(own, rel=1e-9)
    assert [m["seed"] for m in res["members"]] == [1, 2]
    assert len(set([*own, by_hand])) == 3


def test_the_plan_verb_takes_the_aggregation_flags(tmp_path, capsys):
    ens = build_ensemble(EnsembleJob(out=tmp_path / "e.pt", members=tuple(CELLS[:2])))["out"]
    out = tmp_path / "r.json"
    assert main(["plan", "--task", "shepherd", "--model", ens, "--episodes", "1",
                 "--population", "16", "--horizon", "5", "--iterations", "1", "--elites", "4",
                 "--ensemble-cost", "fixed", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["ensemble"]["cost"] == "fixed" and "kappa" not in res["ensemble"]
    assert res["label"] == "gatelord-ens2-fixed"
    with pytest.raises(SystemExit):  # argparse refuses the choice
        main(["plan", "--task", "shepherd", "--model", ens, "--ensemble-cost", "max"])
    assert "invalid choice: 'max'" in capsys.readouterr().err
