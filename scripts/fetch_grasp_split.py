"""Generalisation error before and from the first grasp on, per model, over a sweep's seeds.

Reads the ``mse_by_event_offset`` of every cell's ``eval.json`` (``gatelord evaluate``: the
autoregressive error per input against the time since the first grasp onset) and prints, per
model, the mean over its seeds of the error on inputs before the grasp onset and on inputs from
the onset on (weighted by the number of sequences at each offset), as a Markdown table.

Usage: ``python scripts/fetch_grasp_split.py runs/sweeps/fetch-d7 [--split generalization]``
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def split_means(by_offset: dict) -> tuple[float, float]:
    """Count-weighted mean error on offsets < 0 and on offsets >= 0."""
    rows = list(zip(by_offset["offsets"], by_offset["mse"], by_offset["count"], strict=True))

    def mean(keep) -> float:
        picked = [(v * c, c) for o, v, c in rows if keep(o)]
        return sum(p for p, _ in picked) / sum(c for _, c in picked)

    return mean(lambda o: o < 0), mean(lambda o: o >= 0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweep", type=Path)
    parser.add_argument("--split", default="generalization")
    args = parser.parse_args()
    per_model: dict[str, list[tuple[float, float]]] = {}
    for path in sorted(args.sweep.glob("*/eval.json")):
        result = json.loads(path.read_text())
        by = result["splits"][args.split]["mse_by_event_offset"]
        label = json.loads((path.parent / "cell.json").read_text())["label"]
        per_model.setdefault(label, []).append(split_means(by))
    print(f"| model | seeds | {args.split} MSE before the grasp | from the grasp on |")
    print("|---|---|---|---|")
    for label, values in per_model.items():
        cols = []
        for part in zip(*values, strict=True):
            std = statistics.stdev(part) if len(part) > 1 else 0.0
            cols.append(f"{statistics.mean(part):.2e} ± {std:.1e}")
        print(f"| {label} | {len(values)} | {cols[0]} | {cols[1]} |")


if __name__ == "__main__":
    main()
