"""Mean ± std over seeds of `gatelord evaluate --json` files, one row per task and model.

Usage: ``python scripts/seed_table.py FILE...`` (e.g. ``results/eval/seeds/rrc-*.json``); the std
is the sample standard deviation (n - 1), as in the supplement's tables.
"""

import json
import statistics
import sys
from collections import defaultdict


def _fmt(values: list[float], fmt: str) -> str:
    if not values:
        return "-"
    mean = statistics.mean(values)
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{mean:{fmt}} ± {std:{fmt}}"


def main(paths: list[str]) -> None:
    rows: dict[tuple[str, str], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for path in paths:
        with open(path) as f:
            d = json.load(f)
        row = rows[d["task"], d["model_type"]]
        test, gen = d["splits"]["test"], d["splits"].get("generalization")
        row["test"].append(test["mse"])
        if gen:
            row["gen"].append(gen["mse"])
        table = ((gen or test).get("gates") or {}).get("table") or {}
        for key in ("hits", "false_alarms"):
            if table.get(key) is not None:
                row[key].append(table[key])
    print("| task | model | seeds | test MSE | generalisation MSE | gate hits | false alarms |")
    print("|---|---|---|---|---|---|---|")
    for (task, model), row in rows.items():
        print(f"| {task} | {model} | {len(row['test'])} | {_fmt(row['test'], '.2e')} | "
              f"{_fmt(row['gen'], '.2e')} | {_fmt(row['hits'], '.3f')} | "
              f"{_fmt(row['false_alarms'], '.3f')} |")


if __name__ == "__main__":
    main(sys.argv[1:])
