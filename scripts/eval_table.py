"""Markdown table of `gatelord evaluate --json` files: ``python scripts/eval_table.py FILE...``."""

import json
import sys


def main(paths: list[str]) -> None:
    print("| task | model | test MSE | generalisation MSE | gate hits | misses | false alarms "
          "| correct rej. | gates open / seq | latent dims changed |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for path in paths:
        d = json.load(open(path))
        test, gen = d["splits"]["test"], d["splits"].get("generalization")
        ref = gen or test
        gates = ref.get("gates") or {}
        t = gates.get("table") or {}

        def f(v, fmt=".3f"):
            return "-" if v is None else format(v, fmt)

        print(f"| {d['task']} | {d['model_type']} | {test['mse']:.2e} | "
              f"{f(gen and gen['mse'], '.2e')} | {f(t.get('hits'))} | {f(t.get('misses'))} | "
              f"{f(t.get('false_alarms'))} | {f(t.get('correct_rejections'))} | "
              f"{f(gates.get('openings_per_sequence'), '.1f')} | "
              f"{(ref.get('latent') or {}).get('dims_changed', '-')} |")


if __name__ == "__main__":
    main(sys.argv[1:])
