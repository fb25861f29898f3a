"""Robot Remote Control planning (supplement B.3).

Hidden: whether the agent controls the robot - the planner only ever sees the robot move after
the agent has touched the computer, so a model has to predict the control onset.

Optimised: the distance robot-goal summed over the horizon (H = 50), on predicted observations
(robot x - 2, robot y) against the goal at (2.5, -0.5). Planning variant: computer and goal
radii x1.5 (0.15); success = robot within 0.15 of the goal within 50 steps.

Headline: ``gatelord plan --task rrc --model oracle --episodes 100`` (iCEM, N = 256).
"""

from __future__ import annotations

import numpy as np
import torch

from core.worlds import get_world
from environments import _render
from environments import robot_remote_control as rrc
from tasks.base import Scene, Task, Visuals, register_task

GOAL_OBS = (rrc.GOAL[0] - 2.0, rrc.GOAL[1])  # goal in observation coordinates


def step_cost(pred_obs: torch.Tensor) -> torch.Tensor:
    """Robot-goal distance per step ``[N, H]`` from predicted observations ``[N, H, 4]``."""
    return (pred_obs[..., 2:4] - pred_obs.new_tensor(GOAL_OBS)).norm(dim=-1)


OBS_PARTS = {"agent": (0, 2), "robot": (2, 4)}
PLANNING_GOAL_RADIUS = rrc.GOAL_RADIUS * rrc.PLANNING_SCALE  # 0.15 arena units


def obs_success(obs: torch.Tensor, action_seqs: torch.Tensor) -> torch.Tensor:
    """``[N, H]`` bool: the observed robot is within the planning goal radius 0.15 of the goal."""
    return (obs[..., 2:4] - obs.new_tensor(GOAL_OBS)).norm(dim=-1) < PLANNING_GOAL_RADIUS


def state_success(simulator: rrc.RRCSimulator, state: rrc.RRCState) -> torch.Tensor:
    """``[N]`` bool: the robot is within the simulator's goal radius (as ``info["success"]``)."""
    return simulator.goal_distance(state) < simulator.goal_radius


def scene(env) -> Scene:
    """Rooms, computer and goal area of the (planning) env."""
    base = env.unwrapped
    boxes = {
        f"{name}_room": ((x0, y0), (x1 - x0, y1 - y0), _render.DARK)
        for name, ((x0, x1), (y0, y1)) in (("agent", rrc.AGENT_ROOM), ("robot", rrc.ROBOT_ROOM))
    }
    discs = {
        "computer": (rrc.COMPUTER, base.control_radius, _render.YELLOW),
        "goal": (rrc.GOAL, base.goal_radius, _render.GREEN),
    }
    return Scene(boxes=boxes, discs=discs)


def positions(obs: np.ndarray) -> dict[str, np.ndarray]:
    """Agent and robot positions ``[..., 2]`` in arena units from observations ``[..., 4]``."""
    return {"agent": obs[..., 0:2], "robot": obs[..., 2:4] + np.array([2.0, 0.0])}


def true_positions(env) -> dict[str, np.ndarray]:
    """Agent and robot positions from the env's state."""
    state = env.unwrapped.get_state()
    return {"agent": state.agent[0].numpy(), "robot": state.robot[0].numpy()}


VISUALS = Visuals(
    scene=scene,
    colors={"agent": _render.PINK, "robot": _render.BLUE},
    positions=positions,
    true_positions=true_positions,
)


def make_task() -> Task:
    """The RRC planning task."""
    world = get_world("rrc")
    return Task(
        name=world.name,
        env_id=world.env_id,
        horizon=50,
        episode_steps=50,
        obs_dim=world.obs_dim,
        act_dim=world.act_dim,
        step_cost=step_cost,
        success_key="success",
        description="Robot Remote Control: steer the robot into the goal area via the computer",
        visuals=VISUALS,
        obs_parts=OBS_PARTS,
        obs_success=obs_success,
        state_success=state_success,
    )


register_task("rrc", make_task)
