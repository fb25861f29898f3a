"""Generalisation MSE (D_random) against training time or epochs for runs of `gatelord train`.

Usage: python scripts/plot_gap.py OUT.png [--x train_s|wall_s|epoch] [--metric gen_mse|val_mse]
       LABEL=RUN_DIR[,RUN_DIR...] ...
(each RUN_DIR holds the metrics.jsonl that `gatelord train` writes beside its checkpoint; the
runs of one label are seeds, drawn as mean +- std)
"""

import argparse
import json
from pathlib import Path

from world_models.plots import plot_generalization_vs_time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("runs", nargs="+", metavar="LABEL=RUN_DIR[,RUN_DIR...]")
    parser.add_argument("--x", default="train_s", choices=("train_s", "wall_s", "epoch"))
    parser.add_argument("--metric", default="gen_mse", choices=("gen_mse", "val_mse"))
    args = parser.parse_args()
    histories = {}
    for spec in args.runs:
        label, dirs = spec.split("=", 1)
        histories[label] = [
            [json.loads(line) for line in (Path(d) / "metrics.jsonl").read_text().splitlines()]
            for d in dirs.split(",")
        ]
    print(plot_generalization_vs_time(histories, args.out, metric=args.metric, time_key=args.x))


if __name__ == "__main__":
    main()
