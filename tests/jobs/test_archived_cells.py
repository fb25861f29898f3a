"""The planning preset's Shepherd cells kept in git (archive/sweeps/planning, README there).

A finished cell there must be complete (every file with its recorded SHA-256, as a rerun of
the sweep checks before it skips the cell) and be the preset's cell: the settings hash that
`sweeps/planning.toml` gives it on the full datasets of `make data`. All 12 cells are finished
(docs/results-shepherd.md reports them), so no resume state is left.
"""

from pathlib import Path

import pytest

import jobs.grid as grid
from environments.datasets import GenerateConfig
from jobs.cell import _is_done, read_record
from jobs.grid import expand_grid, load_sweep_file

ROOT = Path(__file__).resolve().parents[2]
CELLS = ROOT / "archive" / "sweeps" / "planning"
FINISHED = sorted(p.parent for p in CELLS.glob("*/cell.json"))
# `gatelord generate --task shepherd [--action-beta 3]` with its defaults
FULL_SIZES = {"train": 12800, "val": 6400, "test": 12800}


def test_the_folder_holds_cells():
    assert FINISHED, f"{CELLS}: no cells (see its README)"


@pytest.fixture(scope="module")
def preset_cells():
    """The planning preset's cells, each dataset identified as a kept finished cell records it
    (every finished cell's hash is then checked against these, so one cell's record will do)."""
    if not FINISHED:  # the datasets' identities are only recorded in finished cells
        pytest.skip("no finished cell")
    train = read_record(FINISHED[0])["resolved"]["train"]
    ids = {"shepherd-colored": train["data"], "shepherd": train["gen_data"]}

    def identity(folder, task, where):
        return ids.get(Path(folder).name, {"task": task, "stand-in": Path(folder).name})

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(grid, "_dataset_identity", identity)
        spec = load_sweep_file(ROOT / "sweeps" / "planning.toml")
        return {cell.name: cell for cell in expand_grid(spec)}


@pytest.mark.parametrize("folder", FINISHED, ids=lambda p: p.name)
def test_a_finished_cell_is_complete_and_the_presets(folder, preset_cells):
    record = read_record(folder)
    assert record is not None and record["name"] == folder.name
    assert _is_done(folder, record["hashes"]), f"{folder}: a file is missing or changed"
    assert {"train", "evaluate", "plan"} <= set(record["stages"])
    assert (CELLS / "logs" / f"{folder.name}.log").is_file()
    cell = preset_cells[folder.name]
    assert cell.hashes() == record["hashes"]
    for key, beta in (("data", 3.0), ("gen_data", 0.0)):
        ident = record["resolved"]["train"][key]
        assert (ident["task"], ident["policy"], ident["sizes"]) == (
            "shepherd", "released", FULL_SIZES
        )  # fmt: skip
        assert ident["seed"] == GenerateConfig(task="shepherd").seed
        assert ident["config"]["action_beta"] == beta


def test_every_shepherd_cell_of_the_preset_is_finished(preset_cells):
    shepherd = {name for name, cell in preset_cells.items() if cell.task == "shepherd"}
    assert {p.name for p in FINISHED} == shepherd
    assert len(shepherd) == 12  # 4 models x training seeds 0-2
    assert not (CELLS / ".partial").exists(), "resume files of a finished preset"
