"""Keep the MiniGrid sweep's cells in git between machines (archive/sweeps/minigrid, README there).

    python scripts/keep_minigrid_cells.py            # runs/sweeps/minigrid -> the archive
    python scripts/keep_minigrid_cells.py --restore  # the archive's cells in flight -> runs/...

Without ``--restore``: every finished cell's results (``jobs.rl_sweep.archive_cell``: cell.json,
eval.json, the log gzipped) and every cell in flight as it can resume
(``jobs.rl_sweep.keep_partial``: its last checkpoint; stop the sweep first), and the kept
in-flight copies of cells that have finished since are removed. With ``--restore``: the kept
cells in flight are copied into ``runs/sweeps/minigrid/.partial``, where the sweep resumes them
(``jobs.rl_sweep.restore_partials``; cells finished or in flight there are left alone).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jobs.grid import SweepError  # noqa: E402
from jobs.rl_sweep import archive_cell, keep_partial, restore_partials  # noqa: E402

SWEEP, ARCHIVE = ROOT / "runs" / "sweeps" / "minigrid", ROOT / "archive" / "sweeps" / "minigrid"


def keep(sweep: Path, archive: Path) -> int:
    status = 0
    for record in sorted(sweep.glob("*/cell.json")):
        print("finished ", archive_cell(record.parent, archive).relative_to(ROOT))
        stale = archive / ".partial" / record.parent.name
        if stale.exists():
            shutil.rmtree(stale)
            print("  its kept copy in flight removed")
    for policy in sorted((sweep / ".partial").glob("*/policy.pt")):
        try:
            print("in flight", keep_partial(policy.parent, archive).relative_to(ROOT))
        except SweepError as err:
            print(f"error: {err}", file=sys.stderr)
            status = 1
    return status


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--restore", action="store_true",
                        help="copy the kept cells in flight into runs/sweeps/minigrid/.partial")
    args = parser.parse_args(argv)
    if args.restore:
        for name in restore_partials(ARCHIVE, SWEEP):
            print("restored", name)
        return 0
    return keep(SWEEP, ARCHIVE)


if __name__ == "__main__":
    sys.exit(main())
