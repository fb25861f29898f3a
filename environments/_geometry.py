"""Geometry and input checks shared by the environments and their batched simulators.

All positions are in *arena units* (the world coordinates of docs/environments.md). The numpy
environments and the torch simulators call the same helpers so that both compute every step
with the same float32 operations in the same order.
"""

from __future__ import annotations

import numpy as np
import torch

DTYPE = np.float32


def validate_action(env_name: str, action, act_dim: int) -> np.ndarray:
    """Return ``action`` as a float32 vector in ``[-1, 1]^act_dim`` or raise ``ValueError``.

    Finite values outside the bounds are clipped (as Gymnasium's ``ClipAction`` would); a wrong
    shape, NaN or inf is an error that names the expected shape and bounds.
    """
    arr = np.asarray(action, dtype=DTYPE)
    if arr.shape != (act_dim,):
        raise ValueError(
            f"{env_name}.step: action must have shape ({act_dim},) with values in [-1, 1], "
            f"got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(
            f"{env_name}.step: action must be finite values in [-1, 1]^{act_dim}, "
            f"got {arr.tolist()}"
        )
    return np.clip(arr, -1.0, 1.0)


def within_np(a: np.ndarray, b: np.ndarray, radius: float) -> bool:
    """Whether the points ``a`` and ``b`` ([2]) are closer than ``radius`` (strict)."""
    d = a - b
    return bool(d[0] * d[0] + d[1] * d[1] < DTYPE(radius) * DTYPE(radius))


def within_torch(a: torch.Tensor, b: torch.Tensor, radius: float) -> torch.Tensor:
    """Batched :func:`within_np` for ``[N, 2]`` points (or broadcastable); returns ``[N]``."""
    d = a - b
    r = torch.tensor(radius, dtype=torch.float32).to(a.dtype)
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] < r * r


Box = tuple[tuple[float, float], tuple[float, float]]  # ((x0, x1), (y0, y1)), arena units


def clip_box_np(p: np.ndarray, box: Box) -> np.ndarray:
    """Clip a point ``[2]`` (float32) into an axis-aligned box."""
    (x0, x1), (y0, y1) = box
    return np.array([np.clip(p[0], DTYPE(x0), DTYPE(x1)), np.clip(p[1], DTYPE(y0), DTYPE(y1))])


def clip_box_torch(p: torch.Tensor, box: Box) -> torch.Tensor:
    """Batched :func:`clip_box_np` for points ``[N, 2]``, with the same float32 bounds."""
    (x0, x1), (y0, y1) = box
    lo = p.new_tensor(np.array([x0, y0], dtype=DTYPE))
    hi = p.new_tensor(np.array([x1, y1], dtype=DTYPE))
    return torch.maximum(torch.minimum(p, hi), lo)


def as_batch(x: torch.Tensor, n: int) -> torch.Tensor:
    """Broadcast a state tensor with leading batch 1 (or none) to batch ``n``."""
    if x.dim() == 0 or x.shape[0] != n:
        return x.expand(n, *x.shape[1:]) if x.dim() > 0 else x.expand(n)
    return x
