"""Shepherd planning (supplement B.4).

Hidden: the occluded sheep (it waits behind the wall until the lever opens the gate), the gate
state and whether the cage is carried. The agent starts at the right holding the cage and has
60 steps to place the cage below the sheep, open the gate and let the sheep fall in - it must
predict where the hidden sheep will reappear.

Optimised, per predicted step: ``min(2, 2 * [sheep above the gate or masked] + |cage - sheep|)``
in observation units, summed over the horizon (H = 100). Lever and cage radii x1.5 in the
planning variant; success = sheep caught within 60 steps.

Headline: ``gatelord plan --task shepherd --model checkpoints/shepherd-gatelord.pt``.
"""

from __future__ import annotations

import torch

from environments import shepherd as shp
from tasks.base import Task, register_task

MAX_STEP_COST = 2.0
ABOVE_GATE_PENALTY = 2.0


def step_cost(pred_obs: torch.Tensor) -> torch.Tensor:
    """Clipped cage-sheep distance per step ``[N, H]`` from predicted observations ``[N, H, 7]``.

    A masked sheep reads as y = 1.5, so "not yet released" counts as above the gate (y > 0).
    """
    sheep, cage = pred_obs[..., 2:4], pred_obs[..., 4:6]
    above = (sheep[..., 1] > 0.0).to(pred_obs.dtype)
    dist = (cage - sheep).norm(dim=-1)
    return torch.clamp(ABOVE_GATE_PENALTY * above + dist, max=MAX_STEP_COST)


def make_task() -> Task:
    """The Shepherd planning task."""
    return Task(
        name="shepherd",
        env_id="Shepherd-v0",
        horizon=100,
        episode_steps=60,
        obs_dim=shp.OBS_DIM,
        act_dim=shp.ACT_DIM,
        step_cost=step_cost,
        success_key="caught",
        description="Shepherd: open the gate and catch the hidden sheep in the cage",
    )


register_task("shepherd", make_task)
