"""Fetch Pick&Place planning (supplement B.5; iCEM's Fetch settings).

The goal is hidden from the 11-dim observation, and it changes every episode: the env reports
it in ``info["goal"]`` after ``reset`` and the task binds it into the cost
(:meth:`tasks.base.Task.for_episode`). So a model-based planner - the ground-truth oracle or a
learned world model - predicts observations only, and the task scores them against the goal it
holds, as a robot's planner would score its predictions against a commanded target.

Optimised, per predicted step: ``|object - goal| + 0.1 |gripper - object|`` (metres), summed
over the horizon; the second term leads the gripper to the object before it has moved.
Success = object within 0.05 m of the goal (the env's ``is_success``) within 50 steps; the
same test on (predicted) observations is :func:`goal_success`, bound per episode as well.

Budget: iCEM as in Pinneri et al.'s Fetch settings - 40 candidates, 3 iterations, horizon 30,
colored noise beta 3.

Headline: ``gatelord plan --task fetch --model oracle``.
"""

from __future__ import annotations

import numpy as np
import torch

from core.worlds import get_world
from environments import _render, fetch
from tasks.base import Scene, Task, Visuals, register_task

GRIPPER_WEIGHT = 0.1
HORIZON = 30
EPISODE_STEPS = 50
PLANNER_DEFAULTS = {"num_samples": 40, "num_iterations": 3}
TABLE = ((1.05, 0.40, 0.40), (0.50, 0.70, 0.02))  # top of the table: min corner, size (metres)


def goal_cost(pred_obs: torch.Tensor | np.ndarray, goal: torch.Tensor | np.ndarray):
    """``[N, H]`` cost of predicted observations ``[N, H, 11]`` towards ``goal [3]``.

    Torch tensors give a tensor (the planning task's cost); numpy arrays give a numpy array,
    with ``np.linalg.norm`` (the guided expert of the Fetch data policy plans with it, in float64
    on the simulator's observations). The two norms may differ in the last bit.
    """
    if isinstance(pred_obs, np.ndarray):
        to_goal = np.linalg.norm(pred_obs[..., 3:6] - goal, axis=-1)
        to_object = np.linalg.norm(pred_obs[..., 6:9], axis=-1)
    else:
        obj = pred_obs[..., 3:6]
        to_goal = (obj - goal.to(pred_obs)).norm(dim=-1)
        to_object = pred_obs[..., 6:9].norm(dim=-1)
    return to_goal + GRIPPER_WEIGHT * to_object


def goal_success(obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """``[N, H]`` bool: the object of observations ``[N, H, 11]`` is within 0.05 m of ``goal``.

    As the env's ``is_success`` (gymnasium-robotics ``_is_success``: ``goal_distance < 0.05``,
    strictly), computed in float64; float32 observations differ from the env's float64 ones
    by their rounding (< 1e-7 m).
    """
    obj = obs[..., 3:6].to(torch.float64)
    distance = torch.linalg.vector_norm(obj - goal.to(obj), dim=-1)
    return distance < fetch.SUCCESS_DISTANCE


def _no_goal(pred_obs: torch.Tensor) -> torch.Tensor:
    raise ValueError("fetch: the cost needs the episode's goal; use task.for_episode(info)")


def scene(env) -> Scene:
    """The table top and the goal (3D, metres)."""
    goal = tuple(float(x) for x in env.unwrapped.goal)
    return Scene(
        boxes={"table": (TABLE[0], TABLE[1], _render.DARK)},
        discs={"goal": (goal, fetch.SUCCESS_DISTANCE, _render.GREEN)},
    )


def positions(obs: np.ndarray) -> dict[str, np.ndarray]:
    """Gripper and object positions ``[..., 3]`` from observations ``[..., 11]``."""
    return {"gripper": obs[..., 0:3], "object": obs[..., 3:6]}


def true_positions(env) -> dict[str, np.ndarray]:
    """Gripper and object positions of the live env."""
    obs = fetch.observe(env.unwrapped.mj_data, env.unwrapped.ids)
    return positions(obs)


VISUALS = Visuals(
    scene=scene,
    colors={"gripper": _render.PINK, "object": _render.BLUE},
    positions=positions,
    true_positions=true_positions,
)


def make_task() -> Task:
    """The Fetch Pick&Place planning task."""
    world = get_world("fetch")
    return Task(
        name=world.name,
        env_id=world.env_id,
        horizon=HORIZON,
        episode_steps=EPISODE_STEPS,
        obs_dim=world.obs_dim,
        act_dim=world.act_dim,
        step_cost=_no_goal,
        success_key="is_success",
        description="Fetch Pick&Place: bring the cube to a goal on the table or in the air",
        visuals=VISUALS,
        obs_parts=dict(fetch.OBS_PARTS),
        goal_cost=goal_cost,
        goal_success=goal_success,
        planner_defaults=PLANNER_DEFAULTS,
    )


register_task("fetch", make_task)
