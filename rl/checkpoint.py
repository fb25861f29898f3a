"""Policy checkpoints: one ``.pt`` file holding a plain dict, loaded ``weights_only``.

The dict holds ``format_version``, ``kind`` (``"rl-policy"``), ``config`` (the
:class:`~rl.ppo.PPOConfig` as a dict), ``n_actions``, ``state_dict`` (the
:class:`~rl.model.ACModel`), ``optimizer`` (Adam's state_dict), ``progress`` (``updates``,
``passes``, ``frames``), ``rng`` (the global torch generator's state) and ``summary`` (JSON-able
results). It is written atomically (:func:`core.files.atomic_write`) and read only with
``torch.load(..., weights_only=True)``, so no code in a file ever runs.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import torch

from core.files import write_torch
from rl.model import ACModel

FORMAT_VERSION = 1
KIND = "rl-policy"
_KEYS = ("format_version", "kind", "config", "n_actions", "state_dict", "optimizer", "progress",
         "rng", "summary")


class PolicyCheckpointError(ValueError):
    """A policy checkpoint cannot be read or used; the message names the file."""


def save_policy(path: str | os.PathLike, model: ACModel, config: dict, *,
                optimizer: torch.optim.Optimizer | None = None, progress: dict | None = None,
                summary: dict | None = None) -> Path:
    """Writes the model (and what resuming needs) to ``path`` atomically.

    Args:
        path: destination ``.pt`` file; its folder is created if missing.
        model: the actor-critic.
        config: the run's settings (``PPOConfig.to_dict()``).
        optimizer: its state is stored for resuming. Default: none.
        progress: ``updates``, ``passes``, ``frames``. Default: ``{}``.
        summary: JSON-able results. Default: ``{}``.

    Returns:
        The path written.
    """
    payload = {
        "format_version": FORMAT_VERSION,
        "kind": KIND,
        "config": dict(config),
        "n_actions": model.n_actions,
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "progress": dict(progress or {}),
        "rng": torch.get_rng_state(),
        "summary": dict(summary or {}),
    }

    return write_torch(path, payload)


def read_policy(path: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint dict at ``path``; :class:`PolicyCheckpointError` if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise PolicyCheckpointError(f"policy checkpoint {path} does not exist or is not a file")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise PolicyCheckpointError(f"policy checkpoint {path} refused: it contains pickled "
                                    "code; checkpoints are loaded with weights_only=True"
                                    ) from None
    except Exception as error:  # truncated zip, not a torch file, ...
        raise PolicyCheckpointError(f"policy checkpoint {path} is not readable: "
                                    f"{type(error).__name__}") from None
    if not isinstance(data, dict) or data.get("kind") != KIND:
        raise PolicyCheckpointError(f"{path} is not a policy checkpoint")
    missing = [k for k in _KEYS if k not in data]
    if missing or data["format_version"] != FORMAT_VERSION:
        raise PolicyCheckpointError(f"policy checkpoint {path}: missing keys {missing} or "
                                    f"format {data['format_version']!r} != {FORMAT_VERSION}")
    return data


def model_from(data: dict[str, Any]) -> ACModel:
    """Rebuilds the (eval-mode) actor-critic of a checkpoint dict."""
    cfg = data["config"]
    model = ACModel(data["n_actions"], cfg["cell"], cfg["hidden_size"],
                    gate_noise_std=cfg["gate_noise_std"])
    model.load_state_dict(data["state_dict"])
    return model.eval()
