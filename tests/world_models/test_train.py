import json
import math

import pytest
import torch

from tests.world_models.test_data import switch_data
from world_models.checkpoint import load_checkpoint
from world_models.config import default_model_config
from world_models.data import SequenceData
from world_models.evaluate import autoregressive_scores
from world_models.model import build_model
from world_models.train import (
    GAP_EPOCHS,
    PLAN_EPOCHS,
    PLAN_SS_EPOCHS,
    TrainConfig,
    default_train_config,
    machine,
    resume_path,
    snapshot_path,
    train,
)


def tiny_model(model_type: str = "gatelord", seed: int = 0, **overrides):
    torch.manual_seed(seed)
    config = default_model_config(
        "rrc", model_type, obs_dim=2, act_dim=2, latent_dim=4, init_layers=(8,),
        pre_layers=(8,), **overrides,
    )  # fmt: skip
    return build_model(config)


def tiny_config(**overrides) -> TrainConfig:
    values = dict(
        epochs=6, lr=0.01, gate_lambda=1e-3, p_min=0.1, ss_decay=0.7, batch_size=16,
        balance_key="controlled", eval_every=2, seed=0,
    )  # fmt: skip
    values.update(overrides)
    return TrainConfig(**values)


@pytest.fixture(scope="module")
def splits():
    return switch_data(64, 10, seed=0), switch_data(64, 10, seed=1), switch_data(32, 10, seed=2)


def _run(tmp_path, splits, name, *, model_type="gatelord", stop_at=None, resume=False, **cfg):
    train_data, val_data, gen_data = splits
    model = tiny_model(model_type)
    seen = []

    def progress(info):
        seen.append(info)
        if info["epoch"] == stop_at:
            raise KeyboardInterrupt

    result = train(
        model, train_data, val_data, tiny_config(**cfg), out=tmp_path / name / "model.pt",
        task="toy", resume=resume, progress=progress, gen_data=gen_data,
    )  # fmt: skip
    return result, model, seen


def _assert_same_weights(a, b):
    for (key, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), key


def test_teacher_prob_schedule():
    cfg = tiny_config(ss_decay=0.9, p_min=0.3)
    assert [cfg.teacher_prob(i) for i in range(20)] == [max(0.9**i, 0.3) for i in range(20)]
    assert cfg.teacher_prob(0) == 1.0
    short = default_train_config("rrc", "gatelord", schedule="short", epochs=100)
    assert short.schedule == "short" and short.ss_decay < 0.998
    assert short.teacher_prob(39) > short.p_min == 0.02
    assert short.teacher_prob(41) == pytest.approx(0.02)
    paper = default_train_config("shepherd", "gru", schedule="paper")
    assert (paper.epochs, paper.ss_decay, paper.p_min, paper.lr) == (10000, 0.998, 0.05, 0.001)
    assert paper.balance_key is None and paper.gate_lambda == 1e-4
    rrc = default_train_config("rrc", "lstm", schedule="paper")
    assert (rrc.epochs, rrc.lr, rrc.gate_lambda, rrc.balance_key) == (
        5000,
        0.005,
        1e-3,
        "controlled",
    )
    gap = default_train_config("rrc", "gru", schedule="gap")
    assert (gap.epochs, gap.ss_decay, gap.schedule) == (GAP_EPOCHS, 0.998, "gap")
    with pytest.raises(ValueError, match=r"schedule 'gap' is defined for \['rrc'\] only"):
        default_train_config("shepherd", "gru", schedule="gap")
    plan = default_train_config("shepherd", "gatelord", schedule="plan")
    assert (plan.epochs, plan.eval_every, plan.p_min, plan.lr) == (2500, 10, 0.05, 0.001)
    assert (PLAN_EPOCHS, PLAN_SS_EPOCHS) == (2500, 400)
    assert plan.teacher_prob(399) > 0.05 and plan.teacher_prob(400) == pytest.approx(0.05)
    # the decay does not follow the epochs: a cut plan run is the same run
    assert default_train_config("shepherd", "gru", schedule="plan", epochs=80).ss_decay == (
        plan.ss_decay
    )
    with pytest.raises(ValueError, match=r"schedule 'plan' is defined for \['shepherd'\] only"):
        default_train_config("rrc", "gru", schedule="plan")
    assert default_train_config("rrc", "crnn").lr == 0.001
    assert default_train_config("rrc", "gru", ss_decay=0.99).ss_decay == 0.99


