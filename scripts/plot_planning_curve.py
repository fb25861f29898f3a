"""Planning success rate against training epochs, from `gatelord plan` results files.

Usage: python scripts/plot_planning_curve.py OUT.png LABEL:EPOCHS=RESULTS.json[,RESULTS.json] ...
(the files of one point are pooled: e.g. several plan seeds of one checkpoint, or several
training seeds; each point is drawn with its 95% Wilson interval)
"""

import argparse
import json
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from planner import wilson_interval  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("points", nargs="+", metavar="LABEL:EPOCHS=RESULTS.json[,...]")
    parser.add_argument("--title", default="Shepherd: planning success vs training length")
    args = parser.parse_args()
    curves = defaultdict(list)
    for spec in args.points:
        key, files = spec.split("=", 1)
        label, epochs = key.rsplit(":", 1)
        wins = n = 0
        for f in files.split(","):
            data = json.loads(Path(f).read_text())
            wins += int(data["num_successes"])
            n += int(data["num_episodes"])
        lo, hi = wilson_interval(wins, n)
        curves[label].append((int(epochs), wins / n, lo, hi, n))
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, pts in curves.items():
        pts.sort()
        x = [p[0] for p in pts]
        y = [p[1] for p in pts]
        err = [[p[1] - p[2] for p in pts], [p[3] - p[1] for p in pts]]
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=label)
        for p in pts:
            print(f"{label} epochs {p[0]}: {p[1]:.2f} [{p[2]:.2f}, {p[3]:.2f}] over {p[4]}")
    ax.set_xscale("log")
    ax.set_xlabel("training epochs")
    ax.set_ylabel("success rate (95% Wilson interval)")
    ax.set_ylim(0, 1)
    ax.set_title(args.title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(args.out)


if __name__ == "__main__":
    main()
