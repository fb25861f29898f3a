"""`gatelord sweep --backend local` end to end, reruns, failures, Ctrl-C, SIGTERM, the dry run."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from jobs.aggregate import is_sweep_folder
from jobs.cell import cell_status, read_record
from jobs.sweep import _sigterm_stops_cleanly, format_summary, run_sweep
from tests.jobs.helpers import FAST, make_cells, parse

ROOT = Path(__file__).resolve().parents[2]
_FAST_ARGS = [arg for key, value in FAST.items() if key != "epochs"
              for arg in ("--set", f"{key}={value}")]  # fmt: skip


def _argv(data, out, *extra):
    return [
        "--tasks", "rrc", "--models", "gatelord,gru", "--seeds", "0",
        "--data", str(data["time"]), "--gen-data", str(data["random"]), "--out", str(out),
        "--epochs", "1", "--backend", "local", *_FAST_ARGS, *extra,
    ]  # fmt: skip


def test_local_backend_end_to_end_then_rerun_skips(tmp_path, rrc_data, capsys):
    out = tmp_path / "sweep"
    args = parse(_argv(rrc_data, out, "--plan-episodes", "1"))
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "2 cells, 0 done before, 2 finished now, 0 failed" in printed
    assert "| rrc | gatelord | base | 1 |" in printed and "| rrc | gru | base | 1 |" in printed
    assert "## Planning" in printed
    for name in ("rrc-gatelord-base-s0", "rrc-gru-base-s0"):
        record = read_record(out / name)
        assert set(record["stages"]) == {"train", "evaluate", "plan"}
        assert (out / "logs" / f"{name}.log").is_file()
    tables = out / "tables"
    assert {p.name for p in tables.iterdir()} == {
        f"{kind}.{ext}" for kind in ("evaluation", "planning") for ext in ("md", "csv", "png")
    } | {"error_by_event.png", "cost.md", "comparison.md"}  # error_by_event: since the onset
    assert "| all | | | 2 |" in (tables / "cost.md").read_text()  # both cells timed
    assert "| rrc | gru | gatelord | " in (tables / "comparison.md").read_text()  # one seed: no p
    sweep = json.loads((out / "sweep.json").read_text())
    assert set(sweep["cells"]) == {"rrc-gatelord-base-s0", "rrc-gru-base-s0"}
    assert is_sweep_folder(out) and not (out / ".partial").exists()
    assert not (out / "failures.json").exists()

    stamp = (out / "rrc-gru-base-s0" / "cell.json").stat().st_mtime_ns
    assert args.func(parse(_argv(rrc_data, out, "--plan-episodes", "1"))) == 0
    assert "2 done before, 0 finished now" in capsys.readouterr().out
    assert (out / "rrc-gru-base-s0" / "cell.json").stat().st_mtime_ns == stamp

    args = parse(_argv(rrc_data, out, "--plan-episodes", "1", "--set", "lr=0.002", "--dry-run"))
    assert args.func(args) == 0
    assert "2 cells: 0 done, 2 stale, 0 partial, 0 new" in capsys.readouterr().out


def test_failed_cell_is_summarised_with_its_log(tmp_path, rrc_data, capsys):
    data = {k: tmp_path / k for k in rrc_data}
    for k, src in rrc_data.items():
        shutil.copytree(src, data[k])
    (data["random"] / "test.npz").write_bytes(b"garbage")  # evaluation fails
    out = tmp_path / "sweep"
    args = parse(_argv(data, out, "--no-tables"))
    assert args.func(args) == 1
    printed = capsys.readouterr().out
    assert "2 failed" in printed and "test.npz" in printed
    assert f"log: {out / 'logs' / 'rrc-gru-base-s0.log'}" in printed
    failures = json.loads((out / "failures.json").read_text())["failed"]
    assert {f["name"] for f in failures} == {"rrc-gatelord-base-s0", "rrc-gru-base-s0"}
    # repaired data: the rerun keeps the finished training and redoes the evaluation
    shutil.copyfile(rrc_data["random"] / "test.npz", data["random"] / "test.npz")
    assert args.func(args) == 0
    assert read_record(out / "rrc-gru-base-s0")["attempts"] == 2
    log = (out / "logs" / "rrc-gru-base-s0.log").read_text()
    assert log.count("stage train: starting") == 1 and log.count("stage evaluate: starting") == 2
    assert not (out / "failures.json").exists()


@pytest.mark.parametrize("stop", ["Ctrl-C", "SIGTERM"])
def test_ctrl_c_or_sigterm_stops_and_the_rerun_resumes(tmp_path, rrc_data, stop):
    cells = make_cells(rrc_data, models=("gatelord", "gru"))
    out = tmp_path / "sweep"
    calls = []

    def runner(cell, out_dir):
        from jobs.cell import run_cell

        calls.append(cell.name)
        if len(calls) == 2:
            if stop == "Ctrl-C":
                raise KeyboardInterrupt
            os.kill(os.getpid(), signal.SIGTERM)  # as a scheduler's stop; the handler raises
            time.sleep(5)  # (not reached)
        return run_cell(cell, out_dir)

    def before(signum, frame):  # stands in for the default handler, which would end pytest
        pass

    default = signal.signal(signal.SIGTERM, before)
    try:
        result = run_sweep(cells, out, backend="local", runner=runner, show_progress=False)
        assert signal.getsignal(signal.SIGTERM) is before  # the sweep's handler is gone
    finally:
        signal.signal(signal.SIGTERM, default)
    assert result.interrupted and result.stopped_by == stop and len(result.done) == 1
    assert f"interrupted by {stop}: 1 cells left" in format_summary(result, out)
    assert [cell_status(c, out) for c in cells] == ["done", "new"]
    result = run_sweep(cells, out, backend="local", show_progress=False)
    assert result.skipped == [cells[0].name] and [o["name"] for o in result.done] == [cells[1].name]


def test_sigterm_during_the_clean_up_is_ignored():
    def outside(signum, frame):
        raise AssertionError("the sweep's handler was not installed")

    default = signal.signal(signal.SIGTERM, outside)
    try:
        with _sigterm_stops_cleanly() as stop:
            stop.cleaning_up = True
            os.kill(os.getpid(), signal.SIGTERM)  # logged, not raised
            time.sleep(0.05)
    finally:
        signal.signal(signal.SIGTERM, default)


def test_cli_exits_143_on_sigterm_and_keeps_the_resume_file(tmp_path, rrc_data):
    """The real command in a subprocess, stopped mid-training as a batch scheduler would."""
    out = tmp_path / "sweep"
    argv = _argv(rrc_data, out, "--models", "gru", "--epochs", "100000", "--set", "eval_every=1")
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "cli.py"), "sweep", *argv, "--no-tables"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    try:
        resume = list((out / ".partial").glob("*/model.state.pt"))
        deadline = time.time() + 120
        while not resume and time.time() < deadline and proc.poll() is None:
            time.sleep(0.2)
            resume = list((out / ".partial").glob("*/model.state.pt"))
        assert resume, proc.communicate(timeout=10)[0] if proc.poll() is not None else "no file"
        proc.send_signal(signal.SIGTERM)
        printed, _ = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 143, printed
    assert "interrupted by SIGTERM: 1 cells left" in printed
    assert resume[0].is_file()  # the resume file stays for the rerun


def test_interrupted_cells_run_first(tmp_path, rrc_data):
    """A cell with a partial folder (an earlier run's work) goes before the new ones."""
    from jobs.cell import partial_dir

    cells = make_cells(rrc_data, models=("gatelord", "gru"), seeds=(0, 1))
    out = tmp_path / "sweep"
    partial_dir(out, cells[3]).mkdir(parents=True)
    calls = []

    def runner(cell, out_dir):
        calls.append(cell.name)
        return {"name": cell.name, "status": "done", "seconds": 0.0}

    run_sweep(cells, out, backend="local", runner=runner, show_progress=False)
    assert calls == [cells[3].name, cells[0].name, cells[1].name, cells[2].name]


def test_smoke_preset_parses_and_runs_locally(tmp_path, rrc_data, capsys):
    out = tmp_path / "smoke"
    argv = [
        "--config", str(ROOT / "sweeps" / "smoke.toml"), "--models", "gru", "--seeds", "0",
        "--data", str(rrc_data["time"]), "--gen-data", str(rrc_data["random"]), "--out", str(out),
        "--epochs", "1", "--plan-episodes", "1", "--set", "train_size=64", "--set", "eval_size=32",
        *_FAST_ARGS, "--backend", "local", "--no-tables",
    ]  # fmt: skip
    args = parse(argv)
    assert args.func(args) == 0  # [run] workers = 2 of the file does not apply to a local run
    assert "1 cells, 0 done before, 1 finished now" in capsys.readouterr().out
    record = read_record(out / "rrc-gru-base-s0")
    assert record["settings"]["val_size"] == 320 and record["settings"]["train_size"] == 64


def test_help_explains_and_import_is_light(capsys):
    import subprocess
    import sys

    with pytest.raises(SystemExit) as info:
        parse(["--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    for needle in ("--backend {ray,local}", "ray start --head", "[variants.NAME]", "--address"):
        assert needle in text
    code = (
        "import sys, jobs.sweep, jobs.aggregate; "
        "print('torch' in sys.modules, 'ray' in sys.modules)"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    assert result.stdout.split() == ["False", "False"]
