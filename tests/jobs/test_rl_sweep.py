"""RL cells in `gatelord sweep` and `gatelord table`: the grid, a tiny grid end to end, resuming
a killed cell (locally and on Ray), and the RL tables on hand-made logs."""

from __future__ import annotations

import gzip
import json
import shutil
import threading
from pathlib import Path

import pytest
import torch

from cli import main
from core.files import write_json
from core.locks import FolderLock
from jobs.aggregate import sweep_tables
from jobs.cell import cell_status, partial_dir, read_record, run_cell
from jobs.grid import SweepError, SweepSpec, expand_grid, load_sweep_file
from jobs.rl_sweep import (
    RLCell,
    archive_cell,
    keep_partial,
    partial_frames,
    read_log,
    restore_partials,
)
from jobs.rl_tables import frames_to_success, mann_whitney, rl_rows, rl_tests
from jobs.sweep import run_sweep
from rl.checkpoint import read_policy
from tests.jobs.helpers import RL_FAST, crash_rl_once, make_rl_cells, parse

ENV, ZERO = "MiniGrid-DoorKey-5x5-v0", "MiniGrid-DoorKey-6x6-v0"


def _toml(path: Path, out: Path, *, seeds="[0, 1]") -> Path:
    settings = "\n".join(f"{k} = {v}" for k, v in RL_FAST.items() if k != "zero_shot")
    path.write_text(f"""
[grid]
envs = ["{ENV}"]
models = ["gatelord", "lstm"]
seeds = {seeds}
out = "{out}"

[settings]
{settings}

[settings.zero_shot]
"{ENV}" = "{ZERO}"
""")
    return path


# --- the grid ---------------------------------------------------------------------------------
def test_rl_grid_resolves_per_env_tables_variants_and_overrides(tmp_path):
    path = tmp_path / "g.toml"
    path.write_text(f"""
[grid]
envs = ["{ENV}", "{ZERO}"]
models = ["lstm", "gatelord"]
seeds = "0-1"
[settings]
num_envs = 4
[settings.frames]
"{ENV}" = 3e3
[settings.zero_shot]
"{ENV}" = "MiniGrid-DoorKey-8x8-v0"
[variants.base]
[variants.slow]
envs = ["{ZERO}"]
models = ["lstm"]
lr = 0.0005
""")
    cells = expand_grid(load_sweep_file(path))
    assert [c.name for c in cells[:5]] == [
        f"{ENV}-lstm-base-s0", f"{ENV}-gatelord-base-s0", f"{ZERO}-lstm-base-s0",
        f"{ZERO}-gatelord-base-s0", f"{ZERO}-lstm-slow-s0"]  # fmt: skip
    assert len(cells) == 10 and all(isinstance(c, RLCell) for c in cells)
    by_name = {c.name: c for c in cells}
    five = by_name[f"{ENV}-gatelord-base-s1"].ppo_config()
    assert (five.env_id, five.cell, five.seed, five.frames, five.num_envs, five.lr) == (
        ENV, "gatelord", 1, 3000, 4, 1e-3)
    six = by_name[f"{ZERO}-lstm-slow-s0"]
    assert six.ppo_config().frames == 200_000 and six.ppo_config().lr == 0.0005  # the default
    assert six.label == "lstm-slow" and six.eval_options()["envs"] == [ZERO]
    assert by_name[f"{ENV}-lstm-base-s0"].eval_options() == {
        "envs": [ENV, "MiniGrid-DoorKey-8x8-v0"], "episodes": 100, "seed": 1_000_000,
        "max_steps": None}
    # --set frames=N beats the table; seeds and cell types change the training hash only
    spec = load_sweep_file(path)
    short = expand_grid(SweepSpec(**{**spec.__dict__, "overrides": {"frames": 1000}}))
    assert {c.ppo_config().frames for c in short} == {1000}
    hashes = {c.name: c.hashes() for c in cells}
    assert len({h["train"] for h in hashes.values()}) == 10
    assert hashes[f"{ENV}-lstm-base-s0"] == by_name[f"{ENV}-lstm-base-s0"].hashes()  # stable
    # checkpoint_every is not part of the hash, eval settings only of the evaluation's
    cell = by_name[f"{ENV}-lstm-base-s0"]
    other = RLCell(env=cell.env, model=cell.model, variant=cell.variant, seed=cell.seed,
                   settings={**cell.settings, "checkpoint_every": 3, "eval_episodes": 7})
    assert other.hashes()["train"] == cell.hashes()["train"]
    assert other.hashes()["evaluate"] != cell.hashes()["evaluate"]
    none = RLCell(env=ENV, model="lstm", variant="base", seed=0, settings={"eval_episodes": 0})
    assert none.hashes()["evaluate"] is None and none.stage_settings()["evaluate"] is None


