"""gatelord refine: planner-visited sequences on the ground truth, fine-tuning rounds, resume."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from cli import main
from jobs.refine import RefineConfig, _finetune_config, _first_held_out, collect_round, refine
from planner import run_episode
from world_models.checkpoint import load_checkpoint, save_checkpoint
from world_models.config import default_model_config
from world_models.model import build_model

BUDGET = {"population": 16, "iterations": 1}


def tiny_rrc_model(seed=0):
    torch.manual_seed(seed)
    config = default_model_config("rrc", "gatelord", latent_dim=4, init_layers=(8,),
                                  pre_layers=(8,))  # fmt: skip
    return build_model(config)


@pytest.fixture
def checkpoint(tmp_path):
    path = tmp_path / "start.pt"
    save_checkpoint(path, tiny_rrc_model(), task="rrc", summary={})
    return path


def test_collected_sequences_are_the_executed_prefix_then_the_plan(monkeypatch):
    import jobs.refine

    seen = []  # per episode: (executed actions, plans [best, elite 1, elite 2] per step)

    def spy(env, model, task, optimizer, *, seed, on_step):
        executed, plans = [], []
        seen.append((executed, plans))

        def record(step):
            plans.append([step.plan.best_seq, *step.plan.elites[1:3]])
            executed.append(torch.as_tensor(step.action))
            on_step(step)

        return run_episode(env, model, task, optimizer, seed=seed, on_step=record)

    monkeypatch.setattr(jobs.refine, "run_episode", spy)
    arrays, successes = collect_round(
        "rrc", tiny_rrc_model().eval(), episodes=2, seed=5, steps=50, elites=2,
        overrides={"num_samples": 16, "num_iterations": 1},
    )  # fmt: skip
    assert len(successes) == 2 and set(arrays) == {"obs", "actions", "controlled", "episode"}
    assert arrays["obs"].shape[1:] == (51, 4) and arrays["controlled"].dtype == np.bool_
    for i, (executed, plans) in enumerate(seen):
        acts = torch.from_numpy(arrays["actions"][arrays["episode"] == i])
        expected = [torch.cat([torch.stack(executed[:t]) if t else torch.zeros(0, 2), seq])[:50]
                    for t, step in enumerate(plans) for seq in step]  # fmt: skip
        assert torch.equal(acts, torch.stack(expected))
        obs = arrays["obs"][arrays["episode"] == i]
        np.testing.assert_array_equal(obs[:, 0], np.broadcast_to(obs[0, 0], obs[:, 0].shape))


def test_finetune_config_keeps_the_checkpoints_settings_and_continues_its_decay():
    model = tiny_rrc_model()
    stored = {"epochs": 300, "lr": 0.002, "gate_lambda": 0.01, "p_min": 0.1, "ss_decay": 0.99,
              "seed": 4, "snapshots": [100], "schedule": "short"}  # fmt: skip
    meta = {"summary": {"train_config": stored, "epochs": 200}}
    cfg = _finetune_config("rrc", model, meta, RefineConfig(epochs=7))
    assert (cfg.epochs, cfg.lr, cfg.gate_lambda, cfg.seed, cfg.snapshots) == (7, 0.002, 0.01, 4, ())
    assert (cfg.ss_decay, cfg.ss_offset) == (0.99, 200)
    assert cfg.teacher_prob(0) == pytest.approx(0.99**200)  # 0.134: where the run stopped
    assert cfg.teacher_prob(30) == 0.1  # then p_min
    assert cfg.eval_every == 7  # never more than the epochs
    fallback = _finetune_config("rrc", model, {"summary": {}}, RefineConfig(epochs=20))
    assert fallback.lr == 0.005 and fallback.eval_every == 10 and fallback.p_min == 0.02  # RRC
    assert fallback.ss_offset == 0 and fallback.teacher_prob(0) == 1.0


@pytest.mark.parametrize(("episodes", "fraction", "first"), [(60, 0.1, 54), (2, 0.1, 1),
                                                             (10, 0.3, 7)])  # fmt: skip
def test_held_out_episodes_are_the_last_fraction_and_at_least_one(episodes, fraction, first):
    assert _first_held_out(episodes, fraction) == first


@pytest.mark.parametrize(
    ("kwargs", "msg"),
    [({"rounds": 0}, "rounds must be an int >= 1, got 0"), ({"episodes": 1}, "episodes.*got 1"),
     ({"val_fraction": 1.0}, "val_fraction.*got 1.0"), ({"epochs": 2.5}, "epochs.*2.5")],
)
def test_refine_config_rejects_bad_values_naming_them(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        RefineConfig(**kwargs)


def test_refine_rounds_resume_and_redo_only_what_is_missing(tmp_path, checkpoint, rrc_data):
    out, work = tmp_path / "refined.pt", tmp_path / "work"
    config = RefineConfig(rounds=2, episodes=2, epochs=2, elites=1, base_val=8)
    summary = refine("rrc", checkpoint, rrc_data["time"], out, config, work=work, **BUDGET)
    model, meta = load_checkpoint(out, task="rrc")
    assert meta["summary"]["complete"] and meta["summary"]["epochs"] == 2
    rounds = summary["rounds"]
    assert [(r["round"], r["plan_seed"]) for r in rounds] == [(1, 1001), (2, 1002)]
    collected = [np.load(work / f"round{r}" / "planner.npz") for r in (1, 2)]
    for r, arrays in zip(rounds, collected, strict=True):
        assert r["sequences"] == len(arrays["obs"])
        assert (np.bincount(arrays["episode"]) % 2 == 0).all()  # best + 1 elite per step
        assert r["episodes"] == len(arrays["episode_success"]) == 2
    # round 2 trains on the base split plus the non-held-out episodes (episode 0) of both rounds
    kept = sum(int((a["episode"] == 0).sum()) for a in collected)
    assert rounds[1]["train_sequences"] == 64 + kept
    assert rounds[1]["val_sequences"] == 8 + sum(int((a["episode"] == 1).sum()) for a in collected)
    assert json.loads((work / "refine.json").read_text())["rounds"] == rounds
    # round 2 started from round 1's model: their weights differ from the start's
    start = load_checkpoint(checkpoint)[0].state_dict()
    assert any(not torch.equal(start[k], v) for k, v in model.state_dict().items())

    stamps = {p: p.stat().st_mtime_ns for p in work.rglob("*") if p.is_file()}
    again = refine("rrc", checkpoint, rrc_data["time"], out, config, work=work, **BUDGET)
    assert [r["val_mse"] for r in again["rounds"]] == [r["val_mse"] for r in rounds]
    unchanged = [p for p in stamps if p.name != "refine.json"]
    assert all(p.stat().st_mtime_ns == stamps[p] for p in unchanged)

    (work / "round2" / "model.pt").unlink()
    refine("rrc", checkpoint, rrc_data["time"], out, config, work=work, **BUDGET)
    assert (work / "round2" / "model.pt").exists()
    for name in ("round1/model.pt", "round1/planner.npz", "round2/planner.npz"):
        assert (work / name).stat().st_mtime_ns == stamps[work / name], name

    more = dataclasses.replace(config, rounds=3)  # more rounds continue from the last one
    assert len(refine("rrc", checkpoint, rrc_data["time"], out, more, work=work,
                      **BUDGET)["rounds"]) == 3  # fmt: skip
    assert (work / "round1/model.pt").stat().st_mtime_ns == stamps[work / "round1/model.pt"]
    other = dataclasses.replace(config, episodes=3)
    with pytest.raises(ValueError, match="round1 was made with other settings.*episodes: 2 -> 3"):
        refine("rrc", checkpoint, rrc_data["time"], out, other, work=work, **BUDGET)


def test_refine_rejects_other_tasks_and_mismatched_data(tmp_path, checkpoint, rrc_data):
    with pytest.raises(ValueError, match="'billiard'"):
        refine("billiard", checkpoint, rrc_data["time"], tmp_path / "o.pt")
    with pytest.raises(ValueError, match="task 'rrc'.*'shepherd'"):
        refine("shepherd", checkpoint, rrc_data["time"], tmp_path / "o.pt")


def test_cli_refine_prints_the_rounds(tmp_path, checkpoint, rrc_data, capsys):
    out = tmp_path / "r.pt"
    argv = ["-q", "refine", "--task", "rrc", "--model", str(checkpoint), "--data",
            str(rrc_data["time"]), "--out", str(out), "--rounds", "1", "--episodes", "2",
            "--epochs", "1", "--population", "16", "--iterations", "1"]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "round 1: collection " in printed and f"refined checkpoint {out}" in printed
    assert (tmp_path / "r-refine" / "refine.json").exists()
    with pytest.raises(SystemExit):  # argparse names the choices
        main(["refine", "--task", "billiard", "--model", "x", "--data", "y", "--out", "z"])
    assert "invalid choice: 'billiard'" in capsys.readouterr().err
    missing = ["refine", "--task", "rrc", "--model", str(tmp_path / "none.pt"), "--data",
               str(rrc_data["time"]), "--out", str(out)]  # fmt: skip
    assert main(missing) == 2
    assert "none.pt" in capsys.readouterr().err


def test_refine_an_ensemble_fine_tunes_every_member_into_an_ensemble(tmp_path, rrc_data, capsys):
    from jobs.refine import _round_splits
    from world_models.checkpoint import save_ensemble
    from world_models.data import SequenceData
    from world_models.ensemble import Ensemble
    from world_models.train import TrainConfig, default_train_config, train

    files = []
    for i in range(2):  # members with their own training settings (seed, lr)
        stored = dataclasses.replace(default_train_config("rrc", "gatelord"), seed=10 + i,
                                     lr=0.004 + 0.002 * i).to_dict()
        files.append(save_checkpoint(tmp_path / f"m{i}.pt", tiny_rrc_model(seed=i), task="rrc",
                                     summary={"seed": 10 + i, "train_config": stored,
                                              "epochs": 5}))  # fmt: skip
    start = save_ensemble(tmp_path / "ens.pt", files)
    out, work = tmp_path / "refined.pt", tmp_path / "work"
    config = RefineConfig(rounds=2, episodes=2, epochs=2, elites=1, base_val=8)
    summary = refine("rrc", start, rrc_data["time"], out, config, work=work, **BUDGET)
    model, meta = load_checkpoint(out, task="rrc")
    assert isinstance(model, Ensemble) and model.size == 2 and meta["summary"]["seeds"] == [10, 11]
    assert [m["source"] for m in meta["members"]] == [
        str(work / "round2" / f"member{i}" / "model.pt") for i in range(2)]
    for r in summary["rounds"]:
        assert len(r["members"]) == 2
        assert r["val_mse"] == pytest.approx(sum(m["val_mse"] for m in r["members"]) / 2)
        assert r["best_epoch"] == max(m["best_epoch"] for m in r["members"])
    # round 1's member i is member i of the start fine-tuned with its own settings, by hand
    splits = {"train": dict(np.load(rrc_data["time"] / "train.npz")),
              "val": dict(np.load(rrc_data["time"] / "val.npz"))}
    collected = [dict(np.load(work / "round1" / "planner.npz"))]
    collected[0].pop("episode_success")
    train_arr, val_arr = _round_splits(splits, collected, config)
    starts = load_checkpoint(start)[0].members
    for i in range(2):
        got = load_checkpoint(work / "round1" / f"member{i}" / "model.pt")[1]["summary"]
        cfg = TrainConfig.from_dict(got["train_config"])
        assert (cfg.seed, cfg.lr, cfg.ss_offset, cfg.epochs) == (10 + i, 0.004 + 0.002 * i, 5, 2)
        member = starts[i].train()
        train(member, SequenceData.from_arrays(train_arr), SequenceData.from_arrays(val_arr),
              cfg, out=tmp_path / f"by-hand{i}" / "model.pt", task="rrc")  # fmt: skip
        by_hand = load_checkpoint(tmp_path / f"by-hand{i}" / "model.pt")[0].state_dict()
        refined = load_checkpoint(work / "round1" / f"member{i}" / "model.pt")[0].state_dict()
        assert all(torch.equal(by_hand[k], v) for k, v in refined.items())
    # round 2 goes on from round 1's members; the members stay distinct
    last = [m.state_dict() for m in model.members]
    first = [load_checkpoint(work / "round1" / f"member{i}" / "model.pt")[0].state_dict()
             for i in range(2)]  # fmt: skip
    for a, b in ((last[0], first[0]), (last[0], last[1])):
        assert any(not torch.equal(a[k], b[k]) for k in a)

    stamps = {p: p.stat().st_mtime_ns for p in work.rglob("*") if p.is_file()}
    (work / "round2" / "model.pt").unlink()  # the ensemble file again, from the kept members
    again = refine("rrc", start, rrc_data["time"], out, config, work=work, **BUDGET)
    assert again["rounds"] == [{**r, "seconds": a["seconds"]}
                               for r, a in zip(summary["rounds"], again["rounds"], strict=True)]
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items()
               if p.name != "refine.json" and p != work / "round2" / "model.pt")
    argv = ["-q", "refine", "--task", "rrc", "--model", str(start), "--data",
            str(rrc_data["time"]), "--out", str(tmp_path / "cli.pt"), "--rounds", "1",
            "--episodes", "2", "--epochs", "1", "--population", "16", "--iterations", "1"]
    assert main(argv) == 0
    assert "round 1: collection " in capsys.readouterr().out
    assert isinstance(load_checkpoint(tmp_path / "cli.pt")[0], Ensemble)
    assert (tmp_path / "cli-refine" / "round1" / "member1" / "model.pt").exists()


def test_any_split_of_the_episodes_collects_the_same_arrays(tmp_path, checkpoint):
    """Episodes depend on their seed only: blocks on Ray tasks join to the serial round."""
    from jobs.refine import collect_round_parallel

    kwargs = dict(seed=7, steps=50, elites=1, overrides={"num_samples": 16, "num_iterations": 1})
    model = load_checkpoint(checkpoint, task="rrc")[0]
    serial, won = collect_round("rrc", model, episodes=3, **kwargs)
    tail, tail_won = collect_round("rrc", model, episodes=3, only=range(1, 3), **kwargs)
    head = serial["episode"] >= 1
    assert tail_won == won[1:] and set(tail) == set(serial)
    for key, value in tail.items():
        np.testing.assert_array_equal(value, serial[key][head], err_msg=key)
    seen = []
    parallel, par_won = collect_round_parallel(
        "rrc", checkpoint, episodes=3, workers=2, on_episode=lambda i, s: seen.append(i), **kwargs
    )
    assert par_won == won and seen == [0, 1, 2]
    for key, value in serial.items():
        np.testing.assert_array_equal(parallel[key], value, err_msg=key)
