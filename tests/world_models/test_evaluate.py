import hashlib
import json

import pytest
import torch

from tests.world_models.test_data import switch_data
from tests.world_models.test_train import tiny_model
from world_models.checkpoint import save_checkpoint
from world_models.evaluate import (
    DEFAULT_EVENTS,
    autoregressive_scores,
    evaluate_model,
    gate_event_table,
    predict,
)
from world_models.plots import plot_generalization_vs_time, plot_latents, plot_training_curves

GATES = torch.tensor([[1, 0, 0, 1, 0], [0, 0, 1, 0, 0]], dtype=torch.bool)
ONSETS = torch.tensor([[1, 0, 0, 0, 0], [0, 1, 0, 0, 0]], dtype=torch.bool)


def test_gate_event_table_by_hand():
    table = gate_event_table(GATES, ONSETS)
    # events at (0, 0) [gate open: hit] and (1, 1) [closed: miss]; 8 other inputs, 2 open
    assert table["counts"] == {
        "hits": 1, "misses": 1, "false_alarms": 2, "correct_rejections": 6, "event": 2,
        "no_event": 8,
    }  # fmt: skip
    assert (table["hits"], table["misses"]) == (0.5, 0.5)
    assert (table["false_alarms"], table["correct_rejections"]) == (0.25, 0.75)


def test_gate_event_table_window_and_edge_cases():
    table = gate_event_table(GATES, ONSETS, window=1)
    # (1, 2) opens one input after the event at (1, 1): a hit; (0, 1) and (1, 2) leave no-event
    assert table["counts"] == {
        "hits": 2, "misses": 0, "false_alarms": 1, "correct_rejections": 5, "event": 2,
        "no_event": 6,
    }  # fmt: skip
    empty = gate_event_table(GATES, torch.zeros_like(ONSETS))
    assert empty["hits"] is None and empty["false_alarms"] == 0.3
    with pytest.raises(ValueError, match=r"\[S, T\]"):
        gate_event_table(GATES, ONSETS[:, :3])
    with pytest.raises(ValueError, match="window"):
        gate_event_table(GATES, ONSETS, window=-1)


@pytest.mark.parametrize("model_type", ["gatelord", "gru"])
def test_evaluate_model_report(tmp_path, model_type):
    model = tiny_model(model_type)
    test, gen = switch_data(16, 10, seed=3), switch_data(8, 10, seed=4)
    path = tmp_path / "model.pt"
    save_checkpoint(path, model, task="rrc", summary={})
    report = evaluate_model(
        model, {"test": test, "generalization": gen}, event=DEFAULT_EVENTS["rrc"], task="rrc",
        checkpoint=path,
    )  # fmt: skip
    json.dumps(report)  # JSON-able
    assert report["schema_version"] == 1 and report["model_type"] == model_type
    assert report["checkpoint"]["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    split = report["splits"]["test"]
    scores = autoregressive_scores(model, test)
    assert split["mse"] == pytest.approx(scores["mse"])
    assert len(split["mse_per_step"]) == 10 and split["num_sequences"] == 16
    assert sum(split["mse_per_step"]) / 10 == pytest.approx(split["mse"])
    assert split["latent"]["dims_changed"] <= 4 and split["latent"]["reference"] == "h_0"
    if model_type == "gru":
        assert split["gates"] is None and split["gate_open_rate"] is None
        return
    gates = split["gates"]
    counts = gates["table"]["counts"]
    assert counts["event"] == 8 and counts["event"] + counts["no_event"] == 16 * 10
    assert counts["hits"] + counts["misses"] == counts["event"]
    assert 0 <= gates["dims_gate_active"] <= 4 and len(gates["dim_open_rate"]) == 4


def test_gate_statistics_match_a_hand_count():
    model = tiny_model("gatelord")
    data = switch_data(8, 10, seed=5)
    gates = predict(model, data, teacher_prob=1.0).gates > 0  # [S, T, L]
    report = evaluate_model(model, {"d": data}, event="controlled")["splits"]["d"]
    stats = report["gates"]
    assert stats["openings_per_sequence"] == pytest.approx(
        gates.any(2).sum(1).double().mean().item()
    )
    assert stats["open_rate"] == pytest.approx(gates.double().mean().item())
    expected = gate_event_table(gates.any(2), data.event_onsets("controlled"))
    assert stats["table"] == expected
    # a latent dim whose gate never opens never moves away from its start
    never = ~gates.any(dim=(0, 1))
    assert torch.all(torch.tensor(report["latent"]["max_change_per_dim"])[never] <= 1e-6)


@pytest.mark.parametrize("bias,rate", [(-100.0, 0.0), (100.0, 1.0)])
def test_forced_gates(bias, rate):
    model = tiny_model("gatelord")
    with torch.no_grad():
        model.core.cell.gr_biases[-1][0].fill_(bias)  # g's output bias: gates shut / wide open
    data = switch_data(8, 10, seed=5)
    split = evaluate_model(model, {"d": data}, event="controlled")["splits"]["d"]
    table = split["gates"]["table"]
    assert (table["hits"], table["false_alarms"]) == (rate, rate)
    assert split["gates"]["dims_gate_active"] == (4 if rate else 0)
    assert split["gate_open_rate"] == rate
    if not rate:
        assert split["latent"]["dims_changed"] == 0
        assert split["gates"]["openings_per_sequence"] == 0


def test_plots_write_pngs(tmp_path):
    data = switch_data(8, 10, seed=6)
    for model_type in ("gatelord", "gru"):
        path = plot_latents(
            tiny_model(model_type), data, [0, 5], tmp_path / f"lat_{model_type}.png",
            event="controlled",
        )  # fmt: skip
        assert path.stat().st_size > 1000
    history = [
        {"epoch": e, "wall_s": 2.0 * e, "train_s": 1.5 * e, "train_mse": 1 / e, "val_mse": 2 / e,
         "gen_mse": 3 / e, "gate_open_rate": 0.5 / e, "teacher_prob": 0.9**e}
        for e in range(1, 6)
    ]  # fmt: skip
    assert plot_training_curves(history, tmp_path / "curves.png").stat().st_size > 1000
    shifted = [dict(h, train_s=h["train_s"] * 1.2, gen_mse=h["gen_mse"] * 1.1) for h in history]
    path = plot_generalization_vs_time(
        {"gatelord": [history, shifted], "gru": [shifted]}, tmp_path / "gen.png"
    )
    assert path.stat().st_size > 1000
    with pytest.raises(ValueError, match="no history records"):
        plot_generalization_vs_time({"x": [[{"epoch": 1, "train_s": 1.0}]]}, tmp_path / "x.png")
