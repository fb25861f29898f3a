"""Billiard Ball world models end to end with act_dim 0: CLI train/evaluate, a sweep cell with
the teacher-forcing regime, and the evaluation's per-sequence latent and gate statistics."""

from __future__ import annotations

import json

import pytest
import torch

from environments.billiard_data import BilliardDataConfig, generate_billiard_dataset
from jobs.cell import run_cell
from jobs.grid import SweepSpec, expand_grid
from world_models.data import SequenceData
from world_models.evaluate import _gate_stats, _latent_stats


@pytest.fixture(scope="module")
def billiard_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("billiard-models")
    return generate_billiard_dataset(BilliardDataConfig(sizes=(16, 8, 8), threads=1),
                                     root / "billiard")


@pytest.mark.parametrize("model_type", ["gatelord", "gru", "lstm", "elman", "crnn"])
def test_cli_train_and_evaluate_without_actions(billiard_data, tmp_path, model_type, capsys):
    from cli import main

    ckpt = tmp_path / "model.pt"
    assert main(["-q", "train", "--task", "billiard", "--model", model_type, "--data",
                 str(billiard_data), "--epochs", "2", "--out", str(ckpt)]) == 0
    payload = torch.load(ckpt, weights_only=True)
    assert payload["task"] == "billiard" and payload["act_dim"] == 0
    train = payload["summary"]["train_config"]
    assert (train["lr"], train["p_min"]) == (0.0005, 0.0)
    out = tmp_path / "eval.json"
    argv = ["-q", "evaluate", "--model", str(ckpt), "--data", str(billiard_data), "--json",
            str(out), "--plots", str(tmp_path / "plots"), "--rerun", str(tmp_path / "v.rrd")]
    assert main(argv) == 0
    result = json.loads(out.read_text())
    assert result["event"] == "collision" and (result["lead"], result["window"]) == (0, 1)
    test = result["splits"]["test"]
    assert test["mse"] > 0 and test["latent"]["dims_changed_per_sequence"] >= 0
    if model_type == "gatelord":
        assert test["gates"]["table"]["counts"]["event"] > 0  # collisions to score against
    for name in ("latents.png", "trajectory.png", "training.png"):
        assert (tmp_path / "plots" / name).stat().st_size > 1000, name
    assert (tmp_path / "v.rrd").stat().st_size > 1000
    assert "billiard" in capsys.readouterr().out


def test_cli_teacher_regime_trains_with_teacher_forcing(billiard_data, tmp_path):
    from cli import main

    ckpt = tmp_path / "tf.pt"
    assert main(["-q", "train", "--task", "billiard", "--model", "elman", "--data",
                 str(billiard_data), "--epochs", "2", "--regime", "teacher", "--out",
                 str(ckpt)]) == 0
    train = torch.load(ckpt, weights_only=True)["summary"]["train_config"]
    assert (train["lr"], train["p_min"], train["ss_decay"]) == (0.00005, 1.0, 1.0)  # Table 1


def test_sweep_cell_with_the_teacher_regime(billiard_data, tmp_path):
    spec = SweepSpec(tasks=("billiard",), models=("gatelord",), seeds=(0,),
                     data={"billiard": str(billiard_data)},
                     settings={"epochs": 1}, variants={"teacher": {"regime": "teacher"}})
    (cell,) = expand_grid(spec)
    assert cell.train_config().p_min == 1.0 and cell.train_config().lr == 0.001
    outcome = run_cell(cell, tmp_path)
    assert outcome["status"] == "done", outcome
    result = json.loads((tmp_path / cell.name / "eval.json").read_text())
    assert result["task"] == "billiard" and result["splits"]["test"]["gates"] is not None
    (base,) = expand_grid(SweepSpec(tasks=("billiard",), models=("gatelord",), seeds=(0,),
                                    data={"billiard": str(billiard_data)},
                                    settings={"epochs": 1}))
    assert base.hashes()["cell"] != cell.hashes()["cell"]  # the regime is part of the cell


def test_per_sequence_dims_hand_computed():
    # 2 sequences, 3 steps, 3 dims: sequence 0 changes dims 0 and 2, sequence 1 only dim 1
    latent0 = torch.zeros(2, 3)
    latent = torch.zeros(2, 3, 3)
    latent[0, 1:, 0] = 0.5
    latent[0, 2, 2] = -0.01
    latent[1, 0, 1] = 0.2
    latent[1, 2, 2] = 5e-4  # below the 1e-3 tolerance
    stats = _latent_stats(latent, latent0)
    assert stats["dims_changed_per_sequence"] == pytest.approx(1.5)
    assert stats["dims_changed"] == 3
    gates = torch.zeros(2, 3, 3)
    gates[0, 0, 0] = gates[0, 2, 0] = gates[0, 1, 2] = 0.3  # sequence 0: dims 0 and 2 open
    data = SequenceData(obs=torch.zeros(2, 4, 2), actions=torch.zeros(2, 3, 0), events={})
    g = _gate_stats(gates, data, None, 0, 0)
    assert g["dims_opened_per_sequence"] == pytest.approx(1.0)  # (2 + 0) / 2
    assert g["openings_per_sequence"] == pytest.approx(1.5)  # inputs with any gate: 3 and 0


def test_autoregressive_inputs_and_relative_latents_by_hand():
    from world_models.evaluate import Prediction, autoregressive_inputs, relative_latents

    obs = torch.arange(10.0).reshape(1, 5, 2)  # o_0 .. o_4
    pred = -torch.arange(8.0).reshape(1, 4, 2)  # o_hat_1 .. o_hat_4
    for k, expected in ((1, [obs[0, 0], pred[0, 0], pred[0, 1], pred[0, 2]]),
                        (2, [obs[0, 0], obs[0, 1], pred[0, 1], pred[0, 2]])):
        torch.testing.assert_close(autoregressive_inputs(obs, pred, k)[0], torch.stack(expected))
    latent = torch.tensor([[[1.0, 2.0], [3.0, 2.0]]])  # h_1, h_2
    with_h0 = Prediction(pred, latent, None, torch.tensor([[0.5, 2.0]]))
    rel, reference, first = relative_latents(with_h0)
    assert (reference, first) == ("h_0", 0)
    torch.testing.assert_close(rel[0], torch.tensor([[0.0, 0.0], [0.5, 0.0], [2.5, 0.0]]))
    rel, reference, first = relative_latents(with_h0._replace(latent0=None))
    assert (reference, first) == ("h_1", 1)
    torch.testing.assert_close(rel[0], torch.tensor([[0.0, 0.0], [2.0, 0.0]]))
    with pytest.raises(ValueError, match="no latent state"):
        relative_latents(with_h0._replace(latent=None))
