"""Each row of one sweep against the same model's row of another (e.g. D.3 against Tables 2-3).

For every task x model x variant row of OTHER whose model has a ``base`` row in BASE (and that
is not that row itself, as cells copied from BASE are), the ratio of the mean test /
generalisation MSE, Welch's t-test on the log MSE over the seeds and the seeds on which OTHER's
row is the higher - :func:`jobs.aggregate.comparison_rows`, the test of ``tables/comparison.md``,
with the reference taken from the other sweep. Rows are named ``SWEEP:LABEL``.

Usage: ``python scripts/compare_sweeps.py runs/sweeps/tables23 runs/sweeps/d3 --out
runs/sweeps/d3/tables/vs-tables23.md`` (prints the Markdown table; ``--out`` also writes it, for
``scripts/sync_tables.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jobs.aggregate import (  # noqa: E402
    comparison_markdown,
    comparison_rows,
    evaluation_rows,
    finished_cells,
)


def _rows(folder: Path):
    records, _ = finished_cells(folder)
    rows = evaluation_rows(records)
    return [dataclasses.replace(r, label=f"{folder.name}:{r.label}") for r in rows]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("base", type=Path, help="sweep folder of the reference rows")
    parser.add_argument("other", type=Path, help="sweep folder of the rows compared with them")
    parser.add_argument("--out", type=Path, help="also write the Markdown table here")
    args = parser.parse_args()
    base = {(r.task, r.model): r for r in _rows(args.base) if r.variant == "base"}
    comparisons = []
    for row in _rows(args.other):
        ref = base.get((row.task, row.model))
        if ref is None or (row.variant == "base" and row.cells == ref.cells):
            continue
        comparisons += comparison_rows([ref, row], reference=ref.label)
    if not comparisons:
        sys.exit(f"no row of {args.other} has a base row of its model in {args.base}")
    text = comparison_markdown(comparisons)
    sys.stdout.write(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    main()