def test_billiard_schedules_and_regimes_follow_b2_and_table_1():
    paper = default_train_config("billiard", "gatelord", schedule="paper")
    assert (paper.epochs, paper.ss_decay, paper.p_min, paper.lr, paper.batch_size) == (
        5000, 0.998, 0.0, 0.0005, 128)  # B.2: p annealed to 0; Table 1 scheduled sampling
    assert paper.gate_lambda == 1e-3 and paper.teacher_prob(4999) < 1e-4
    short = default_train_config("billiard", "gru")
    assert (short.epochs, short.eval_every, short.p_min) == (300, 10, 0.0)
    # p reaches the paper's p at 40% of its run (0.998 ** 2000) at 40% of the short run
    assert short.teacher_prob(120) == pytest.approx(0.998**2000, rel=1e-9)
    assert short.teacher_prob(119) > 0.998**2000 > short.teacher_prob(121)
    for model, lr in (("gatelord", 0.001), ("lstm", 0.001), ("gru", 0.001), ("elman", 0.00005)):
        teacher = default_train_config("billiard", model, regime="teacher")
        assert (teacher.lr, teacher.p_min, teacher.ss_decay) == (lr, 1.0, 1.0), model
        assert teacher.teacher_prob(299) == 1.0
        assert default_train_config("billiard", model).lr == 0.0005
    rrc_teacher = default_train_config("rrc", "gru", regime="teacher")  # other tasks: same lr
    assert (rrc_teacher.lr, rrc_teacher.p_min) == (0.005, 1.0)
    with pytest.raises(ValueError, match=r"regime must be one of \('scheduled', 'teacher'\)"):
        default_train_config("billiard", "gru", regime="teachers")


def test_ss_offset_continues_the_decay_and_is_left_out_of_old_configs():
    cfg = tiny_config(ss_decay=0.9, p_min=0.3, ss_offset=5)
    assert [cfg.teacher_prob(i) for i in range(8)] == [max(0.9 ** (i + 5), 0.3) for i in range(8)]
    assert cfg.teacher_prob(0) == pytest.approx(0.9**5) and cfg.to_dict()["ss_offset"] == 5
    plain = tiny_config()
    assert "ss_offset" not in plain.to_dict()  # hashes of earlier configs stay the same
    assert TrainConfig.from_dict(plain.to_dict()) == plain
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="ss_offset must be an int >= 0, got -1"):
        tiny_config(ss_offset=-1)


def test_resume_refuses_a_changed_ss_offset(tmp_path, splits):
    _run(tmp_path, splits, "a", epochs=2)
    with pytest.raises(ValueError, match="ss_offset: None -> 3"):
        _run(tmp_path, splits, "a", epochs=4, ss_offset=3, resume=True)
    _run(tmp_path, splits, "a", epochs=4, resume=True)  # only the length changed: resumes


def test_config_validation():
    with pytest.raises(ValueError, match="p_min"):
        tiny_config(p_min=1.5)
    with pytest.raises(ValueError, match="schedule must be one of"):
        tiny_config(schedule="long")
    with pytest.raises(ValueError, match="task must be one of"):
        default_train_config("pong", "gru")
    with pytest.raises(ValueError, match="model_type"):
        default_train_config("rrc", "transformer")
    with pytest.raises(ValueError, match="unknown TrainConfig fields"):
        default_train_config("rrc", "gru", learning_rate=1.0)
    cfg = tiny_config(snapshots=(4, 2))
    assert cfg.snapshots == (2, 4)
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match=r"multiples of eval_every \(2\), got \[3\]"):
        tiny_config(snapshots=(3, 4))


