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

import numpy as np
import torch

from core.worlds import get_world
from environments import _render
from environments import shepherd as shp
from tasks.base import Scene, Task, Visuals, register_task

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


OBS_PARTS = {"agent": (0, 2), "sheep": (2, 4), "cage": (4, 6), "wall": (6, 7)}
PLANNING_CAGE_RADIUS = shp.CAGE_RADIUS * shp.PLANNING_SCALE  # 0.15 arena units


def _world_torch(p: torch.Tensor) -> torch.Tensor:
    """Observation coordinates ``[..., 2]`` -> arena units ``[..., 2]``."""
    return torch.stack([p[..., 0] * 2.0 + 1.0, p[..., 1]], dim=-1)


def obs_success(obs: torch.Tensor, action_seqs: torch.Tensor) -> torch.Tensor:
    """``[N, H]`` bool: the observations show the sheep caught (planning cage radius 0.15).

    Caught, as in the env: the sheep has left the stable (observed y < 0, which a masked sheep
    at y = 1.5 never has), it is within the cage radius of the cage (arena units), and the cage
    is not held. Whether the cage is held is hidden; it is read from the action: held after a
    step iff ``a[2] > 0`` and the agent is within the cage radius of the cage (a carried cage
    moves with the agent, so it stays within that radius).
    """
    agent, sheep, cage = (_world_torch(obs[..., i : i + 2]) for i in (0, 2, 4))  # [N, H, 2]
    released = obs[..., 3] < 0.0
    near = (cage - sheep).norm(dim=-1) < PLANNING_CAGE_RADIUS
    held = (action_seqs[..., 2] > 0) & ((agent - cage).norm(dim=-1) < PLANNING_CAGE_RADIUS)
    return released & near & ~held


def state_success(simulator, state: shp.ShepherdState) -> torch.Tensor:
    """``[N]`` bool: the sheep is caught in the simulator state."""
    return state.caught


def scene(env) -> Scene:
    """Field, stable, this episode's wall, gate and lever."""
    base = env.unwrapped
    wall = float(base.get_state().wall[0])
    (fx0, fx1), (fy0, fy1) = shp.FIELD
    gx0, gx1 = shp.GATE_X
    boxes = {
        "field": ((fx0, fy0), (fx1 - fx0, fy1 - fy0), _render.DARK),
        "stable": ((gx0, 0.0), (gx1 - gx0, shp.SHEEP_START_Y), _render.DARK),
        "wall": ((gx0, 0.0), (gx1 - gx0, wall), _render.ORANGE),
        "gate": ((gx0, -0.05), (gx1 - gx0, 0.05), _render.BROWN),
    }
    discs = {"lever": (shp.LEVER, base.lever_radius, _render.YELLOW)}
    return Scene(boxes=boxes, discs=discs)


def _world(p: np.ndarray) -> np.ndarray:
    return np.stack([p[..., 0] * 2.0 + 1.0, p[..., 1]], axis=-1)


def positions(obs: np.ndarray) -> dict[str, np.ndarray]:
    """Agent, sheep and cage ``[..., 2]`` in arena units; the masked sheep is NaN."""
    sheep = _world(obs[..., 2:4])
    masked = obs[..., 3] > 1.0
    sheep = np.where(masked[..., None], np.nan, sheep)
    return {"agent": _world(obs[..., 0:2]), "sheep": sheep, "cage": _world(obs[..., 4:6])}


def true_positions(env) -> dict[str, np.ndarray]:
    """Agent, sheep (also while hidden) and cage from the env's state."""
    s = env.unwrapped.get_state()
    return {"agent": s.agent[0].numpy(), "sheep": s.sheep[0].numpy(), "cage": s.cage[0].numpy()}


VISUALS = Visuals(
    scene=scene,
    colors={"agent": _render.PINK, "sheep": _render.CYAN, "cage": _render.PURPLE},
    positions=positions,
    true_positions=true_positions,
)


def make_task() -> Task:
    """The Shepherd planning task."""
    world = get_world("shepherd")
    return Task(
        name=world.name,
        env_id=world.env_id,
        horizon=100,
        episode_steps=60,
        obs_dim=world.obs_dim,
        act_dim=world.act_dim,
        step_cost=step_cost,
        success_key="caught",
        description="Shepherd: open the gate and catch the hidden sheep in the cage",
        visuals=VISUALS,
        obs_parts=OBS_PARTS,
        obs_success=obs_success,
        state_success=state_success,
    )


register_task("shepherd", make_task)
