"""Resume rules of a cell: done -> skipped; settings changed, partial or damaged -> redone."""

import json
import shutil

import pytest
import torch

from jobs.cell import cell_dir, cell_status, log_path, partial_dir, read_record, run_cell
from jobs.sweep import SweepTerminated
from tests.jobs.helpers import make_cells


def _weights(path):
    return torch.load(path, weights_only=True)["state_dict"]


def _same_weights(a, b):
    a, b = _weights(a), _weights(b)
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _state(folder):
    return {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}


def test_finished_cell_is_skipped_and_its_files_untouched(tmp_path, rrc_data):
    (cell,) = make_cells(rrc_data, plan_episodes=1)
    assert cell_status(cell, tmp_path) == "new"
    outcome = run_cell(cell, tmp_path)
    assert outcome["status"] == "done", outcome
    folder = cell_dir(tmp_path, cell)
    assert sorted(p.name for p in folder.iterdir()) == [
        "cell.json", "eval.json", "metrics.jsonl", "model.pt", "plan.json",
    ]  # fmt: skip
    assert not partial_dir(tmp_path, cell).exists()
    record = read_record(folder)
    assert record["hashes"] == cell.hashes()
    assert record["summary"]["test_mse"] > 0 and record["summary"]["success_rate"] is not None
    plan = json.loads((folder / "plan.json").read_text())
    assert plan["label"] == "gatelord" and plan["checkpoint"] == str(folder / "model.pt")
    assert json.loads((folder / "eval.json").read_text())["checkpoint"]["path"] == str(
        folder / "model.pt"
    )
    assert "=== cell rrc-gatelord-base-s0 attempt 1" in log_path(tmp_path, cell).read_text()

    before = _state(folder)
    assert cell_status(cell, tmp_path) == "done"
    assert run_cell(cell, tmp_path)["status"] == "skipped"
    assert _state(folder) == before


def test_changed_training_settings_redo_the_cell(tmp_path, rrc_data):
    (cell,) = make_cells(rrc_data)
    run_cell(cell, tmp_path)
    shutil.copyfile(cell_dir(tmp_path, cell) / "model.pt", tmp_path / "old.pt")
    (changed,) = make_cells(rrc_data, lr=0.001)
    assert cell_status(changed, tmp_path) == "stale"
    outcome = run_cell(changed, tmp_path)
    assert outcome["status"] == "done"
    record = read_record(cell_dir(tmp_path, cell))
    assert record["hashes"] == changed.hashes()
    assert record["resolved"]["train"]["train_config"]["lr"] == 0.001
    assert not record["stages"]["train"].get("reused")
    assert not _same_weights(cell_dir(tmp_path, cell) / "model.pt", tmp_path / "old.pt")
    assert cell_status(cell, tmp_path) == "stale"  # the old settings are now the stale ones


def test_only_changed_stages_run_again(tmp_path, rrc_data):
    (cell,) = make_cells(rrc_data)
    run_cell(cell, tmp_path)
    folder = cell_dir(tmp_path, cell)
    model = (folder / "model.pt").read_bytes()
    (planned,) = make_cells(rrc_data, plan_episodes=1)
    assert cell_status(planned, tmp_path) == "stale"
    run_cell(planned, tmp_path)
    record = read_record(folder)
    assert record["stages"]["train"]["reused"] and record["stages"]["evaluate"]["reused"]
    assert "reused" not in record["stages"]["plan"]
    assert (folder / "model.pt").read_bytes() == model
    # and back: no planning any more drops plan.json
    run_cell(cell, tmp_path)
    assert not (folder / "plan.json").exists()
    assert cell_status(cell, tmp_path) == "done"


@pytest.mark.parametrize("damage", ["no-record", "file-missing", "file-changed"])
def test_partial_or_damaged_cell_is_redone(tmp_path, rrc_data, damage):
    (cell,) = make_cells(rrc_data)
    run_cell(cell, tmp_path)
    folder = cell_dir(tmp_path, cell)
    shutil.copyfile(folder / "model.pt", tmp_path / "old.pt")
    if damage == "no-record":
        (folder / "cell.json").unlink()
    elif damage == "file-missing":
        (folder / "eval.json").unlink()
    else:
        (folder / "model.pt").write_bytes(b"not a checkpoint")
    assert cell_status(cell, tmp_path) == "partial"
    assert run_cell(cell, tmp_path)["status"] == "done"
    assert cell_status(cell, tmp_path) == "done"
    record = read_record(folder)
    if damage == "file-missing":  # the training still checks out: reused, evaluation redone
        assert record["stages"]["train"]["reused"] and "reused" not in record["stages"]["evaluate"]
    else:
        assert "reused" not in record["stages"]["train"]
    assert _same_weights(folder / "model.pt", tmp_path / "old.pt")  # deterministic training