def test_snapshots_are_the_best_checkpoint_of_the_cut_run(tmp_path, splits):
    long, _, _ = _run(tmp_path, splits, "long", epochs=6, eval_every=2, snapshots=(2, 4))
    cut, _, _ = _run(tmp_path, splits, "cut", epochs=4, eval_every=2)
    assert not snapshot_path(long.checkpoint, 6).exists()
    assert snapshot_path(long.checkpoint, 4).name == "model.e4.pt"
    snap, _ = load_checkpoint(snapshot_path(long.checkpoint, 4))
    best_of_cut, _ = load_checkpoint(cut.checkpoint)
    _assert_same_weights(snap, best_of_cut)
    assert snapshot_path(long.checkpoint, 2).is_file()


@pytest.mark.parametrize("model_type", ["gatelord", "gru"])
def test_training_reduces_val_mse_and_writes_files(tmp_path, splits, model_type):
    before = autoregressive_scores(tiny_model(model_type), splits[1])["mse"]
    result, _, seen = _run(tmp_path, splits, "run", model_type=model_type, epochs=8)
    assert result.best_val_mse < 0.7 * before
    assert [h["epoch"] for h in result.history] == [2, 4, 6, 8]
    assert [s["epoch"] for s in seen] == list(range(1, 9))
    assert all(h["gen_mse"] is not None and h["train_s"] <= h["wall_s"] for h in result.history)
    gate_rates = [h["gate_open_rate"] for h in result.history]
    assert (
        all(r is None for r in gate_rates)
        if model_type == "gru"
        else all(0 <= r <= 1 for r in gate_rates)
    )
    lines = result.metrics_path.read_text().splitlines()
    assert [json.loads(line) for line in lines] == result.history
    model, meta = load_checkpoint(result.checkpoint, task="toy")
    summary = meta["summary"]
    assert summary["complete"] and summary["epochs"] == 8 and summary["history_len"] == 4
    assert summary["best_epoch"] == result.best_epoch
    assert summary["val_mse"] == pytest.approx(autoregressive_scores(model, splits[1])["mse"])
    assert result.seconds_per_epoch > 0


def test_same_seed_same_weights(tmp_path, splits):
    _, first, _ = _run(tmp_path, splits, "a", epochs=3)
    _, second, _ = _run(tmp_path, splits, "b", epochs=3)
    _assert_same_weights(first, second)
    _, other, _ = _run(tmp_path, splits, "c", epochs=3, seed=1)
    assert any(
        not torch.equal(x, y) for x, y in zip(first.parameters(), other.parameters(), strict=True)
    )


def test_evaluation_cadence_and_planned_epochs_do_not_change_the_weights(tmp_path, splits):
    # evaluation draws no random numbers, so a run cut at N epochs is the first N epochs of a
    # longer run (the "gap" schedule is the paper schedule cut short)
    _, short, _ = _run(tmp_path, splits, "a", epochs=4, eval_every=1)
    _, rare_eval, _ = _run(tmp_path, splits, "b", epochs=4, eval_every=4)
    _assert_same_weights(short, rare_eval)
    longer = tiny_model()

    def stop_after_4(info):
        if info["epoch"] == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(
            longer, splits[0], splits[1], tiny_config(epochs=6, eval_every=3),
            out=tmp_path / "c" / "model.pt", task="toy", progress=stop_after_4,
        )  # fmt: skip
    _assert_same_weights(short, longer)


