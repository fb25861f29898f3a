"""The committed checkpoints load safely, belong to the task in their name and roll out."""

from pathlib import Path

import pytest
import torch

from world_models.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[1] / "checkpoints"
FETCH_POLICY = ROOT / "fetch-policy.pt"  # the Fetch data policy, not a world model
CHECKPOINTS = sorted(p for p in ROOT.glob("*.pt") if p != FETCH_POLICY)
TASK_DIMS = {"rrc": (4, 2), "shepherd": (7, 3), "fetch": (11, 4), "billiard": (2, 0)}
MODELS = ("gatelord", "gru", "lstm", "elman")


def test_the_bundled_set_is_complete():
    names = {p.stem for p in CHECKPOINTS}
    expected = {f"{t}-{m}" for t in ("rrc", "shepherd", "fetch") for m in MODELS}
    diverse = {"fetch-diverse-gatelord", "fetch-diverse-gru"}  # D.8 models, for planning Fetch
    billiard = {"billiard-gatelord"}  # make billiard-checkpoint
    ensembles = {"rrc-gatelord-ens3"}  # make checkpoints/rrc-gatelord-ens3.pt
    assert expected | {"rrc-gatelord-paper"} | diverse | billiard | ensembles == names
    assert FETCH_POLICY.is_file()


def test_bundled_fetch_policy_loads_and_acts():
    import numpy as np

    from environments.fetch_mlp import load_policy

    policy, report = load_policy(FETCH_POLICY)
    assert FETCH_POLICY.stat().st_size < 1_000_000
    a = policy.act(np.zeros((2, 25)), np.zeros((2, 3)))
    assert a.shape == (2, 4) and a.dtype == np.float32 and np.abs(a).max() <= 1
    assert report  # the build report (expert and policy success rates) travels with it


@pytest.mark.parametrize("path", CHECKPOINTS, ids=lambda p: p.stem)
def test_bundled_checkpoint_loads_and_rolls_out(path):
    parts = path.stem.split("-")
    task, model_type = parts[0], next(p for p in parts[1:] if p in MODELS)
    obs_dim, act_dim = TASK_DIMS[task]
    model, info = load_checkpoint(path, task=task, obs_dim=obs_dim, act_dim=act_dim)
    assert info["model_type"] == model.config.model_type == model_type
    # Fetch: one-layer cells on the grasp set (D.7), 3 layers on the diverse set (D.8); Billiard
    # 3 layers (B.1)
    assert model.config.num_layers == (3 if "diverse" in parts or task == "billiard" else 1)
    k = model.config.init_steps
    state = model.observe(torch.zeros(k, obs_dim), torch.zeros(k - 1, act_dim))
    out = model.rollout(torch.zeros(obs_dim), torch.zeros(3, 5, act_dim), state)
    assert out.obs.shape == (3, 5, obs_dim) and torch.isfinite(out.obs).all()


def test_bundled_billiard_checkpoint_predicts_better_than_holding_still(tmp_path):
    """The Billiard GateL0RD beats the constant-position guess on fresh shots (MSE 0.35)."""
    from environments.billiard_data import BilliardDataConfig, generate_billiard_dataset
    from environments.datasets import load_split
    from world_models.data import SequenceData
    from world_models.evaluate import autoregressive_scores

    out = generate_billiard_dataset(BilliardDataConfig(sizes=(4, 4, 64), seed=123, threads=1),
                                    tmp_path / "billiard")
    data = SequenceData.from_arrays(load_split(out, "test"))
    model, _ = load_checkpoint(ROOT / "billiard-gatelord.pt", task="billiard")
    hold = (data.obs[:, 2:] - data.obs[:, 1:2]).square().mean().item()
    mse = autoregressive_scores(model.eval(), data)["mse"]
    assert mse < 0.25 * hold, (mse, hold)


@pytest.mark.parametrize("name", ["fetch-gatelord", "fetch-diverse-gatelord", "fetch-diverse-gru"])
def test_bundled_fetch_checkpoint_plans(name):
    from jobs.planning import plan_task

    result = plan_task("fetch", str(ROOT / f"{name}.pt"), episodes=1, seed=100, population=8,
                       iterations=1, elites=2, horizon=5)
    assert len(result["episodes"]) == 1 and result["episodes"][0]["steps"] >= 1
    assert 0.0 <= result["success_rate"] <= 1.0


RL_POLICIES = sorted((ROOT / "rl").glob("*.pt"))


def test_the_bundled_rl_policies_are_the_documented_runs():
    """``make rl-policies``: DoorKey-8x8, seed 0, Adam eps 1e-8, 4M frames, both cells."""
    from rl.checkpoint import read_policy

    assert [p.stem for p in RL_POLICIES] == ["doorkey-8x8-gatelord", "doorkey-8x8-lstm"]
    for path in RL_POLICIES:
        assert path.stat().st_size < 1_000_000
        data = read_policy(path)
        cfg = data["config"]
        assert cfg["env_id"] == "MiniGrid-DoorKey-8x8-v0" and cfg["seed"] == 0
        assert cfg["adam_eps"] == 1e-8 and cfg["cell"] == path.stem.split("-")[-1]
        assert data["progress"]["frames"] >= 4_000_000


def test_the_bundled_gatelord_policy_solves_doorkey_8x8():
    from jobs.rl import RLEvaluateJob, evaluate_rl

    result = evaluate_rl(RLEvaluateJob(policy=ROOT / "rl" / "doorkey-8x8-gatelord.pt",
                                       episodes=16, seed=1_000_000))
    assert result["success_rate"] >= 0.9 and result["mean_gate_openings"] is not None


def test_the_bundled_rrc_ensemble_is_the_documented_recipe():
    """Three GateL0RD cells of the planning preset's `base` variant (3000 epochs, `gap`)."""
    from jobs.planning import plan_task

    path = ROOT / "rrc-gatelord-ens3.pt"
    model, info = load_checkpoint(path, task="rrc", obs_dim=4, act_dim=2)
    assert info["kind"] == "ensemble" and model.size == 3
    assert info["summary"]["seeds"] == [0, 1, 2]
    for member in info["members"]:
        summary = member["summary"]
        assert summary["complete"] and summary["epochs"] == 3000
        assert summary["train_config"]["schedule"] == "gap"
        assert member["source"].endswith("/model.pt") and "rrc-gatelord-base-s" in member["source"]
    res = plan_task("rrc", str(path), episodes=1, seed=100, population=16, iterations=1,
                    elites=4, ensemble_cost="pessimistic")  # fmt: skip
    assert res["ensemble"]["cost"] == "pessimistic" and res["label"] == "gatelord-ens3-pessimistic"