def test_complete_but_unpublished_cell_is_published_without_rerunning(tmp_path, rrc_data):
    (cell,) = make_cells(rrc_data)
    run_cell(cell, tmp_path)
    shutil.move(cell_dir(tmp_path, cell), partial_dir(tmp_path, cell))  # died before the rename
    assert cell_status(cell, tmp_path) == "partial"
    assert run_cell(cell, tmp_path)["status"] == "done"
    assert cell_status(cell, tmp_path) == "done" and not partial_dir(tmp_path, cell).exists()
    assert log_path(tmp_path, cell).read_text().count("stage train: starting") == 1


def test_junk_partial_folder_is_wiped(tmp_path, rrc_data):
    (cell,) = make_cells(rrc_data)
    work = partial_dir(tmp_path, cell)
    work.mkdir(parents=True)
    (work / "model.pt").write_bytes(b"half written")
    (work / "stages.json").write_text('{"train_hash": "other", "stages": {}}')
    assert cell_status(cell, tmp_path) == "partial"
    assert run_cell(cell, tmp_path)["status"] == "done"
    assert cell_status(cell, tmp_path) == "done" and not work.exists()


def test_interrupted_training_resumes_bit_for_bit(tmp_path, rrc_data):
    (cell,) = make_cells(rrc_data, epochs=3, eval_every=1)
    reference = tmp_path / "reference"
    run_cell(cell, reference)

    def interrupt(stage, info):
        if stage == "train" and info.get("epoch") == 2:
            raise KeyboardInterrupt

    out = tmp_path / "interrupted"
    with pytest.raises(KeyboardInterrupt):
        run_cell(cell, out, on_progress=interrupt)
    assert cell_status(cell, out) == "partial"
    assert not cell_dir(out, cell).exists()  # nothing that counts
    assert (partial_dir(out, cell) / "model.state.pt").is_file()
    outcome = run_cell(cell, out)
    assert outcome["status"] == "done" and outcome["attempt"] == 2
    record = read_record(cell_dir(out, cell))
    assert record["stages"]["train"]["resumed"] is True
    assert record["stages"]["train"]["epochs"] == 3
    assert not (cell_dir(out, cell) / "model.state.pt").exists()
    assert _same_weights(cell_dir(reference, cell) / "model.pt", cell_dir(out, cell) / "model.pt")
    log = log_path(out, cell).read_text()
    assert "attempt 1" in log and "attempt 2" in log and "interrupted" in log


def _raises_in_clean_up(first: BaseException, then: Exception):
    """A progress hook that, at training epoch 2, raises ``first`` and, while it propagates,
    ``then`` (what a library's clean-up does when a signal lands inside it)."""

    def hook(stage, info):
        if stage == "train" and info.get("epoch") == 2:
            try:
                raise first
            finally:
                raise then

    return hook


@pytest.mark.parametrize("interrupt", [KeyboardInterrupt, SweepTerminated])
def test_an_interrupt_a_library_turned_into_an_error_still_interrupts(
    tmp_path, rrc_data, interrupt
):
    """The signal landed inside a clean-up that raised its own error (as ``torch.save``
    does when SIGTERM comes while it closes its zip file): the cell is stopped, not failed."""
    (cell,) = make_cells(rrc_data, epochs=3, eval_every=1)
    hook = _raises_in_clean_up(interrupt("SIGTERM"), RuntimeError("unexpected pos 3904 vs 3798"))
    with pytest.raises(interrupt):
        run_cell(cell, tmp_path, on_progress=hook)
    assert cell_status(cell, tmp_path) == "partial"
    assert not (tmp_path / "failures.json").exists()
    assert "interrupted" in log_path(tmp_path, cell).read_text()


def test_an_error_without_an_interrupt_behind_it_fails_the_cell(tmp_path, rrc_data):
    (cell,) = make_cells(rrc_data, epochs=3, eval_every=1)
    hook = _raises_in_clean_up(ValueError("inner"), RuntimeError("outer"))
    assert run_cell(cell, tmp_path, on_progress=hook)["status"] == "failed"


def test_a_failing_cell_reports_and_logs_its_error(tmp_path, rrc_data):
    data = {k: tmp_path / k for k in rrc_data}
    for k, src in rrc_data.items():
        shutil.copytree(src, data[k])
    (cell,) = make_cells(data)
    (data["time"] / "train.npz").write_bytes(b"garbage")
    outcome = run_cell(cell, tmp_path / "out")
    assert outcome["status"] == "failed"
    assert "train.npz" in outcome["error"]
    assert "Traceback" in log_path(tmp_path / "out", cell).read_text()
    assert cell_status(cell, tmp_path / "out") == "partial"