def test_resume_after_interrupt_matches_uninterrupted_run(tmp_path, splits):
    full, full_model, _ = _run(tmp_path, splits, "full")
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, splits, "cut", stop_at=3)
    out = tmp_path / "cut" / "model.pt"
    assert resume_path(out).is_file()
    assert sorted(p.name for p in out.parent.iterdir()) == [
        "metrics.jsonl",
        "model.pt",
        "model.state.pt",
    ]  # no temporary files left behind
    # the checkpoint left by the interrupt loads and holds the best of the evaluations so far
    model, meta = load_checkpoint(out, task="toy")
    records = [json.loads(line) for line in (out.parent / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records] == [2]
    assert meta["summary"]["best_epoch"] == min(records, key=lambda r: r["val_mse"])["epoch"]
    assert not meta["summary"]["complete"]
    score = autoregressive_scores(model, splits[1])["mse"]
    assert score == pytest.approx(meta["summary"]["val_mse"])
    resumed, resumed_model, seen = _run(tmp_path, splits, "cut", resume=True)
    assert [s["epoch"] for s in seen] == [3, 4, 5, 6]
    _assert_same_weights(full_model, resumed_model)
    for a, b in zip(full.history, resumed.history, strict=True):
        assert (a["epoch"], a["val_mse"], a["train_loss"]) == (
            b["epoch"],
            b["val_mse"],
            b["train_loss"],
        )
    assert resumed.best_epoch == full.best_epoch


def test_resume_checks(tmp_path, splits):
    with pytest.raises(FileNotFoundError, match="no resume file"):
        _run(tmp_path, splits, "none", resume=True)
    _run(tmp_path, splits, "done", epochs=2)
    with pytest.raises(ValueError, match="lr"):
        _run(tmp_path, splits, "done", epochs=2, resume=True, lr=0.5)
    # resuming with more epochs extends the run
    extended, _, seen = _run(tmp_path, splits, "done", epochs=4, resume=True)
    assert [s["epoch"] for s in seen] == [3, 4] and extended.epochs_completed == 4
    assert math.isfinite(extended.best_val_mse)


@pytest.mark.slow
@pytest.mark.parametrize("model_type", ["gatelord", "gru", "lstm"])
def test_seconds_per_epoch_rrc_size(tmp_path, model_type, record_property):
    """Records (does not assert) s/epoch of the RRC-size model on 6.4k x 50 random sequences."""
    gen = torch.Generator().manual_seed(0)
    obs = torch.rand(6400, 51, 4, generator=gen) * 2 - 1
    controlled = torch.zeros(6400, 51, dtype=torch.bool)
    controlled[:3200, 25:] = True
    data = SequenceData(
        obs, torch.rand(6400, 50, 2, generator=gen) * 2 - 1, {"controlled": controlled}
    )
    torch.manual_seed(0)
    model = build_model(default_model_config("rrc", model_type))
    config = default_train_config("rrc", model_type, epochs=3, eval_every=3)
    result = train(model, data, data, config, out=tmp_path / "model.pt", task="rrc")
    record_property("seconds_per_epoch", result.seconds_per_epoch)
    print(f"{model_type} ({model.config.impl}): {result.seconds_per_epoch:.2f} s/epoch")


def test_summary_records_the_machine_of_every_leg(tmp_path, splits):
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, splits, "legs", stop_at=3)  # the resume file is at epoch 2
    out = tmp_path / "legs" / "model.pt"
    cut_state = torch.load(resume_path(out), weights_only=True)
    here = machine()
    assert set(here) == {"cpu", "cpu_capability", "torch"}
    assert here["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert here["torch"] == str(torch.__version__) and type(here["torch"]) is str
    assert cut_state["legs"] == [{"from_epoch": 0, **here}]
    _run(tmp_path, splits, "legs", resume=True)
    legs = load_checkpoint(out, task="toy")[1]["summary"]["legs"]
    assert legs == [{"from_epoch": 0, **here}, {"from_epoch": 2, **here}]
    # a resume file from before legs were kept continues with the legs from there on
    del cut_state["legs"]
    cut_state["best_val_mse"] = math.inf  # so that the resumed leg writes the checkpoint
    torch.save(cut_state, resume_path(out))
    _run(tmp_path, splits, "legs", resume=True)
    assert load_checkpoint(out, task="toy")[1]["summary"]["legs"] == [{"from_epoch": 2, **here}]
