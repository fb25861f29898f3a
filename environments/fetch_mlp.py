"""The MLP data policy of Fetch Pick&Place and its checkpoint file.

:class:`FetchPolicy` maps the full 25-dim state (``info["state"]``) and the goal
(``info["goal"]``) to an action in [-1, 1]^4: an MLP (2 x 256, ReLU, tanh output) on the state,
the goal and ``goal - object``, the 31 inputs normalised by mean/std buffers. It is the policy
that the Fetch datasets run (:mod:`environments.fetch_sources` loads its checkpoints); it is
built by distillation from a planner (:mod:`jobs.fetch_policy`).

A checkpoint (:func:`save_policy`, :func:`load_policy`) is a weights-only ``torch.save`` dict:
``kind`` (:data:`CHECKPOINT_KIND`), ``version``, ``hidden`` (the hidden widths),
``state_dict`` and ``report`` (the JSON-able build report).
"""

from __future__ import annotations

import json
import os

import numpy as np
import torch
from torch import nn

from core.files import write_torch
from environments.fetch import ACT_DIM, STATE_DIM

GOAL_DIM = 3
IN_DIM = STATE_DIM + 2 * GOAL_DIM  # state, goal, goal - object
CHECKPOINT_KIND = "fetch-policy"
CHECKPOINT_VERSION = 1

__all__ = ["CHECKPOINT_KIND", "FetchPolicy", "load_policy", "save_policy"]


class FetchPolicy(nn.Module):
    """MLP policy ``(state [25], goal [3]) -> action [4]`` in [-1, 1] (tanh output).

    Args:
        hidden: Widths of the hidden layers (ReLU).
    """

    def __init__(self, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        self.hidden = tuple(int(h) for h in hidden)
        layers: list[nn.Module] = []
        width = IN_DIM
        for h in self.hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, ACT_DIM))
        self.net = nn.Sequential(*layers)
        self.register_buffer("in_mean", torch.zeros(IN_DIM))
        self.register_buffer("in_std", torch.ones(IN_DIM))

    @staticmethod
    def features(state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """``[B, 31]`` raw inputs: state, goal, goal - object."""
        return torch.cat([state, goal, goal - state[..., 3:6]], dim=-1)

    def set_normalization(self, states: np.ndarray, goals: np.ndarray) -> None:
        """Fit the input mean/std buffers on ``states [M, 25]`` and ``goals [M, 3]``."""
        x = self.features(torch.as_tensor(states).float(), torch.as_tensor(goals).float())
        self.in_mean.copy_(x.mean(0))
        self.in_std.copy_(x.std(0, correction=0).clamp_min(1e-3))

    def forward(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Actions ``[B, 4]`` of ``state [B, 25]`` and ``goal [B, 3]``."""
        x = (self.features(state, goal) - self.in_mean) / self.in_std
        return torch.tanh(self.net(x))

    @torch.inference_mode()
    def act(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Numpy float32 actions ``[4]``/``[B, 4]`` of ``state [25]/[B, 25]``, ``goal [3]/[B, 3]``.

        One goal ``[3]`` may serve a batch of states. No gradients.
        """
        state, goal = np.asarray(state), np.asarray(goal)
        single = state.ndim == 1
        s = torch.as_tensor(state, dtype=torch.float32).reshape(-1, STATE_DIM)
        g = torch.as_tensor(goal, dtype=torch.float32).reshape(-1, GOAL_DIM)
        if g.shape[0] == 1 and s.shape[0] > 1:
            g = g.expand(s.shape[0], GOAL_DIM)
        out = self(s, g).numpy()
        return out[0] if single else out


def save_policy(policy: FetchPolicy, path: str | os.PathLike, report: dict | None = None) -> None:
    """Write ``policy`` and a JSON-able ``report`` to ``path`` atomically."""
    payload = {
        "kind": CHECKPOINT_KIND,
        "version": CHECKPOINT_VERSION,
        "hidden": list(policy.hidden),
        "state_dict": {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()},
        "report": json.loads(json.dumps(report or {})),
    }
    write_torch(path, payload)


def load_policy(path: str | os.PathLike) -> tuple[FetchPolicy, dict]:
    """Load ``(policy, report)`` written by :func:`save_policy`.

    Raises:
        ValueError: If ``path`` is not a Fetch policy checkpoint.
    """
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: not a Fetch policy checkpoint ({exc})") from exc
    if not isinstance(payload, dict) or payload.get("kind") != CHECKPOINT_KIND:
        raise ValueError(f"{path}: not a Fetch policy checkpoint (no kind={CHECKPOINT_KIND!r})")
    try:
        policy = FetchPolicy(tuple(payload["hidden"]))
        policy.load_state_dict(payload["state_dict"])
    except Exception as exc:
        raise ValueError(f"{path}: broken Fetch policy checkpoint ({exc})") from exc
    policy.eval()
    return policy, dict(payload.get("report", {}))
