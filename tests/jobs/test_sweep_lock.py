"""One sweep per folder (two real `gatelord sweep` processes) and reuse of another sweep's cells."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from jobs.cell import cell_status, read_record
from jobs.grid import SweepError
from jobs.sweep import format_summary, run_sweep
from tests.jobs.helpers import make_cells, parse, spec_of

ROOT = Path(__file__).resolve().parents[2]


def _sweep(data, out: Path) -> subprocess.Popen:
    argv = [
        "--config", str(ROOT / "sweeps" / "smoke.toml"), "--out", str(out), "--backend", "local",
        "--models", "gru", "--seeds", "0", "--data", str(data["time"]),
        "--gen-data", str(data["random"]), "--epochs", "1", "--plan-episodes", "0",
        "--set", "train_size=64", "--set", "val_size=32", "--set", "eval_size=32", "--no-tables",
    ]  # fmt: skip
    return subprocess.Popen(
        [sys.executable, str(ROOT / "cli.py"), "sweep", *argv], stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"},
    )  # fmt: skip


def test_second_sweep_on_a_folder_in_use_exits_2_and_the_first_finishes(tmp_path, rrc_data):
    out = tmp_path / "X"
    first = _sweep(rrc_data, out)
    try:
        deadline = time.time() + 120
        while not (out / ".lock").exists() and first.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        assert (out / ".lock").exists(), first.communicate(timeout=60)
        first.send_signal(signal.SIGSTOP)  # hold the first one inside its run, lock taken
        try:
            second = _sweep(rrc_data, out)
            _, err = second.communicate(timeout=120)
        finally:
            first.send_signal(signal.SIGCONT)
        assert second.returncode == 2, err
        line = err.strip().splitlines()[-1]
        assert line.startswith(f"gatelord sweep: error: {out.resolve()} is in use by gatelord "
                               f"sweep (pid {first.pid} on ")  # fmt: skip
        assert ", started 20" in line and line.endswith("wait for it to finish or stop it")
        printed, err = first.communicate(timeout=300)
    finally:
        first.kill()
    assert first.returncode == 0, err
    assert "1 cells, 0 done before, 1 finished now, 0 failed" in printed
    assert not (out / ".lock").exists() and not (out / ".partial").exists()
    assert read_record(out / "rrc-gru-base-s0")["attempts"] == 1  # no second attempt


@pytest.fixture(scope="module")
def done_sweep(tmp_path_factory, rrc_data):
    """A sweep folder with one finished cell (GRU, seed 0)."""
    first = tmp_path_factory.mktemp("first") / "sweep"
    run_sweep(make_cells(rrc_data, models=("gru",)), first, backend="local", show_progress=False)
    return first


def _never(cell, out):
    raise AssertionError(f"{cell.name} ran although it could be reused")


def test_reuse_copies_done_cells_from_another_sweep(tmp_path, rrc_data, done_sweep):
    cells = make_cells(rrc_data, models=("gru",), seeds=(0, 1))
    first = tmp_path / "first"
    shutil.copytree(done_sweep, first)
    (first / ".partial" / cells[1].name).mkdir(parents=True)  # partial there: never copied
    (first / ".partial" / cells[1].name / "model.pt").write_bytes(b"half")

    out = tmp_path / "second"
    ran = []

    def runner(cell, out_dir):
        ran.append(cell.name)
        return {"name": cell.name, "status": "done", "seconds": 0.0}

    result = run_sweep(cells, out, backend="local", runner=runner, show_progress=False,
                       reuse=[first])  # fmt: skip
    assert ran == [cells[1].name]
    assert result.reused == {str(first.resolve()): 1} and result.skipped == [cells[0].name]
    assert f"1 cells reused from {first.resolve()}" in format_summary(result, out)
    assert cell_status(cells[0], out) == "done"
    for name in ("cell.json", "model.pt", "eval.json", "metrics.jsonl"):
        copied, original = out / cells[0].name / name, first / cells[0].name / name
        assert copied.read_bytes() == original.read_bytes()
    assert not (out / cells[1].name).exists()
    assert not (out / ".partial").exists()

    again = run_sweep(cells[:1], out, backend="local", runner=_never, show_progress=False,
                      reuse=[first])  # fmt: skip
    assert again.reused == {} and again.skipped == [cells[0].name]  # done here already


def test_reuse_needs_the_same_settings_and_an_existing_folder(tmp_path, rrc_data, done_sweep):
    cells = make_cells(rrc_data, models=("gru",))
    first = done_sweep
    other = make_cells(rrc_data, models=("gru",), lr=0.002)  # another settings hash
    ran = []

    def runner(cell, out_dir):
        ran.append(cell.name)
        return {"name": cell.name, "status": "done", "seconds": 0.0}

    result = run_sweep(other, tmp_path / "second", backend="local", runner=runner,
                       show_progress=False, reuse=[first])  # fmt: skip
    assert result.reused == {} and ran == [other[0].name]
    with pytest.raises(SweepError, match="--reuse .*missing: no such sweep folder"):
        run_sweep(cells, tmp_path / "third", backend="local", reuse=[tmp_path / "missing"])


def test_reuse_flag_and_run_table(tmp_path):
    config = tmp_path / "s.toml"
    config.write_text('[grid]\ntasks = ["rrc"]\n[run]\nreuse = ["runs/a", "runs/b"]\n')
    assert spec_of(["--config", str(config)]).run["reuse"] == ["runs/a", "runs/b"]
    spec = spec_of(["--config", str(config), "--reuse", "x", "--reuse", "y"])
    assert spec.run["reuse"] == ["x", "y"]  # the command line replaces the file's list
    assert parse(["--tasks", "rrc"]).reuse is None
    config.write_text('[run]\nreuse = "runs/a"\n')
    with pytest.raises(SweepError, match=r"\[run\] reuse: expected a list"):
        spec_of(["--config", str(config)])


def test_dry_run_counts_the_reusable_cells(tmp_path, rrc_data, done_sweep, capsys):
    cells = make_cells(rrc_data, models=("gru",))
    first = done_sweep
    argv = ["--tasks", "rrc", "--models", "gru", "--seeds", "0", "--data", str(rrc_data["time"]),
            "--gen-data", str(rrc_data["random"]), "--out", str(tmp_path / "second"),
            "--reuse", str(first), "--dry-run",
            *[a for k, v in cells[0].settings.items() for a in ("--set", f"{k}={v}")]]  # fmt: skip
    args = parse(argv)
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "1 cells: 0 done, 0 stale, 0 partial, 1 new" in printed
    assert f"1 of them would be reused from {first}" in printed
    assert json.loads((first / "sweep.json").read_text())["cells"]
