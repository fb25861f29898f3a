"""The planning-task protocol (docs/architecture.md) and the registry of tasks.

A task glues an environment to what the planner optimises: a cost on *predicted observations*
(so the same cost serves the oracle and every learned model), a success test on the env's
``info``, the planning horizon and the episode length. Environments know nothing about costs
and planners know nothing about tasks.

Symbols: N = candidate action sequences, H = horizon.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import environments  # noqa: F401  (registers the env ids)
from core.worlds import planning_world_names


@dataclass(frozen=True, kw_only=True)
class Task:
    """A planning task.

    Attributes:
        name: short name used on the command line (``rrc``, ``shepherd``).
        env_id: registered Gymnasium id.
        horizon: planning horizon H.
        episode_steps: MPC steps per episode.
        obs_dim: observation size.
        act_dim: action size.
        step_cost: ``[N, H, obs_dim] -> [N, H]`` cost of every predicted step.
        success_key: the ``info`` flag that means success.
        description: one line for ``--help`` and tables.
        visuals: how to draw the task (Rerun logs), or None.
        obs_parts: object name -> ``(start, stop)`` observation indices, in observation order
            (e.g. ``agent``, ``sheep``, ``cage``, ``wall``); ``gatelord diagnose`` names the part
            where predicted and real observations first diverge.
        obs_success: ``(obs [N, H, obs_dim], act [N, H, act_dim]) -> [N, H]`` bool, whether
            (predicted) observations after these actions show the goal reached at each step;
            see :meth:`predicts_success`.
        state_success: ``(simulator, state) -> [N]`` bool, success read from a ground-truth
            simulator state (as ``info[success_key]`` of the env); see :meth:`true_success`.
        goal_cost: for tasks whose goal changes per episode and is not observed (Fetch):
            ``(pred_obs [N, H, obs_dim], goal) -> [N, H]``; :meth:`for_episode` binds the goal
            that the env reports as ``info["goal"]`` after ``reset``. ``step_cost`` is then
            only a placeholder.
        goal_success: the same for success: ``(obs [N, H, obs_dim], goal) -> [N, H]`` bool,
            whether observations show the goal reached; :meth:`for_episode` binds the goal
            (float64, as the env reports it) into ``obs_success`` and ``state_success`` (the
            latter on ``simulator.observe(state)``); the task without a goal leaves those two
            unset.
        planner_defaults: optimizer settings of this task's documented budget (e.g. Fetch:
            ``num_samples`` 40) that the command-line options override.
    """

    name: str
    env_id: str
    horizon: int
    episode_steps: int
    obs_dim: int
    act_dim: int
    step_cost: Callable[[torch.Tensor], torch.Tensor] = field(repr=False)
    success_key: str
    description: str
    visuals: Visuals | None = field(default=None, repr=False)
    obs_parts: dict[str, tuple[int, int]] = field(default_factory=dict, repr=False)
    obs_success: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = field(
        default=None, repr=False
    )
    state_success: Callable[[Any, Any], torch.Tensor] | None = field(default=None, repr=False)
    goal_cost: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = field(
        default=None, repr=False
    )
    goal_success: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = field(
        default=None, repr=False
    )

    planner_defaults: dict[str, Any] = field(default_factory=dict, repr=False)

    def for_episode(self, info: dict[str, Any]) -> Task:
        """The task of one episode, towards ``info["goal"]``.

        With a ``goal_cost`` the cost is bound to the goal (float32), with a ``goal_success``
        ``obs_success`` and ``state_success`` (float64 goal). The planner loop calls this after
        ``env.reset``; tasks with a fixed goal return self.
        """
        if self.goal_cost is None and self.goal_success is None:
            return self
        if "goal" not in info:
            raise ValueError(f"{self.name}.for_episode: the env's reset info has no 'goal'")
        changes: dict[str, Any] = {}
        if self.goal_cost is not None:
            goal = torch.as_tensor(np.asarray(info["goal"]), dtype=torch.float32)
            changes["step_cost"] = functools.partial(self.goal_cost, goal=goal)
        if self.goal_success is not None:
            goal64 = torch.as_tensor(np.asarray(info["goal"]), dtype=torch.float64)
            changes["obs_success"] = functools.partial(_obs_goal_success, self.goal_success, goal64)
            changes["state_success"] = functools.partial(
                _state_goal_success, self.goal_success, goal64
            )
        return dataclasses.replace(self, **changes)

    def make_env(self, planning: bool = True, render_mode: str | None = None) -> gym.Env:
        """The task's env; ``planning=True`` gives the planning variant (radii x1.5)."""
        return gym.make(
            self.env_id,
            planning=planning,
            render_mode=render_mode,
            max_episode_steps=self.episode_steps,
        )

    def cost(self, pred_obs: torch.Tensor) -> torch.Tensor:
        """Total cost ``[N]`` of predicted observations ``[N, H, obs_dim]`` (lower is better)."""
        if pred_obs.dim() != 3 or pred_obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"{self.name}.cost: pred_obs must be [N, H, obs_dim={self.obs_dim}], "
                f"got {tuple(pred_obs.shape)}"
            )
        return self.step_cost(pred_obs).sum(dim=1)

    def success(self, info: dict[str, Any]) -> bool:
        """Whether the episode has reached the goal."""
        return bool(info[self.success_key])

    def predicts_success(self, obs: torch.Tensor, action_seqs: torch.Tensor) -> torch.Tensor:
        """Whether observations show the goal reached, per step (the planning variant's radii).

        This reads success from observations only, so it applies to a model's predictions as
        well as to real observations; hidden state that the observation lacks is inferred from
        the actions where the task needs it (Shepherd: whether the cage is held).

        Args:
            obs: ``[N, H, obs_dim]`` observations ``o_{t+1} .. o_{t+H}``.
            action_seqs: ``[N, H, act_dim]`` the actions that led to them.

        Returns:
            ``[N, H]`` bool.

        Raises:
            ValueError: If the shapes are wrong or the task defines no ``obs_success``.
        """
        if self.obs_success is None:
            raise ValueError(f"{self.name}.predicts_success: {self._no_success('obs_success')}")
        if obs.dim() != 3 or obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"{self.name}.predicts_success: obs must be [N, H, obs_dim={self.obs_dim}], "
                f"got {tuple(obs.shape)}"
            )
        if action_seqs.shape != (*obs.shape[:2], self.act_dim):
            raise ValueError(
                f"{self.name}.predicts_success: action_seqs must be "
                f"[N, H, act_dim={self.act_dim}] = {(*obs.shape[:2], self.act_dim)}, "
                f"got {tuple(action_seqs.shape)}"
            )
        return self.obs_success(obs, action_seqs)

    def true_success(self, simulator: Any, state: Any) -> torch.Tensor:
        """``[N]`` bool: success in a ground-truth simulator state (what the env's info says).

        Args:
            simulator: the env's ``simulator()`` (its thresholds, e.g. the goal radius).
            state: a batch-N state of that simulator.

        Raises:
            ValueError: If the task defines no ``state_success``.
        """
        if self.state_success is None:
            raise ValueError(f"{self.name}.true_success: {self._no_success('state_success')}")
        return self.state_success(simulator, state)

    def _no_success(self, name: str) -> str:
        if self.goal_success is not None:
            return "success needs the episode's goal; use task.for_episode(info) first"
        return f"the task defines no {name}"