@pytest.mark.parametrize(("changes", "message"), [
    ({"envs": ("MiniGrid-Nope-v0",)}, "cannot make environment"),
    ({"models": ("elman",)}, "unknown cell type 'elman'"),
    ({"settings": {"frame": 10}}, "did you mean 'frames'"),
    ({"settings": {"frames": "many"}}, "frames must be a whole number"),
    ({"settings": {"zero_shot": {ENV: "MiniGrid-Nope-v0"}}}, "MiniGrid-Nope-v0"),
    ({"settings": {"steps_per_env": 33}}, "multiple of recurrence"),
    ({"tasks": ("rrc",)}, "not both"),
    ({"data": {"*": "data/x"}}, "takes no data"),
])
def test_rl_grid_errors_name_the_problem(changes, message):
    spec = SweepSpec(**{"envs": (ENV,), "models": ("lstm",), "seeds": (0,), **changes})
    with pytest.raises(SweepError, match=message):
        expand_grid(spec)


# --- end to end -------------------------------------------------------------------------------
def test_tiny_grid_through_sweep_then_table(tmp_path, capsys):
    out = tmp_path / "sweep"
    config = _toml(tmp_path / "tiny.toml", out)
    args = parse(["--config", str(config), "--backend", "local"])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "4 cells, 0 done before, 4 finished now, 0 failed" in printed
    assert "## Reinforcement learning (4 cells" in printed and "## Between cell types" in printed
    names = [f"{ENV}-{m}-base-s{s}" for s in (0, 1) for m in ("gatelord", "lstm")]
    for name in names:
        record = read_record(out / name)
        assert record["cell_kind"] == "rl" and set(record["stages"]) == {"train", "evaluate"}
        assert set(record["stages"]["train"]["files"]) == {"policy.pt", "log.json"}
        assert record["summary"]["frames"] == 1024 and not record["stages"]["train"]["resumed"]
        log = json.loads((out / name / "log.json").read_text())
        assert [row["frames"] for row in log["history"]] == [128 * k for k in range(1, 9)]
        assert read_policy(out / name / "policy.pt")["progress"]["frames"] == 1024
        evaluations = json.loads((out / name / "eval.json").read_text())["evaluations"]
        assert list(evaluations) == [ENV, ZERO]
        assert [e["episodes"] for e in evaluations.values()] == [5, 5]
        assert record["summary"]["zero_shot"] == {ZERO: evaluations[ZERO]["success_rate"]}
    tables = out / "tables"
    assert {p.name for p in tables.iterdir()} == {
        "rl.md", "rl.csv", "rl-tests.md", "cost.md", f"learning-curves-{ENV}.png"}
    row = (tables / "rl.md").read_text().splitlines()[2]
    assert row.startswith("| DoorKey-5x5-v0 | gatelord | base | 2 | 1,024 | ")
    assert "DoorKey-6x6-v0: " in row
    assert "| DoorKey-5x5-v0 | lstm | gatelord | 2 vs 2 |" in (tables / "rl-tests.md").read_text()
    assert "| all | | | 4 |" in (tables / "cost.md").read_text()

    # kept as archive/sweeps/minigrid keeps cells (no policy, the log gzipped): the same tables
    kept = tmp_path / "kept"
    for name in names:
        assert archive_cell(out / name, kept) == kept / name
    assert sorted(p.name for p in (kept / names[0]).iterdir()) == [
        "cell.json", "eval.json", "log.json.gz"]  # fmt: skip
    assert gzip.decompress((kept / names[0] / "log.json.gz").read_bytes()) == (
        out / names[0] / "log.json").read_bytes()  # fmt: skip
    gz = kept / names[0] / "log.json.gz"
    first = gz.read_bytes()
    shutil.rmtree(kept / names[0])
    archive_cell(out / names[0], kept)  # again: the same bytes (no timestamp in the gzip)
    assert gz.read_bytes() == first
    stamp = gz.stat().st_mtime_ns
    archive_cell(out / names[0], kept)  # kept already with the same files: left as it is
    assert gz.stat().st_mtime_ns == stamp
    assert read_log(kept / names[0]) == json.loads((out / names[0] / "log.json").read_text())
    assert main(["table", str(kept), "--out", str(tmp_path / "kept-tables")]) == 0
    capsys.readouterr()
    assert (tmp_path / "kept-tables" / "rl.md").read_text() == (tables / "rl.md").read_text()
    assert (tmp_path / "kept-tables" / "rl-tests.md").read_text() == (
        tables / "rl-tests.md").read_text()  # fmt: skip
    bad = tmp_path / "bad" / names[0]
    shutil.copytree(out / names[0], bad)
    with (bad / "log.json").open("a") as f:
        f.write(" ")
    with pytest.raises(SweepError, match=r"log\.json: its SHA-256 is not the one"):
        archive_cell(bad, kept)
    with pytest.raises(SweepError, match="not a finished RL cell"):
        archive_cell(tmp_path, kept)
    with pytest.raises(SweepError, match=r"log\.json: missing"):  # a kept copy is not a source
        archive_cell(kept / names[0], tmp_path / "again")

    # the rerun skips every cell; other settings make them stale
    stamp = (out / names[0] / "cell.json").stat().st_mtime_ns
    assert args.func(parse(["--config", str(config), "--backend", "local", "--no-tables"])) == 0
    assert "4 done before, 0 finished now" in capsys.readouterr().out
    assert (out / names[0] / "cell.json").stat().st_mtime_ns == stamp
    args = parse(["--config", str(config), "--set", "frames=2048", "--dry-run"])
    assert args.func(args) == 0
    assert "4 cells: 0 done, 4 stale, 0 partial, 0 new" in capsys.readouterr().out

    # `gatelord table` again, another success rate: none of these runs reached 0.01 either
    # (the window of 100 episodes is never full in 1024 frames of 40-step episodes)
    assert main(["table", str(out), "--success-rate", "0.01", "--out", str(tmp_path / "t")]) == 0
    assert "| 0/2 | > 1,024 |" in capsys.readouterr().out
    assert main(["table", str(out), "--success-rate", "1.5"]) == 2


