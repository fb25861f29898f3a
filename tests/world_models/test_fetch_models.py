"""Fetch world models (supplement B.5, D.7, D.8): sizes, training defaults, evaluation around the
grasp, and train -> evaluate on small real Fetch datasets through the CLI."""

from __future__ import annotations

import json

import pytest
import torch

import environments.fetch_data as fd
from tests.environments.test_fetch_data import config as fetch_data_config
from world_models import build_model, default_model_config
from world_models.evaluate import error_by_event_offset, gate_event_table
from world_models.train import default_train_config

MODELS = ("gatelord", "lstm", "gru", "elman")


# --- sizes and defaults --------------------------------------------------------------------
@pytest.mark.parametrize("model_type", MODELS)
def test_fetch_sizes(model_type):
    cfg = default_model_config("fetch", model_type)
    assert (cfg.obs_dim, cfg.act_dim, cfg.latent_dim) == (11, 4, 16)
    assert cfg.init_layers == (32,) and cfg.init_steps == 1  # f_init 32 -> 16 on (o_1, a_1)
    assert cfg.pre_layers == (64, 32, 16) and cfg.num_layers == 1
    assert default_model_config("fetch", model_type, "grasp").num_layers == 1
    assert default_model_config("fetch", model_type, "grasp-later").num_layers == 1
    assert default_model_config("fetch", model_type, "diverse").num_layers == 3  # D.8
    # an explicit override wins over the dataset's sizes
    assert default_model_config("fetch", model_type, "diverse", num_layers=2).num_layers == 2
    model = build_model(cfg)
    shapes = [tuple(m.weight.shape) for m in model.f_init.modules()
              if isinstance(m, torch.nn.Linear)]
    state = 32 if model_type == "lstm" else 16  # the LSTM's f_init also gives c_0
    assert shapes == [(32, 15), (state, 32)]
    pre = [tuple(m.weight.shape) for m in model.f_pre.modules() if isinstance(m, torch.nn.Linear)]
    assert pre == [(64, 15), (32, 64), (16, 32)]
    assert isinstance(model.f_post, torch.nn.Linear) and model.f_post.out_features == 11


@pytest.mark.parametrize("model_type", MODELS)
def test_fetch_train_defaults(model_type):
    grasp = default_train_config("fetch", model_type, "paper", "grasp")
    assert (grasp.lr, grasp.gate_lambda, grasp.p_min) == (0.005, 1e-4, 0.05)  # Table 1, B.5
    assert (grasp.batch_size, grasp.epochs, grasp.ss_decay) == (128, 5000, 0.998)
    diverse = default_train_config("fetch", model_type, "paper", "diverse")
    assert diverse.lr == 0.001 and diverse.epochs == 5000
    assert default_train_config("fetch", model_type).lr == 0.005  # unnamed data: filtered rate
    short = default_train_config("fetch", model_type, "short", "grasp")
    assert short.epochs == 1000 and short.eval_every == 20
    assert short.teacher_prob(399) > 0.05 and short.teacher_prob(400) == pytest.approx(0.05)
    short_diverse = default_train_config("fetch", model_type, "short", "diverse")
    assert short_diverse.epochs == 300 and short_diverse.lr == 0.001
    assert short_diverse.teacher_prob(120) == pytest.approx(0.05)
    assert short_diverse.teacher_prob(119) > 0.05
    with pytest.raises(ValueError, match="gap"):
        default_train_config("fetch", model_type, "gap")


# --- evaluation around the grasp -----------------------------------------------------------
def test_error_by_event_offset_hand_computed():
    sq_err = torch.tensor([[1.0, 2.0, 3.0, 4.0], [10.0, 20.0, 30.0, 40.0], [5.0, 5.0, 5.0, 5.0]])
    onset = torch.tensor([[False, True, False, True],  # first onset at 1 (the second is ignored)
                          [False, False, False, True],  # at 3
                          [False, False, False, False]])  # none: left out
    out = error_by_event_offset(sq_err, onset)
    assert out["sequences"] == 2
    assert out["offsets"] == [-3, -2, -1, 0, 1, 2]
    assert out["count"] == [1, 1, 2, 2, 1, 1]
    assert out["mse"] == pytest.approx([10.0, 20.0, (1 + 30) / 2, (2 + 40) / 2, 3.0, 4.0])
    assert error_by_event_offset(sq_err, torch.zeros(3, 4, dtype=torch.bool)) is None


