"""jobs.rl and `gatelord rl`: train (checkpoint, resume), evaluate (zero-shot), learning."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from cli import main
from core.files import write_json
from jobs.rl import (
    RLEvaluateJob,
    RLTrainJob,
    evaluate_rl,
    learning_curves,
    ppo_config,
    record_episodes,
    train_rl,
)
from rl.checkpoint import PolicyCheckpointError, model_from, read_policy


def _train(out, *extra):
    return main(["rl", "train", "--env", "MiniGrid-DoorKey-5x5-v0", "--envs", "4",
                 "--out", str(out), "--checkpoint-every", "1", *extra])


def test_train_checkpoint_resume_and_evaluate(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out, "--frames", "1024", "--cell", "gatelord") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 1024 and summary["updates"] == 2 and not summary["resumed"]
    log = json.loads((out / "log.json").read_text())
    assert [row["frames"] for row in log["history"]] == [512, 1024]
    for row in log["history"]:
        for key in ("policy_loss", "value_loss", "entropy", "gate_reg", "grad_norm"):
            assert math.isfinite(row[key]), key
    data = read_policy(out / "policy.pt")
    assert data["progress"] == {"updates": 2, "passes": 8, "frames": 1024}
    assert data["config"]["cell"] == "gatelord" and data["config"]["num_envs"] == 4
    model = model_from(data)
    assert not model.training
    for key, value in model.state_dict().items():
        assert torch.equal(value, data["state_dict"][key])
    # resume: more frames continue from the checkpoint
    assert _train(out, "--frames", "1536", "--cell", "gatelord") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["resumed"] and summary["updates"] == 3
    assert len(json.loads((out / "log.json").read_text())["history"]) == 3
    # other settings in the same folder are refused
    assert _train(out, "--frames", "2048", "--cell", "lstm") == 2
    assert "other settings" in capsys.readouterr().err
    # evaluate, on the training env and zero-shot on a larger one
    assert main(["rl", "evaluate", "--policy", str(out), "--episodes", "6",
                 "--env", "MiniGrid-DoorKey-6x6-v0", "--json", str(tmp_path / "ev.json")]) == 0
    printed = json.loads(capsys.readouterr().out)
    stored = json.loads((tmp_path / "ev.json").read_text())
    assert printed["env_id"] == "MiniGrid-DoorKey-6x6-v0"
    assert printed["trained_on"] == "MiniGrid-DoorKey-5x5-v0" and printed["episodes"] == 6
    assert 0.0 <= printed["success_rate"] <= 1.0 and printed["mean_gate_openings"] > 0
    assert len(stored["returns"]) == 6
    assert printed["success_rate"] == sum(r > 0 for r in stored["returns"]) / 6
    assert main(["rl", "plot", str(out), "--out", str(tmp_path / "curves.png")]) == 0
    assert (tmp_path / "curves.png").stat().st_size > 0
    assert "MiniGrid-DoorKey-5x5-v0 gatelord: seeds [0]" in capsys.readouterr().out


def test_learning_curves_mean_and_std_over_seeds(tmp_path):
    for seed, success in ((0, [0.0, 0.5, 1.0]), (1, [0.2, 0.7])):
        history = [{"frames": 100 * (i + 1), "success": v, "return": v / 2}
                   for i, v in enumerate(success)]
        write_json(tmp_path / f"s{seed}" / "log.json", {
            "config": {"env_id": "E", "cell": "lstm", "seed": seed}, "history": history})
    curves = learning_curves([tmp_path / "s0", tmp_path / "s1"])
    curve = curves["E lstm"]
    assert curve["frames"] == [100, 200] and curve["seeds"] == [0, 1]
    assert curve["success_mean"] == pytest.approx([0.1, 0.6])
    assert curve["success_std"] == pytest.approx([0.1, 0.1])
    assert curve["return_mean"] == pytest.approx([0.05, 0.3])
    with pytest.raises(ValueError, match="no training log"):
        learning_curves([tmp_path])


def test_evaluate_is_seeded_and_gates_only_for_gatelord(tmp_path):
    out = tmp_path / "lstm"
    train_rl(RLTrainJob(out=out, ppo=ppo_config(cell="lstm", num_envs=2, frames=256)))
    job = RLEvaluateJob(policy=out / "policy.pt", episodes=5, parallel=3, max_steps=30)
    a, b = evaluate_rl(job), evaluate_rl(job)
    assert a == b and a["mean_gate_openings"] is None
    assert 1 <= a["mean_length"] <= 30 and len(a["returns"]) == 5
    # the GIF's episodes are evaluate_rl's with one environment
    one = evaluate_rl(dataclasses.replace(job, episodes=2, parallel=1, max_steps=6))
    gif = record_episodes(out, tmp_path / "ep.gif", episodes=2, max_steps=6)
    assert gif["returns"] == one["returns"]
    assert sum(gif["lengths"]) == 2 * one["mean_length"]
    assert gif["frames"] == sum(gif["lengths"]) + 2
    from PIL import Image

    with Image.open(tmp_path / "ep.gif") as image:  # Pillow merges repeated frames
        assert 1 < image.n_frames <= gif["frames"]


@pytest.mark.parametrize(("env", "message"), [("MiniGrid-Nope-v0", "cannot make"),
                                               ("CartPole-v1", "not a MiniGrid")])
def test_a_bad_env_id_is_one_line_exit_2(tmp_path, capsys, env, message):
    assert main(["rl", "train", "--env", env, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_a_file_with_pickled_code_is_refused(tmp_path):
    path = tmp_path / "policy.pt"
    torch.save({"kind": "rl-policy", "x": torch.nn.Linear(2, 2)}, path)
    with pytest.raises(PolicyCheckpointError, match="pickled"):
        read_policy(path)
    with pytest.raises(PolicyCheckpointError, match="does not exist"):
        read_policy(tmp_path / "missing.pt")


@pytest.mark.slow
@pytest.mark.parametrize("cell", ["gatelord", "lstm"])
def test_learns_doorkey_5x5_from_scratch(tmp_path, cell):
    summary = train_rl(RLTrainJob(out=tmp_path / cell,
                                  ppo=ppo_config(cell=cell, frames=FRAMES_5X5, seed=0)))
    result = evaluate_rl(RLEvaluateJob(policy=tmp_path / cell, episodes=100))
    assert summary["success"] >= 0.9
    assert result["success_rate"] >= 0.9 and result["mean_reward"] >= 0.5


FRAMES_5X5 = 200_000


def _read_rrd(path) -> dict[str, list]:
    """Entity path -> its rows as (step, value) (value: the scalar, or None for other data)."""
    import rerun.chunk as rc

    entities: dict[str, list] = {}
    for chunk in rc.RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        steps = (batch.column("step").to_pylist() if "step" in names
                 else [None] * chunk.num_rows)
        values = (batch.column("Scalars:scalars").to_pylist() if "Scalars:scalars" in names
                  else [None] * chunk.num_rows)
        entities.setdefault(chunk.entity_path, []).extend(
            (step, None if value is None else value[0])
            for step, value in zip(steps, values, strict=True))
    return entities


def test_episodes_as_mp4_and_rerun_recording(tmp_path, capsys):
    import imageio.v2 as imageio

    out = tmp_path / "gl"
    train_rl(RLTrainJob(out=out, ppo=ppo_config(cell="gatelord", num_envs=2, frames=256)))
    one = evaluate_rl(RLEvaluateJob(policy=out, episodes=2, parallel=1, max_steps=7))
    rec = record_episodes(out, tmp_path / "ep.mp4", rerun=tmp_path / "ep.rrd", episodes=2,
                          max_steps=7)
    assert rec["returns"] == one["returns"] and rec["lengths"] == [7, 7]
    assert rec["frames"] == 16  # 7 steps + the first frame, twice
    with imageio.get_reader(tmp_path / "ep.mp4", format="FFMPEG") as reader:
        assert reader.count_frames() == rec["frames"]
        frame = reader.get_data(0)
    assert frame.shape == (160, 160, 3)  # DoorKey-5x5 at MiniGrid's 32-pixel tiles
    entities = _read_rrd(tmp_path / "ep.rrd")
    for k, length in enumerate(rec["lengths"]):
        root = f"/episode_{k:03d}"
        assert [s for s, _ in entities[f"{root}/env/frame"]] == list(range(length + 1))
        assert len(entities[f"{root}/agent/view"]) == length + 1
        for name in ("agent/action", "agent/value", "env/reward", "env/return",
                     "agent/gates_open", "agent/gates", "agent/action_name"):
            assert [s for s, _ in entities[f"{root}/{name}"]] == list(range(1, length + 1))
        assert all(0 <= a <= 6 for _, a in entities[f"{root}/agent/action"])
        assert all(0 <= g <= 64 for _, g in entities[f"{root}/agent/gates_open"])
        assert entities[f"{root}/env/return"][-1][1] == pytest.approx(rec["returns"][k])
        assert f"{root}/outcome" in entities and f"{root}/seed" in entities
    # an LSTM policy has no gates to log; a GIF through --video; a bad suffix is refused early
    lstm = tmp_path / "lstm"
    train_rl(RLTrainJob(out=lstm, ppo=ppo_config(cell="lstm", num_envs=2, frames=256)))
    assert main(["rl", "evaluate", "--policy", str(lstm), "--episodes", "1", "--video",
                 str(tmp_path / "v.gif"), "--rerun", str(tmp_path / "v.rrd"),
                 "--video-episodes", "1"]) == 0
    capsys.readouterr()
    assert (tmp_path / "v.gif").stat().st_size > 0
    entities = _read_rrd(tmp_path / "v.rrd")
    assert "/episode_000/env/frame" in entities and "/episode_000/agent/gates_open" not in entities
    assert "/episode_001/env/frame" not in entities
    assert main(["rl", "evaluate", "--policy", str(lstm), "--video", str(tmp_path / "v.avi")]) == 2
    assert ".gif or an .mp4" in capsys.readouterr().err


def test_adam_eps_and_grad_clip_flags_reach_the_run(tmp_path):
    out = tmp_path / "run"
    assert _train(out, "--frames", "512", "--cell", "lstm", "--adam-eps", "1e-8",
                  "--max-grad-norm", "0.5") == 0
    config = json.loads((out / "log.json").read_text())["config"]
    assert config["adam_eps"] == 1e-8 and config["max_grad_norm"] == 0.5


@pytest.mark.parametrize("value", ["0", "-1e-8", "inf", "abc"])
def test_a_non_positive_adam_eps_is_refused(tmp_path, capsys, value):
    with pytest.raises(SystemExit):
        _train(tmp_path / "run", f"--adam-eps={value}")
    assert "expected a positive number" in capsys.readouterr().err