def test_new_eval_settings_keep_the_training(tmp_path):
    out = tmp_path / "sweep"
    (cell,) = make_rl_cells(models=("lstm",))
    assert run_cell(cell, out)["status"] == "done"
    policy = read_record(out / cell.name)["stages"]["train"]["files"]["policy.pt"]
    (more,) = make_rl_cells(models=("lstm",), eval_episodes=3, zero_shot=[])
    assert cell_status(more, out) == "stale"
    assert run_cell(more, out)["status"] == "done"
    record = read_record(out / more.name)
    assert record["stages"]["train"]["reused"] and record["stages"]["train"]["files"]["policy.pt"] \
        == policy  # fmt: skip
    evaluations = json.loads((out / more.name / "eval.json").read_text())["evaluations"]
    assert list(evaluations) == [ENV] and evaluations[ENV]["episodes"] == 3


def test_an_interrupted_cell_resumes_from_its_policy(tmp_path):
    cells = make_rl_cells(models=("gru",))
    out = tmp_path / "sweep"

    def stop_in_update_3(cell, out_dir):
        def on_progress(stage, info):
            if stage == "train" and info.get("frames", 0) >= 3 * 128:
                raise KeyboardInterrupt

        return run_cell(cell, out_dir, on_progress=on_progress)

    result = run_sweep(cells, out, backend="local", runner=stop_in_update_3, show_progress=False)
    assert result.interrupted and not result.done
    work = partial_dir(out, cells[0])
    assert cell_status(cells[0], out) == "partial"
    assert read_policy(work / "policy.pt")["progress"]["updates"] == 2  # the last checkpoint
    # kept in git for another machine (archive/sweeps/minigrid/.partial), restored there
    kept = keep_partial(work, tmp_path / "kept")
    assert kept == tmp_path / "kept" / ".partial" / cells[0].name
    assert sorted(p.name for p in kept.iterdir()) == ["log.json", "policy.pt", "stages.json"]
    other = tmp_path / "other-machine"
    assert restore_partials(tmp_path / "kept", other) == [cells[0].name]
    assert restore_partials(tmp_path / "kept", other) == []  # in flight there already
    result = run_sweep(cells, other, backend="local", show_progress=False)
    assert result.done[0]["attempt"] == 2 and read_record(other / cells[0].name)["stages"][
        "train"]["resumed"]  # fmt: skip
    assert restore_partials(tmp_path / "kept", other) == []  # finished there
    # a copy further on is never replaced by one behind it, either way
    assert keep_partial(work, tmp_path / "kept") is None  # the kept copy is as far on
    behind = tmp_path / "behind"
    assert restore_partials(tmp_path / "kept", behind) == [cells[0].name]
    local = behind / ".partial" / cells[0].name
    data = read_policy(local / "policy.pt")
    torch.save({**data, "progress": {**data["progress"], "frames": 128}}, local / "policy.pt")
    log = json.loads((local / "log.json").read_text())
    write_json(local / "log.json", {**log, "history": log["history"][:1]})
    assert partial_frames(local) == 128
    assert keep_partial(local, tmp_path / "kept") is None and partial_frames(kept) == 256
    assert restore_partials(tmp_path / "kept", behind) == [cells[0].name]  # further on: replaced
    assert partial_frames(local) == 256 and not list(local.parent.glob(".*"))  # no staging left
    log = json.loads((work / "log.json").read_text())
    write_json(work / "log.json", {**log, "history": log["history"][:-1]})
    with pytest.raises(SweepError, match="checkpoint is at 256 frames, the log at 128"):
        keep_partial(work, tmp_path / "kept")
    write_json(work / "log.json", log)
    with pytest.raises(SweepError, match="not a cell in flight"):
        keep_partial(tmp_path, tmp_path / "kept")
    result = run_sweep(cells, out, backend="local", show_progress=False)
    assert [o["name"] for o in result.done] == [cells[0].name] and result.done[0]["attempt"] == 2
    record = read_record(out / cells[0].name)
    assert record["stages"]["train"]["resumed"] and record["stages"]["train"]["updates"] == 8
    history = json.loads((out / cells[0].name / "log.json").read_text())["history"]
    assert [row["frames"] for row in history] == [128 * k for k in range(1, 9)]
    log = (out / "logs" / f"{cells[0].name}.log").read_text()
    assert "attempt 1" in log and "attempt 2" in log and not work.exists()
    archive_cell(out / cells[0].name, tmp_path / "kept")  # finished in the archive: not restored
    assert restore_partials(tmp_path / "kept", tmp_path / "third-machine") == []
    # resumed from the same checkpoint on both: the same run (frames/s aside)
    def run_of(folder):
        history = json.loads((folder / "log.json").read_text())["history"]
        weights = read_policy(folder / "policy.pt")["state_dict"]
        return [{k: v for k, v in row.items() if k != "fps"} for row in history], weights

    (rows, weights), (rows_here, weights_here) = run_of(other / cells[0].name), run_of(
        out / cells[0].name)  # fmt: skip
    assert rows == rows_here and all(weights[k].equal(weights_here[k]) for k in weights)


