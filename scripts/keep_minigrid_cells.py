"""Keep the MiniGrid sweep's cells in git between machines (archive/sweeps/minigrid, README there).

    python scripts/keep_minigrid_cells.py            # runs/sweeps/minigrid -> the archive
    python scripts/keep_minigrid_cells.py --restore  # the archive's cells in flight -> runs/...

Without ``--restore``: every finished cell's results (``jobs.rl_sweep.archive_cell``: cell.json,
eval.json, the log gzipped) and every cell in flight as it can resume
(``jobs.rl_sweep.keep_partial``: its last checkpoint, unless a copy as far on is kept), and
the kept in-flight copies of cells that have finished since are removed; cells that are not
the preset's (other settings, ``--set``) are skipped. With ``--restore``: the kept cells in
flight are copied into ``runs/sweeps/minigrid/.partial``, where the sweep resumes them
(``jobs.rl_sweep.restore_partials``: not over a local copy as far on, nor for a cell finished
here or in the archive), and the cells finished in the archive are listed: the sweep cannot
tell them done (their policies are not kept), so leave them out of its seeds. Both hold the
sweep folder's lock: a running sweep is not touched (stop it first).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.files import read_json  # noqa: E402
from core.locks import FolderLock, FolderLocked  # noqa: E402
from jobs.cell import read_record  # noqa: E402
from jobs.grid import SweepError, expand_grid, load_sweep_file  # noqa: E402
from jobs.rl_sweep import archive_cell, keep_partial, restore_partials  # noqa: E402

SWEEP, ARCHIVE = ROOT / "runs" / "sweeps" / "minigrid", ROOT / "archive" / "sweeps" / "minigrid"
PRESET = ROOT / "sweeps" / "minigrid.toml"


def _not_the_presets(folder: Path, cells: dict, finished: bool) -> str | None:
    """Why the cell in ``folder`` is not one of the preset's as it stands, or None."""
    cell = cells.get(folder.name)
    if cell is None:
        return "not a cell of the preset"
    if finished:
        record = read_record(folder) or {}
        return None if record.get("hashes") == cell.hashes() else "other settings"
    stages = read_json(folder / "stages.json") or {}
    return None if stages.get("train_hash") == cell.hashes()["train"] else "other settings"


def keep(sweep: Path, archive: Path) -> int:
    cells = {cell.name: cell for cell in expand_grid(load_sweep_file(PRESET))}
    status = 0
    found = [(p.parent, True) for p in sorted(sweep.glob("*/cell.json"))]
    found += [(p.parent, False) for p in sorted((sweep / ".partial").glob("*/policy.pt"))]
    for folder, finished in found:
        if folder.name.startswith(".") or ".old-" in folder.name or ".reuse-" in folder.name:
            continue
        why = _not_the_presets(folder, cells, finished)
        if why:
            print(f"skipped   {folder.relative_to(ROOT)}: {why} than {PRESET.name} gives it")
            continue
        try:
            if finished:
                print("finished ", archive_cell(folder, archive).relative_to(ROOT))
                stale = archive / ".partial" / folder.name
                if stale.exists():
                    shutil.rmtree(stale)
                    print("  its kept copy in flight removed")
            else:
                kept = keep_partial(folder, archive)
                print(f"in flight {folder.relative_to(ROOT)}: "
                      f"{kept.relative_to(ROOT) if kept else 'a copy as far on is kept already'}")
        except (SweepError, ValueError, OSError) as err:
            print(f"error: {err}", file=sys.stderr)
            status = 1
    return status


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--restore", action="store_true",
                        help="copy the kept cells in flight into runs/sweeps/minigrid/.partial")
    args = parser.parse_args(argv)
    try:
        with FolderLock(SWEEP, "scripts/keep_minigrid_cells.py"):
            if args.restore:
                for name in restore_partials(ARCHIVE, SWEEP):
                    print("restored", name)
                finished = sorted(p.parent.name for p in ARCHIVE.glob("*/cell.json"))
                if finished:
                    print(f"finished in {ARCHIVE.relative_to(ROOT)} (a sweep over them trains "
                          f"them again: leave them out): {', '.join(finished)}")
                return 0
            return keep(SWEEP, ARCHIVE)
    except FolderLocked as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