def test_gate_table_lead_and_window():
    gate = torch.tensor([[True, False, False, False, False, True]])
    onset = torch.tensor([[False, False, True, False, False, False]])
    # the paper's table: the opening two inputs before the grasp is a false alarm, and a miss
    exact = gate_event_table(gate, onset)
    assert exact["counts"] == {"hits": 0, "misses": 1, "false_alarms": 2,
                               "correct_rejections": 3, "event": 1, "no_event": 5}
    # lead 2: that opening is a hit, and the two inputs before the onset leave the no-event class
    lead = gate_event_table(gate, onset, lead=2)
    assert lead["counts"] == {"hits": 1, "misses": 0, "false_alarms": 1,
                              "correct_rejections": 2, "event": 1, "no_event": 3}
    assert lead["lead"] == 2 and lead["window"] == 0
    # lead 1 does not reach it
    assert gate_event_table(gate, onset, lead=1)["counts"]["hits"] == 0
    both = gate_event_table(gate, onset, lead=2, window=3)  # +3 reaches the opening at 5 too
    assert both["counts"] == {"hits": 1, "misses": 0, "false_alarms": 0,
                              "correct_rejections": 0, "event": 1, "no_event": 0}
    with pytest.raises(ValueError, match="lead"):
        gate_event_table(gate, onset, lead=-1)


# --- train -> evaluate on small Fetch sets (the test controller of test_fetch_data) --------
@pytest.fixture(scope="module")
def fetch_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("fetch-models")
    for name, sizes in (("grasp", (6, 3, 3)), ("grasp-later", (2, 3, 3)), ("diverse", (4, 2, 2))):
        fd.generate_fetch_dataset(fetch_data_config(name, sizes=sizes), root / name)
    return root


@pytest.mark.parametrize("model_type", (*MODELS, "crnn"))
def test_cli_train_and_evaluate_fetch(fetch_sets, tmp_path, model_type, capsys):
    from cli import main

    ckpt = tmp_path / f"{model_type}.pt"
    assert main(["train", "--task", "fetch", "--model", model_type, "--data",
                 str(fetch_sets / "grasp"), "--gen-data", str(fetch_sets / "grasp-later"),
                 "--epochs", "2", "--out", str(ckpt)]) == 0
    payload = torch.load(ckpt, weights_only=True)
    assert payload["summary"]["train_config"]["lr"] == 0.005 and payload["task"] == "fetch"
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--model", str(ckpt), "--data", str(fetch_sets / "grasp"),
                 "--gen-data", str(fetch_sets / "grasp-later"), "--json", str(out),
                 "--plots", str(tmp_path / "plots")]) == 0
    result = json.loads(out.read_text())
    assert result["event"] == "grasped" and (result["lead"], result["window"]) == (2, 2)
    for split, first in (("test", 5), ("generalization", None)):
        scores = result["splits"][split]
        by_grasp = scores["mse_by_event_offset"]
        assert by_grasp is not None and 0 in by_grasp["offsets"]
        if first is not None:  # every grasp-set window grasps first at o_5: the onset is input 4
            assert by_grasp["offsets"][0] == -(first - 1)
        if model_type == "gatelord":
            assert scores["gates"]["table"]["lead"] == 2
    assert (tmp_path / "plots" / "latents.png").exists()
    assert "fetch" in capsys.readouterr().out


def test_cli_train_fetch_diverse_uses_d8_sizes(fetch_sets, tmp_path):
    from cli import main

    ckpt = tmp_path / "gatelord.pt"
    assert main(["train", "--task", "fetch", "--model", "gatelord", "--data",
                 str(fetch_sets / "diverse"), "--epochs", "1", "--out", str(ckpt)]) == 0
    payload = torch.load(ckpt, weights_only=True)
    assert payload["config"]["num_layers"] == 3
    assert payload["summary"]["train_config"]["lr"] == 0.001
    ckpt1 = tmp_path / "gru1.pt"
    assert main(["train", "--task", "fetch", "--model", "gru", "--data",
                 str(fetch_sets / "diverse"), "--layers", "1", "--epochs", "1",
                 "--out", str(ckpt1)]) == 0
    assert torch.load(ckpt1, weights_only=True)["config"]["num_layers"] == 1