@pytest.mark.slow  # two Ray workers training side by side: minutes on 2 shared cores
def test_ray_retries_a_killed_rl_cell_which_resumes(tmp_path):
    ray = pytest.importorskip("ray")
    cells = make_rl_cells(models=("lstm",), seeds=(0, 1), eval_episodes=0)
    out = tmp_path / "sweep"
    result = run_sweep(cells, out, backend="ray", workers=2, runner=crash_rl_once, retries=2,
                       show_progress=False)  # fmt: skip
    assert not ray.is_initialized()
    assert result.failed == [] and len(result.done) == 2, result
    assert (out / f"crashed-{cells[1].name}").is_file()
    for outcome in result.done:
        train = read_record(out / outcome["name"])["stages"]["train"]
        crashed = outcome["name"] == cells[1].name
        assert outcome["attempt"] == (2 if crashed else 1) and train["resumed"] is crashed
        assert train["frames"] == 1024 and train["updates"] == 8
    assert all(cell_status(c, out) == "done" for c in cells)


# --- the tables on hand-made logs -------------------------------------------------------------
def test_frames_to_success_needs_a_full_window():
    history = [
        {"frames": 100, "episodes": 1, "success": 1.0},  # one lucky early episode: not counted
        {"frames": 200, "episodes": 100, "success": 0.5},
        {"frames": 300, "episodes": 100, "success": 0.89},
        {"frames": 400, "episodes": 100, "success": 0.9},
        {"frames": 500, "episodes": 100, "success": 0.95},
    ]
    assert frames_to_success(history) == 400
    assert frames_to_success(history, rate=0.95) == 500
    assert frames_to_success(history, rate=0.5) == 200
    assert frames_to_success(history, rate=0.99) is None
    assert frames_to_success(history, rate=1.0, window=1) == 100