def _obs_goal_success(goal_success, goal, obs: torch.Tensor, action_seqs: torch.Tensor):
    """``obs_success`` of a per-episode goal: ``goal_success(obs, goal)`` (actions unused)."""
    return goal_success(obs, goal)


def _state_goal_success(goal_success, goal, simulator: Any, state: Any) -> torch.Tensor:
    """``state_success`` of a per-episode goal: ``goal_success`` on ``simulator.observe``."""
    obs = simulator.observe(state)  # [N, obs_dim]
    return goal_success(obs[:, None], goal)[:, 0]


Color = tuple[int, int, int]


@dataclass(frozen=True)
class Scene:
    """Static geometry of one episode for drawing (arena units).

    Attributes:
        boxes: name -> (min corner [2], size [2], colour) of walls, rooms, the stable.
        discs: name -> (centre [2], radius, colour) of computer, goal, lever, ...
    """

    boxes: dict[str, tuple[tuple[float, float], tuple[float, float], Color]]
    discs: dict[str, tuple[tuple[float, float], float, Color]]


@dataclass(frozen=True, kw_only=True)
class Visuals:
    """How to draw a task: scene, object colours and object positions from observations.

    Attributes:
        scene: env -> :class:`Scene` after ``reset``.
        colors: object name -> colour.
        positions: observations ``[..., obs_dim]`` -> {object: ``[..., 2]`` arena units}, NaN
            where an object is not observed (the masked sheep).
        true_positions: env -> {object: ``[2]``} from the env's full (hidden) state.
    """

    scene: Callable[[gym.Env], Scene]
    colors: dict[str, Color]
    positions: Callable[[np.ndarray], dict[str, np.ndarray]]
    true_positions: Callable[[gym.Env], dict[str, np.ndarray]]


_REGISTRY: dict[str, Callable[[], Task]] = {}


def register_task(name: str, factory: Callable[[], Task]) -> None:
    """Make ``get_task(name)`` return ``factory()``.

    Raises:
        ValueError: if ``name`` is not a world of :mod:`core.worlds` marked ``planning``.
    """
    if name not in planning_world_names():
        raise ValueError(
            f"register_task: {name!r} is not a planning world of core.worlds (planning=True); "
            f"those are {', '.join(planning_world_names())}"
        )
    _REGISTRY[name] = factory


def task_names() -> tuple[str, ...]:
    """Names of the registered tasks."""
    return tuple(sorted(_REGISTRY))


def get_task(name: str) -> Task:
    """The task called ``name``; an unknown name lists the valid choices."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown task {name!r}; choose one of {', '.join(task_names())}")
    return _REGISTRY[name]()
