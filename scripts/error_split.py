"""Autoregressive RRC prediction error split by observation part and by control.

Usage: ``python scripts/error_split.py CHECKPOINT.pt [DATA_DIR ...]`` (default: data/rrc-time and
data/rrc-random, test split). Prints the MSE on the agent dims (x, y), on the robot dims, and on
the robot dims of sequences with and without the control event.
"""

import sys

import torch

from environments.datasets import load_split
from world_models.checkpoint import load_checkpoint
from world_models.data import SequenceData
from world_models.evaluate import predict


def main(checkpoint: str, folders: list[str]) -> None:
    torch.set_num_threads(1)
    model, _ = load_checkpoint(checkpoint, task="rrc")
    for folder in folders:
        data = SequenceData.from_arrays(load_split(folder, "test"))
        err = (predict(model, data).pred_obs - data.obs[:, 1:]) ** 2  # [S, T, D]
        controlled = data.events["controlled"][:, -1]
        robot = err[..., 2:]
        print(f"{folder}: all {err.mean():.2e}  agent {err[..., :2].mean():.2e}  robot "
              f"{robot.mean():.2e}  (robot, control sequences {robot[controlled].mean():.2e}, "
              f"no control {robot[~controlled].mean():.2e})")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:] or ["data/rrc-time", "data/rrc-random"])