def _hand_made_cell(root: Path, model: str, seed: int, reached_at: int | None, final: float,
                    budget: int = 5000) -> dict:
    """A finished RL cell: success 0.5 until ``reached_at`` (0.95 from there), ``final`` at the
    end; evaluation success 0.1 * seed, zero-shot 0.05 * seed."""
    name = f"{ENV}-{model}-base-s{seed}"
    folder = root / name
    history = []
    for frames in range(1000, budget + 1, 500):
        success = 0.95 if reached_at is not None and frames >= reached_at else 0.5
        history.append({"frames": frames, "episodes": 100, "success": success, "return": 0.0})
    history[-1] = {**history[-1], "success": final, "return": final / 2}
    write_json(folder / "log.json", {"config": {"env_id": ENV, "cell": model, "seed": seed},
                                     "history": history})  # fmt: skip
    evaluations = {ENV: {"success_rate": 0.1 * seed}, ZERO: {"success_rate": 0.05 * seed}}
    write_json(folder / "eval.json", {"evaluations": evaluations})
    return {"name": name, "task": ENV, "env": ENV, "model": model, "variant": "base",
            "seed": seed, "label": model, "cell_kind": "rl", "folder": str(folder),
            "stages": {"train": {}, "evaluate": {}}}  # fmt: skip


