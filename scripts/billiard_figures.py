"""Billiard Ball figures from the sweep (supplement Fig. 16, 17):
``python scripts/billiard_figures.py [--sweep runs/sweeps/billiard] [--seed 0]``.

Writes, into docs/figures/:

* ``billiard-trajectory.png`` - one test sequence predicted autoregressively by GateL0RD
  (lambda 1e-3 and 1e-2), GRU and LSTM: real positions, the two given inputs, the predictions
  and the inputs at which a gate opened (Fig. 16a);
* ``billiard-latents.png`` - the latent states h_t - h_0 of the same sequence under filtering
  (real inputs), for GateL0RD at every lambda of the sweep and for GRU, LSTM and the Elman RNN
  (the 3-cell stacks' states of all layers: 24 dims; the LSTM's cell states), with the
  cushion collisions dashed (Fig. 16b, 16d);
* ``billiard-dims-vs-lambda.png`` - latent dimensions that change per test sequence against
  lambda, mean and range over the seeds (Fig. 17, final values);
* ``billiard-regimes.png`` - autoregressive test MSE of every model type trained with
  scheduled sampling and with teacher forcing, mean and seeds (Fig. 3a, final values).

Only cells that exist are drawn. The sequence is the first test sequence with at least two
collisions that stays on the table (``world_models.plots.example_sequences``, as ``gatelord
evaluate --plots``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from environments.datasets import load_split  # noqa: E402
from world_models.checkpoint import load_checkpoint  # noqa: E402
from world_models.data import SequenceData  # noqa: E402
from world_models.plots import (  # noqa: E402
    example_sequences,
    plot_latents_by_model,
    plot_trajectory,
)

OUT = Path(__file__).resolve().parents[1] / "docs" / "figures"
LAMBDAS = {"lambda0": 0.0, "base": 1e-3, "lambda1e-2": 1e-2, "lambda1e-1": 1e-1}


def load(sweep: Path, model: str, variant: str, seed: int):
    path = sweep / f"billiard-{model}-{variant}-s{seed}" / "model.pt"
    return load_checkpoint(path, task="billiard")[0].eval() if path.is_file() else None


def dims_figure(sweep: Path) -> Path | None:
    points: dict[float, list[float]] = {}
    for variant, lam in LAMBDAS.items():
        for cell in sorted(sweep.glob(f"billiard-gatelord-{variant}-s*")):
            result = cell / "eval.json"
            if result.is_file():
                latent = json.loads(result.read_text())["splits"]["test"]["latent"]
                points.setdefault(lam, []).append(latent["dims_changed_per_sequence"])
    if not points:
        return None
    fig, ax = plt.subplots(figsize=(4.6, 3.2), layout="constrained")
    xs = list(range(len(points)))
    for x, (_, values) in zip(xs, sorted(points.items()), strict=True):
        ax.bar(x, np.mean(values), color="#4a7ebb")
        ax.plot([x] * len(values), values, "k.", ms=6)
    ax.set_xticks(xs, [f"{lam:g}" for lam in sorted(points)])
    ax.set_xlabel("lambda")
    ax.set_ylabel("latent dims changed / sequence")
    ax.set_ylim(0, 8)
    ax.set_title("GateL0RD, Billiard test set (bar: mean, dots: seeds)", fontsize=9)
    path = OUT / "billiard-dims-vs-lambda.png"
    fig.savefig(path, dpi=100)
    return path


def _test_mse(sweep: Path, model: str, variant: str) -> list[float]:
    return [json.loads(p.read_text())["splits"]["test"]["mse"]
            for p in sorted(sweep.glob(f"billiard-{model}-{variant}-s*/eval.json"))]


def regimes_figure(sweep: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6.0, 3.4), layout="constrained")
    models = ("gatelord", "gru", "lstm", "elman")
    for offset, variant, name, color in ((-0.2, "base", "scheduled sampling", "#4a7ebb"),
                                         (0.2, "teacher", "teacher forcing", "#d9822b")):
        for x, model in enumerate(models):
            values = _test_mse(sweep, model, variant)
            if values:
                ax.bar(x + offset, np.mean(values), width=0.4, color=color,
                       label=name if x == 0 else None)
                ax.plot([x + offset] * len(values), values, "k.", ms=6)
    ax.set_xticks(range(len(models)), ["GateL0RD", "GRU", "LSTM", "Elman RNN"])
    ax.set_yscale("log")
    ax.set_ylabel("autoregressive test MSE")
    ax.set_title("Billiard Ball, 300 epochs (bar: mean, dots: seeds)", fontsize=9)
    ax.legend(fontsize=8)
    path = OUT / "billiard-regimes.png"
    fig.savefig(path, dpi=100)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sweep", type=Path, default=Path("runs/sweeps/billiard"))
    parser.add_argument("--data", type=Path, default=Path("data/billiard"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    data = SequenceData.from_arrays(load_split(args.data, "test"))
    index = example_sequences("billiard", data, "collision")[0]
    rows = [("gatelord", v, f"GateL0RD, lambda {lam:g}") for v, lam in LAMBDAS.items()]
    rows += [("gru", "base", "GRU"), ("lstm", "base", "LSTM"), ("elman", "base", "Elman RNN")]
    models = {label: m for model, variant, label in rows
              if (m := load(args.sweep, model, variant, args.seed)) is not None}
    print("wrote", plot_latents_by_model(models, data, index, OUT / "billiard-latents.png",
                                         event="collision"))
    chosen = {k: v for k, v in models.items() if k in (
        "GateL0RD, lambda 0.001", "GateL0RD, lambda 0.01", "GRU", "LSTM")}
    print("wrote", plot_trajectory(chosen, data, index, OUT / "billiard-trajectory.png"))
    print("wrote", dims_figure(args.sweep))
    print("wrote", regimes_figure(args.sweep))


if __name__ == "__main__":
    main()
