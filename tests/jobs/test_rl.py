"""jobs.rl and `gatelord rl`: train (checkpoint, resume), evaluate (zero-shot), learning."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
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


def test_learning_curves_start_where_the_episode_window_is_full(tmp_path):
    # the first update holds only the episodes that ended early: mostly successes
    rows = [(3, 1.0), (60, 0.4), (100, 0.2), (100, 0.5)]
    history = [{"frames": 100 * (i + 1), "episodes": n, "success": v, "return": v}
               for i, (n, v) in enumerate(rows)]
    write_json(tmp_path / "s0" / "log.json", {
        "config": {"env_id": "E", "cell": "lstm", "seed": 0}, "history": history})
    curve = learning_curves([tmp_path / "s0"])["E lstm"]
    assert curve["frames"] == [100, 200, 300, 400]
    assert np.isnan(curve["success_mean"][:2]).all() and np.isnan(curve["return_mean"][1])
    assert curve["success_mean"][2:] == pytest.approx([0.2, 0.5])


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


# --- zero-shot evaluations during training ----------------------------------------------------
ZERO_SHOT = ("--zero-shot-env", "MiniGrid-DoorKey-6x6-v0", "--zero-shot-every", "2",
             "--zero-shot-episodes", "3")


def _png_size(path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as image:
        return image.size


def test_zero_shot_rows_at_their_updates_kept_on_resume_and_plotted(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out, "--frames", "1536", "--cell", "lstm", *ZERO_SHOT) == 0
    capsys.readouterr()
    first = json.loads((out / "log.json").read_text())
    assert first["zero_shot"] == {"env": "MiniGrid-DoorKey-6x6-v0", "every": 2, "episodes": 3,
                                  "seed": 1_000_000_000}
    assert ["zero_shot" in row for row in first["history"]] == [False, True, False]
    row = first["history"][1]["zero_shot"]
    assert {k: row[k] for k in ("env", "episodes", "seed")} == {
        "env": "MiniGrid-DoorKey-6x6-v0", "episodes": 3, "seed": 1_000_000_000}
    assert 0 <= row["success"] <= 1 and 0 <= row["reward"] <= 1 and row["seconds"] > 0
    assert 1 <= row["length"] <= 360 and row["gate_openings"] is None  # 6x6's time limit
    # resumed to 5 updates: the earlier rows as they were, zero-shot rows at updates 2 and 4
    assert _train(out, "--frames", "2560", "--cell", "lstm", *ZERO_SHOT) == 0
    capsys.readouterr()
    history = json.loads((out / "log.json").read_text())["history"]
    assert history[:3] == first["history"]
    assert [i + 1 for i, r in enumerate(history) if "zero_shot" in r] == [2, 4]
    # the curves: the zero-shot panels below the training ones
    assert main(["rl", "plot", str(out), "--out", str(tmp_path / "zs.png")]) == 0
    assert "zero-shot on MiniGrid-DoorKey-6x6-v0: seeds [0]" in capsys.readouterr().out
    plain = tmp_path / "plain"
    assert _train(plain, "--frames", "512", "--cell", "lstm") == 0
    assert main(["rl", "plot", str(plain), "--out", str(tmp_path / "plain.png")]) == 0
    assert "zero-shot" not in capsys.readouterr().out
    assert "zero_shot" not in json.loads((plain / "log.json").read_text())
    (width, height), (width0, height0) = _png_size(tmp_path / "zs.png"), _png_size(
        tmp_path / "plain.png")
    assert width == width0 and height == 2 * height0


def test_zero_shot_evaluations_leave_the_training_bit_identical(tmp_path):
    """Zero-shot on Empty-6x6 (where an untrained policy succeeds at times) after every update:
    the same training as without, and the numbers `rl evaluate` gives for the checkpoint."""
    env = "MiniGrid-Empty-6x6-v0"
    config = ppo_config(cell="gatelord", num_envs=4, frames=1536, seed=1)
    train_rl(RLTrainJob(out=tmp_path / "plain", ppo=config))
    train_rl(RLTrainJob(out=tmp_path / "zs", ppo=config, zero_shot_env=env, zero_shot_every=1,
                        zero_shot_episodes=8))
    plain, zs = (json.loads((tmp_path / r / "log.json").read_text())["history"]
                 for r in ("plain", "zs"))
    assert all("zero_shot" in row for row in zs)

    def training(row):
        return {k: v for k, v in row.items() if k not in ("fps", "zero_shot")}

    assert [training(r) for r in zs] == [training(r) for r in plain]
    a, b = read_policy(tmp_path / "plain" / "policy.pt"), read_policy(tmp_path / "zs" / "policy.pt")
    assert torch.equal(a["rng"], b["rng"]) and a["progress"] == b["progress"]
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    for state_a, state_b in zip(a["optimizer"]["state"].values(),
                                b["optimizer"]["state"].values(), strict=True):
        assert all(torch.equal(state_a[k], state_b[k]) for k in state_a)
    # the last row's evaluation is `rl evaluate` of the final checkpoint with those seeds
    result = evaluate_rl(RLEvaluateJob(policy=tmp_path / "zs", env_id=env, episodes=8,
                                       seed=1_000_000_000))
    last = zs[-1]["zero_shot"]
    assert (last["success"], last["reward"], last["length"], last["gate_openings"]) == (
        result["success_rate"], result["mean_reward"], result["mean_length"],
        result["mean_gate_openings"])  # the gates: in eval mode, without the gate noise
    assert 0 < last["success"] < 1  # a comparison with some successes in it
    assert len({(r["zero_shot"]["reward"], r["zero_shot"]["length"]) for r in zs}) > 1


def test_isolated_rng_restores_every_global_generator():
    import random

    import numpy as np

    from core.rng import isolated_rng

    def draws():
        return torch.rand(3).tolist(), np.random.rand(3).tolist(), random.random()

    torch.manual_seed(0), np.random.seed(0), random.seed(0)
    expected = draws()
    torch.manual_seed(0), np.random.seed(0), random.seed(0)
    with isolated_rng():
        assert draws() == expected
        draws()
    assert draws() == expected


def test_zero_shot_curves_mean_and_std_over_the_seeds_that_have_them(tmp_path):
    from jobs.rl import plot_learning_curves

    def zs(success, reward):
        return {"env": "Z", "episodes": 20, "seed": 1_000_000_000, "success": success,
                "reward": reward}

    rows = {0: {200: zs(0.0, 0.0), 400: zs(0.5, 0.2), 600: zs(1.0, 0.9)},
            1: {200: zs(0.2, 0.1), 400: zs(0.7, 0.4)}, 2: {}}
    for seed, at in rows.items():
        history = [{"frames": f, "success": 0.5, "return": 0.1,
                    **({"zero_shot": at[f]} if f in at else {})} for f in range(100, 700, 100)]
        write_json(tmp_path / f"s{seed}" / "log.json", {
            "config": {"env_id": "E", "cell": "lstm", "seed": seed}, "history": history})
    curves = learning_curves([tmp_path / f"s{seed}" for seed in rows])
    curve = curves["E lstm"]["zero_shot"]["Z"]
    assert curve["frames"] == [200, 400] and curve["seeds"] == [0, 1]
    assert curve["episodes"] == [20, 20]
    assert curve["success_mean"] == pytest.approx([0.1, 0.6])
    assert curve["success_std"] == pytest.approx([0.1, 0.1])
    assert curve["reward_mean"] == pytest.approx([0.05, 0.3])
    assert curve["reward_std"] == pytest.approx([0.05, 0.1])
    assert "zero_shot" not in learning_curves([tmp_path / "s2"])["E lstm"]
    path = plot_learning_curves(curves, tmp_path / "curves.png")
    assert _png_size(path)[1] > _png_size(plot_learning_curves(
        learning_curves([tmp_path / "s2"]), tmp_path / "plain.png"))[1]


def test_zero_shot_flags_are_checked_before_training(tmp_path, capsys):
    assert _train(tmp_path / "a", "--zero-shot-every", "5") == 2
    assert "only with --zero-shot-env" in capsys.readouterr().err
    assert _train(tmp_path / "b", "--zero-shot-env", "MiniGrid-Nope-v0") == 2
    assert "MiniGrid-Nope-v0" in capsys.readouterr().err
    assert not (tmp_path / "b" / "policy.pt").exists()
    with pytest.raises(SystemExit):
        _train(tmp_path / "c", "--zero-shot-env", "MiniGrid-DoorKey-6x6-v0",
               "--zero-shot-episodes", "0")
    with pytest.raises(ValueError, match="zero_shot_every"):
        RLTrainJob(out=tmp_path, zero_shot_env="MiniGrid-DoorKey-6x6-v0", zero_shot_every=0)
