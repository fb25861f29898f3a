"""Error of the predicted sheep after its reappearance, per Shepherd checkpoint.

Usage: python scripts/sheep_error.py --data data/shepherd [--size N] CHECKPOINT.pt ...

Fully autoregressive predictions (as in planning) on the test split; scored at the predicted
steps where the real sheep has left the stable (visible, y < 0) and is not yet caught, in arena
units: the mean Euclidean error of the sheep position, the mean |x error| (the real x never
changes), and the same for the first 5 steps after the reappearance. The planning cost is the
cage-sheep distance, so this is the error the planner inherits. At the first step after the
reappearance - what the model remembered of the x it saw before the wall hid the sheep - also
the share of sequences with |x error| below 0.1 (the data's catch radius) and the slope of the
least-squares line of predicted on real x (1: remembered; 0: the same x for every sheep), the
mean signed x error and the mean predicted y there (a blend of the mask at y = 1.5 and the
truth at -0.05 shows as y above -0.05), and the signed x error three steps later.
"""

import argparse
from pathlib import Path

import torch

from environments.datasets import load_split
from world_models.checkpoint import load_checkpoint
from world_models.data import SequenceData
from world_models.evaluate import predict


def sheep_errors(checkpoint: Path, data: SequenceData) -> dict[str, float]:
    model, _ = load_checkpoint(checkpoint, task="shepherd")
    pred = predict(model, data).pred_obs  # [S, T, 7]
    true = data.obs[:, 1:]
    scale = torch.tensor([2.0, 1.0])  # observation x = (x - 1) / 2
    err = (pred[..., 2:4] - true[..., 2:4]) * scale
    released = data.events["visible"][:, 1:] & (true[..., 3] < 0.0) & ~data.events["caught"][:, 1:]
    first = released & (released.long().cumsum(1) <= 5)
    reappeared = released & (released.long().cumsum(1) == 1)
    dist = err.norm(dim=-1)
    x_true = true[..., 2][reappeared].double()
    x_pred = pred[..., 2][reappeared].double()
    slope = float(((x_true - x_true.mean()) * (x_pred - x_pred.mean())).sum()
                  / ((x_true - x_true.mean()) ** 2).sum())  # fmt: skip
    x_first = err[..., 0].abs()[reappeared]
    return {
        "steps": int(released.sum()),
        "sheep_error": float(dist[released].mean()),
        "sheep_x_error": float(err[..., 0].abs()[released].mean()),
        "first5_error": float(dist[first].mean()),
        "first5_x_error": float(err[..., 0].abs()[first].mean()),
        "reappeared": int(reappeared.sum()),
        "reappear_x_error": float(x_first.mean()),
        "reappear_within_0.1": float((x_first < 0.1).double().mean()),
        "reappear_slope": slope,
        "reappear_x_bias": float(err[..., 0][reappeared].mean()),
        "reappear_y": float(pred[..., 3][reappeared].mean()),  # the truth is RELEASE_Y, -0.05
        "third_x_bias": float(err[..., 0][released & (released.long().cumsum(1) == 3)].mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--size", type=int, default=3200, help="first N test sequences")
    args = parser.parse_args()
    torch.set_num_threads(1)
    data = SequenceData.from_arrays(load_split(args.data, "test"))
    data = data.subset(slice(0, args.size))
    print("| checkpoint | released steps | sheep error | x error | first 5 steps | x, first 5 | "
          "x at reappearance | share within 0.1 | slope | x bias | predicted y (true -0.05) | "
          "x bias, 3rd step |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for ckpt in args.checkpoints:
        e = sheep_errors(ckpt, data)
        print(
            f"| {ckpt} | {e['steps']} | {e['sheep_error']:.3f} | {e['sheep_x_error']:.3f} | "
            f"{e['first5_error']:.3f} | {e['first5_x_error']:.3f} | {e['reappear_x_error']:.3f} | "
            f"{e['reappear_within_0.1']:.2f} | {e['reappear_slope']:.2f} | "
            f"{e['reappear_x_bias']:+.3f} | {e['reappear_y']:+.3f} | {e['third_x_bias']:+.3f} |"
        )


if __name__ == "__main__":
    main()