def test_rl_rows_and_mann_whitney_by_hand(tmp_path):
    # gatelord reaches 0.9 at 1000 and 2000 frames, seed 2 never (censored at 5000);
    # the LSTM at 3000, 4000 and 4500.
    records = [
        _hand_made_cell(tmp_path, "gatelord", 0, 1000, 0.9),
        _hand_made_cell(tmp_path, "gatelord", 1, 2000, 0.8),
        _hand_made_cell(tmp_path, "gatelord", 2, None, 0.7),
        _hand_made_cell(tmp_path, "lstm", 0, 3000, 0.98),
        _hand_made_cell(tmp_path, "lstm", 1, 4000, 0.97),
        _hand_made_cell(tmp_path, "lstm", 2, 4500, 0.96),
    ]
    gatelord, lstm = rl_rows(records)
    assert [r.to_success for r in gatelord.runs] == [1000, 2000, None]
    assert [r.censored_frames for r in gatelord.runs] == [1000, 2000, 5000]
    assert gatelord.reached == 2 and gatelord.median_frames == (2000.0, True)
    assert lstm.reached == 3 and lstm.median_frames == (4000.0, True)
    assert gatelord.final_success.mean == pytest.approx(0.8)
    assert gatelord.final_success.std == pytest.approx(0.1)
    assert gatelord.final_return.mean == pytest.approx(0.4)
    assert gatelord.eval_success.mean == pytest.approx(0.1)
    assert gatelord.zero_shot[ZERO].mean == pytest.approx(0.05)
    assert gatelord.zero_shot[ZERO].std == pytest.approx(0.05)
    (frames, final) = rl_tests([gatelord, lstm])
    # frames: the LSTM's 3000, 4000, 4500 each exceed 1000 and 2000, none exceeds 5000: U = 6;
    # of the C(6, 3) = 20 equally likely orders of m = n = 3 (no ties), 7 have U >= 6
    # (U = 6, 7, 8, 9: 3 + 2 + 1 + 1), so p = 2 * 7 / 20 = 0.7
    assert (frames.label, frames.reference, frames.metric) == ("lstm", "gatelord",
                                                               "frames_to_success")
    assert (frames.u, frames.p_value) == (6.0, pytest.approx(0.7))
    # final success: 0.98, 0.97, 0.96 all above 0.9, 0.8, 0.7: U = 9, 1 order of 20, p = 0.1
    assert (final.metric, final.u, final.p_value) == ("final_success", 9.0, pytest.approx(0.1))
    # the same with gatelord as the row: U = 3 (= 9 - 6), same p
    assert mann_whitney([1000, 2000, 5000], [3000, 4000, 4500]) == (3.0, pytest.approx(0.7))
    # a rate no run reaches: every run censored at 5000, the median a lower bound, no difference
    late = rl_rows(records, rate=0.99)
    assert [r.reached for r in late] == [0, 0]
    assert late[0].median_frames == (5000.0, False)
    tests = rl_tests(late, reference="lstm")
    assert tests[0].label == "gatelord" and tests[0].u == 4.5 and tests[0].p_value == 1.0


def test_sweep_tables_of_hand_made_cells(tmp_path):
    records = [_hand_made_cell(tmp_path, m, s, r, f) for m, s, r, f in (
        ("gatelord", 0, 1000, 0.9), ("gatelord", 1, None, 0.7), ("lstm", 0, 3000, 1.0),
        ("lstm", 1, None, 0.85))]  # fmt: skip
    for record in records:
        folder = Path(record.pop("folder"))
        write_json(folder / "cell.json", {"kind": "sweep-cell", "hashes": {"cell": "x"},
                                          **record})  # fmt: skip
    tables = sweep_tables(tmp_path, with_plot=False)
    assert "| DoorKey-5x5-v0 | gatelord | base | 2 | 5,000 | 1/2 | > 3,000 |" in tables.markdown
    assert "| DoorKey-5x5-v0 | lstm | base | 2 | 5,000 | 1/2 | > 4,000 |" in tables.markdown
    assert "evaluation.md" not in {p.name for p in (tmp_path / "tables").iterdir()}
    assert len(tables.rl_rows) == 2 and [t.metric for t in tables.rl_tests] == [
        "frames_to_success", "final_success"]
    with pytest.raises(SweepError, match="is not a row"):
        sweep_tables(tmp_path, with_plot=False, reference="gru")


