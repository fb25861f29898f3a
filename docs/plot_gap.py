"""Generalisation MSE (D_random) against training time for runs of `gatelord train`.

Usage: python docs/plot_gap.py OUT.png LABEL=RUN_DIR[,RUN_DIR...] ...
(each RUN_DIR holds the metrics.jsonl that `gatelord train` writes beside its checkpoint)
"""

import json
import sys
from pathlib import Path

from world_models.plots import plot_generalization_vs_time


def main(out: str, specs: list[str]) -> None:
    histories = {}
    for spec in specs:
        label, dirs = spec.split("=", 1)
        histories[label] = [
            [json.loads(line) for line in (Path(d) / "metrics.jsonl").read_text().splitlines()]
            for d in dirs.split(",")
        ]
    print(plot_generalization_vs_time(histories, Path(out)))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
