"""The MiniGrid preset's finished cells kept in git (archive/sweeps/minigrid, README there).

A kept cell is the preset's (its settings hashes are the ones `sweeps/minigrid.toml` gives it),
holds exactly `cell.json`, `eval.json` and the gzipped training log, and those are the files
its `cell.json` records (by SHA-256; the log after gunzip); a cell in flight (`.partial/NAME`)
is a preset cell with a checkpoint and a log at the same frames; `gatelord table` reads the
folder.
"""

import gzip
import hashlib
from pathlib import Path

import pytest

from core.files import file_sha256, read_json
from jobs.aggregate import sweep_tables
from jobs.cell import read_record
from jobs.grid import expand_grid, load_sweep_file
from jobs.rl_sweep import read_log
from rl.checkpoint import read_policy

ROOT = Path(__file__).resolve().parents[2]
CELLS = ROOT / "archive" / "sweeps" / "minigrid"
KEPT = sorted(p.parent for p in CELLS.glob("*/cell.json") if not p.parent.name.startswith("."))
IN_FLIGHT = sorted(
    p.parent for p in CELLS.glob(".partial/*/policy.pt") if not p.parent.name.startswith(".")
)


def test_the_folder_holds_cells_and_nothing_half_made():
    assert KEPT or IN_FLIGHT, f"{CELLS}: no cells (see its README)"
    assert not [p for p in [*CELLS.glob(".*"), *CELLS.glob(".partial/.*")] if p.name != ".partial"]


@pytest.fixture(scope="module")
def preset_cells():
    return {c.name: c for c in expand_grid(load_sweep_file(ROOT / "sweeps" / "minigrid.toml"))}


@pytest.mark.parametrize("folder", KEPT, ids=lambda p: p.name)
def test_a_kept_cell_is_the_presets_and_its_files_check_out(folder, preset_cells):
    record = read_record(folder)
    assert record is not None and record["name"] == folder.name
    assert preset_cells[folder.name].hashes() == record["hashes"]
    assert set(record["stages"]) == {"train", "evaluate"}
    assert sorted(p.name for p in folder.iterdir()) == ["cell.json", "eval.json", "log.json.gz"]
    log = gzip.decompress((folder / "log.json.gz").read_bytes())
    assert hashlib.sha256(log).hexdigest() == record["stages"]["train"]["files"]["log.json"]
    evaluation = record["stages"]["evaluate"]["files"]["eval.json"]
    assert file_sha256(folder / "eval.json") == evaluation


@pytest.mark.parametrize("folder", IN_FLIGHT, ids=lambda p: p.name)
def test_a_kept_cell_in_flight_is_a_presets_and_resumable(folder, preset_cells):
    cell = preset_cells[folder.name]
    assert not (CELLS / folder.name).exists(), "finished and still kept in flight"
    assert sorted(p.name for p in folder.iterdir()) == ["log.json", "policy.pt", "stages.json"]
    assert read_json(folder / "stages.json")["train_hash"] == cell.hashes()["train"]
    policy = read_policy(folder / "policy.pt")
    assert policy["config"] == cell.ppo_config().to_dict()
    assert read_log(folder)["history"][-1]["frames"] == policy["progress"]["frames"]


@pytest.mark.skipif(not KEPT, reason="no finished cell kept yet")
def test_the_kept_cells_make_the_tables(tmp_path):
    tables = sweep_tables(CELLS, tmp_path, with_plot=False)
    assert sum(len(row.runs) for row in tables.rl_rows) == len(KEPT)
    assert (tmp_path / "rl.md").is_file()