# --- zero-shot evaluations during training ----------------------------------------------------
def test_zero_shot_during_training_enters_the_hash_only_when_set():
    from core.files import settings_hash

    base = {"num_envs": 4, "zero_shot": (ZERO,)}
    plain = RLCell(env=ENV, model="lstm", variant="base", seed=0, settings=base)
    # the hashes of such a cell before these settings existed
    before = {"train": "f7eca6b0ff8c792d", "evaluate": "c23f733e32f06a27",
              "cell": "e650003fdad633b4"}
    assert plain.hashes() == before and plain.zero_shot_curve() is None
    for extra in ({"zero_shot_every": 0}, {"zero_shot_episodes": 7}):  # off: the same hashes
        cell = RLCell(env=ENV, model="lstm", variant="base", seed=0, settings={**base, **extra})
        assert cell.hashes() == before and cell.zero_shot_curve() is None
    alone = RLCell(env=ENV, model="lstm", variant="base", seed=0,
                   settings={"num_envs": 4, "zero_shot_every": 5})  # no zero_shot environment
    assert alone.hashes() == RLCell(env=ENV, model="lstm", variant="base", seed=0,
                                    settings={"num_envs": 4}).hashes()
    assert alone.zero_shot_curve() is None and "zero_shot" not in alone.stage_settings()["train"]
    every = RLCell(env=ENV, model="lstm", variant="base", seed=0,
                   settings={**base, "zero_shot_every": 5})
    assert every.zero_shot_curve() == {"zero_shot_env": ZERO, "zero_shot_every": 5,
                                       "zero_shot_episodes": 20}
    assert every.stage_settings()["train"]["zero_shot"] == {
        "env": ZERO, "every": 5, "episodes": 20, "seed": 1_000_000_000}
    assert every.stage_settings()["train"]["ppo"] == plain.stage_settings()["train"]["ppo"]
    fewer = RLCell(env=ENV, model="lstm", variant="base", seed=0,
                   settings={**base, "zero_shot_every": 5, "zero_shot_episodes": 7})
    hashes = {c.hashes()["train"] for c in (plain, every, fewer)}
    assert len(hashes) == 3
    job = fewer.train_job(Path("x"))
    assert (job.zero_shot_env, job.zero_shot_every, job.zero_shot_episodes) == (ZERO, 5, 7)
    # the preset: the D.10 cells evaluate zero-shot every 40 updates for 20 episodes; the other
    # 90 cells have the hashes they had before
    cells = expand_grid(load_sweep_file(Path(__file__).parents[2] / "sweeps" / "minigrid.toml"))
    d10 = {"MiniGrid-DoorKey-8x8-v0": "MiniGrid-DoorKey-16x16-v0",
           "MiniGrid-MemoryS13Random-v0": "MiniGrid-MemoryS17Random-v0"}
    for cell in cells:
        expected = None if cell.env not in d10 else {
            "zero_shot_env": d10[cell.env], "zero_shot_every": 40, "zero_shot_episodes": 20}
        assert cell.zero_shot_curve() == expected, cell.name
    assert settings_hash([c.hashes() for c in cells if c.env not in d10]) == "4b75eb68781f2b70"


@pytest.mark.parametrize(("settings", "message"), [
    ({"zero_shot_every": 2, "zero_shot": {ENV: [ZERO, "MiniGrid-DoorKey-8x8-v0"]}},
     "one zero_shot environment"),
    ({"zero_shot_every": -1}, "zero_shot_every must be >= 0"),
    ({"zero_shot_episodes": 0}, "zero_shot_episodes must be >= 1"),
    ({"zero_shot_every": 1.5}, "zero_shot_every must be a whole number"),
])
def test_zero_shot_during_training_errors(settings, message):
    with pytest.raises(SweepError, match=message):
        make_rl_cells(**settings)


