"""Export a Fetch dataset folder (:mod:`environments.fetch_data`) as Minari datasets.

One Minari dataset per split (``minari`` 0.5, arrow format), ids
``gatelord/fetch-<dataset>/<split>-v0``. Each sequence becomes an episode: observations
``[T+1, 11]``, actions ``[T, 4]``, reward 1.0 where the object is within 0.05 m of the goal (as
the env), no termination, truncation at the last step, infos ``state [T+1, 25]`` and the
per-step flags of ``meta["events"]`` (``grasped``, ``object_moved``, ``finger_contact``,
``grasped_geometric``); the episode seed and window start as the episode's seed and options.
The folder is read through :func:`environments.datasets.load_dataset`, so the export sees what
training sees. Needs the ``minari`` package (imported on use).

Symbols: T = steps per sequence (50 or 25).
"""

from __future__ import annotations

import os
import shutil
import warnings
from pathlib import Path

import numpy as np

from environments import datasets as dsets

SUCCESS_DISTANCE = 0.05  # m, object to goal: the env's success threshold (reward 1.0)


def export_minari(folder: str | Path, root: str | Path | None = None) -> dict[str, Path]:
    """Export every split of a Fetch dataset as a Minari dataset (``minari`` 0.5, arrow).

    Dataset ids ``gatelord/fetch-<dataset>/<split>-v0`` under ``root`` (default
    ``folder/minari``); load one with ``MINARI_DATASETS_PATH=<root>`` and
    ``minari.load_dataset(id)``, or ``minari.MinariDataset(<returned path>)``. Each sequence is
    an episode: observations ``[T+1, 11]``, actions, reward 1.0 where the object is within 0.05 m
    of the goal (as the env), truncated at the last step, infos ``grasped``, ``object_moved``,
    ``finger_contact``, ``grasped_geometric``, ``state``; seed and window start as the episode's
    seed and options. An existing export is replaced.

    Returns:
        {split: the Minari data path}.
    """
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    folder = Path(folder)
    meta, splits = dsets.load_dataset(folder)
    events = list(meta["events"])
    root = Path(root) if root is not None else folder / "minari"
    env = gym.make("FetchPickAndPlacePO-v0")
    paths = {}
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        for split, data in splits.items():
            dataset_id = f"gatelord/fetch-{meta['dataset']}/{split}-v0"
            shutil.rmtree(root / dataset_id, ignore_errors=True)
            success = np.linalg.norm(data["obs"][:, 1:, 3:6] - data["goal"][:, None], axis=-1)
            rewards = (success < SUCCESS_DISTANCE).astype(np.float64)
            steps = data["actions"].shape[1]
            buffers = [
                EpisodeBuffer(
                    id=i,
                    seed=int(data["seed"][i]),
                    options={"window_start": int(data["window_start"][i])},
                    observations=data["obs"][i].astype(np.float64),
                    actions=data["actions"][i],
                    rewards=rewards[i].tolist(),
                    terminations=[False] * steps,
                    truncations=[False] * (steps - 1) + [True],
                    # 1-D infos as lists: minari 0.5.4 cannot read back [T+1] arrays
                    infos={"state": data["state"][i]}
                    | {name: data[name][i].tolist() for name in events},
                )
                for i in range(len(data["seed"]))
            ]
            with warnings.catch_warnings():  # its reminders to set author, permalink, ...
                warnings.simplefilter("ignore", UserWarning)
                minari.create_dataset_from_buffers(
                    dataset_id,
                    buffers,
                    env=env,
                    eval_env=env,
                    algorithm_name=f"gatelord fetch_data ({meta['policy']})",
                    author="gatelord",
                    description=f"GateL0RD Fetch Pick&Place {meta['dataset']} {split} split "
                    f"(spec {meta['spec_hash']})",
                    data_format="arrow",
                    requirements=["mujoco<3.12", "gymnasium-robotics==1.4.2"],
                )
            paths[split] = root / dataset_id / "data"
    finally:
        env.close()
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
    return paths


__all__ = ["export_minari"]