def test_a_cell_with_zero_shot_during_training_and_its_curves(tmp_path):
    from PIL import Image

    from jobs.rl_tables import rl_tables

    out = tmp_path / "sweep"
    (cell,) = make_rl_cells(models=("gatelord",), zero_shot_every=3, zero_shot_episodes=2,
                            eval_episodes=0)
    assert run_cell(cell, out)["status"] == "done"
    record = read_record(out / cell.name)
    assert record["resolved"]["train"]["zero_shot"]["every"] == 3
    log = json.loads((out / cell.name / "log.json").read_text())
    history = log["history"]
    assert [i + 1 for i, row in enumerate(history) if "zero_shot" in row] == [3, 6]
    assert {row["zero_shot"]["env"] for row in history if "zero_shot" in row} == {ZERO}
    assert all(row["zero_shot"]["length"] <= 40  # the training's max_steps
               for row in history if "zero_shot" in row)  # fmt: skip
    (tmp_path / "tables").mkdir()
    tables = rl_tables([{**record, "folder": str(out / cell.name)}], tmp_path / "tables")
    curves = tables.written[f"rl_curves {ENV}"]
    (plain,) = make_rl_cells(models=("lstm",), eval_episodes=0)
    assert run_cell(plain, out)["status"] == "done"
    record = read_record(out / plain.name)
    (tmp_path / "plain").mkdir()
    plain_curves = rl_tables([{**record, "folder": str(out / plain.name)}],
                             tmp_path / "plain").written[f"rl_curves {ENV}"]
    with Image.open(curves) as image, Image.open(plain_curves) as plain_image:
        assert image.size[1] == 2 * plain_image.size[1]  # the zero-shot row of panels


def test_the_keep_script_keeps_the_presets_cells_and_restores_those_in_flight(tmp_path, capsys):
    import importlib.util

    path = Path(__file__).parents[2] / "scripts" / "keep_minigrid_cells.py"
    spec = importlib.util.spec_from_file_location("keep_minigrid_cells", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    sweep, archive = tmp_path / "sweep", tmp_path / "archive"
    script.PRESET = _toml(tmp_path / "preset.toml", sweep, seeds="[0]")
    script.SWEEP, script.ARCHIVE, script.ROOT = sweep, archive, tmp_path
    finished, in_flight = expand_grid(load_sweep_file(script.PRESET))  # gatelord, lstm

    def stop_in_update_3(cell, out_dir):
        def on_progress(stage, info):
            if stage == "train" and info.get("frames", 0) >= 3 * 128:
                raise KeyboardInterrupt

        return run_cell(cell, out_dir, on_progress=on_progress)

    run_sweep([finished], sweep, backend="local", show_progress=False)
    run_sweep([in_flight], sweep, backend="local", runner=stop_in_update_3, show_progress=False)
    (other,) = make_rl_cells(models=("gru",))  # not a cell of the preset
    run_sweep([other], sweep, backend="local", show_progress=False)
    assert script.main([]) == 0
    printed = capsys.readouterr().out
    assert f"finished  archive/{finished.name}" in printed
    kept = f"archive/.partial/{in_flight.name}"
    assert f"in flight sweep/.partial/{in_flight.name}: {kept}" in printed
    assert f"skipped   sweep/{other.name}: not a cell of the preset" in printed
    assert sorted(p.name for p in archive.iterdir()) == [".partial", finished.name]
    assert script.main([]) == 0  # again: nothing new
    assert "a copy as far on is kept already" in capsys.readouterr().out

    shutil.rmtree(sweep)  # another machine, bare
    assert script.main(["--restore"]) == 0
    printed = capsys.readouterr().out
    assert f"restored {in_flight.name}" in printed and finished.name in printed.splitlines()[-1]
    assert partial_frames(sweep / ".partial" / in_flight.name) == 256
    run_sweep([in_flight], sweep, backend="local", show_progress=False)
    assert script.main([]) == 0
    assert "its kept copy in flight removed" in capsys.readouterr().out
    assert sorted(p.name for p in archive.iterdir()) == [".partial", finished.name, in_flight.name]
    assert not list((archive / ".partial").iterdir())
    held, release = threading.Event(), threading.Event()

    def a_running_sweep():
        with FolderLock(sweep, "a sweep"):
            held.set()
            release.wait(30)

    holder = threading.Thread(target=a_running_sweep)
    holder.start()
    try:
        assert held.wait(30) and script.main([]) == 2  # a running sweep is not touched
    finally:
        release.set()
        holder.join()
    assert "in use by a sweep" in capsys.readouterr().err
