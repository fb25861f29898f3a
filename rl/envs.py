"""MiniGrid environments for the agent: the 7x7x3 egocentric view only, batched synchronously.

``minigrid`` is imported on first use (it registers the ``MiniGrid-*`` ids with gymnasium).

:func:`fast_view` computes MiniGrid's egocentric view (``gen_obs()["image"]``: the slice of the
grid in front of the agent, rotated, with the cells behind walls and closed doors hidden)
without building the intermediate ``Grid`` objects; :func:`make_env` makes the environment use
it (``fast_view=False``: MiniGrid's own). The views are equal (tested on every environment of
the paper's experiments); the environment steps about twice as fast.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

_OUTSIDE = None  # minigrid.core.world_object.Wall(): the cells outside the grid (set on first use)
_INDEXES: dict[tuple[int, ...], list[int]] = {}
_EMPTY, _UNSEEN = (1, 0, 0), (0, 0, 0)  # the codes of an empty and of a hidden cell


def _view_indexes(size: int, width: int, height: int, x: int, y: int, direction: int
                  ) -> list[int]:
    """Indexes into ``Grid.grid`` of the view's cells, column by column (-1: outside)."""
    key = (size, width, height, x, y, direction)
    if key not in _INDEXES:
        fx, fy = ((1, 0), (0, 1), (-1, 0), (0, -1))[direction]  # minigrid's DIR_TO_VEC
        rx, ry = -fy, fx  # the agent's right
        indexes = []
        for i in range(size):
            for j in range(size):
                cx = x + fx * (size - 1 - j) + rx * (i - size // 2)
                cy = y + fy * (size - 1 - j) + ry * (i - size // 2)
                indexes.append(cy * width + cx if 0 <= cx < width and 0 <= cy < height else -1)
        _INDEXES[key] = indexes
    return _INDEXES[key]


def fast_view(env) -> np.ndarray:
    """``env.gen_obs()["image"]`` of a ``MiniGridEnv`` (``[V, V, 3]`` uint8, V the view size).

    The same result as ``MiniGridEnv.gen_obs_grid`` and ``Grid.encode``: view cell (i, j) is
    the grid cell ``V - 1 - j`` ahead of the agent and ``i - V // 2`` to its right (a wall
    outside the grid); unless the environment sees through walls, a cell is visible as
    ``Grid.process_vis`` propagates visibility from the agent (row by row away from it, not past
    cells that cannot be seen behind); the agent's cell shows what it carries (or is empty);
    hidden cells are 0 (unseen).
    """
    global _OUTSIDE
    if _OUTSIDE is None:
        from minigrid.core.world_object import Wall

        _OUTSIDE = Wall()
    size, last = env.agent_view_size, env.agent_view_size - 1
    grid, outside = env.grid, _OUTSIDE
    cells = grid.grid
    flat = [cells[k] if k >= 0 else outside for k in _view_indexes(
        size, grid.width, grid.height, *env.agent_pos, env.agent_dir)]
    view = [flat[i * size:(i + 1) * size] for i in range(size)]  # view[i][j]
    if env.see_through_walls:
        visible = [[True] * size for _ in range(size)]
    else:
        see = [[obj is None or obj.see_behind() for obj in column] for column in view]
        visible = [[False] * size for _ in range(size)]
        visible[size // 2][last] = True
        for j in range(last, -1, -1):  # Grid.process_vis
            for i in range(last):
                if visible[i][j] and see[i][j]:
                    visible[i + 1][j] = True
                    if j > 0:
                        visible[i + 1][j - 1] = visible[i][j - 1] = True
            for i in range(last, 0, -1):
                if visible[i][j] and see[i][j]:
                    visible[i - 1][j] = True
                    if j > 0:
                        visible[i - 1][j - 1] = visible[i][j - 1] = True
    view[size // 2][last] = env.carrying
    codes: list[int] = []
    for column, seen_column in zip(view, visible, strict=True):
        for obj, seen in zip(column, seen_column, strict=True):
            codes += (obj.encode() if obj is not None else _EMPTY) if seen else _UNSEEN
    return np.frombuffer(bytearray(codes), dtype=np.uint8).reshape(size, size, 3)


class _FastGenObs:
    """``MiniGridEnv.gen_obs`` with :func:`fast_view`, for one environment (picklable)."""

    def __init__(self, env) -> None:
        self.env = env

    def __call__(self) -> dict:
        env = self.env
        return {"image": fast_view(env), "direction": env.agent_dir, "mission": env.mission}


def use_fast_view(env: gym.Env) -> bool:
    """Makes the MiniGrid environment under ``env`` observe through :func:`fast_view`.

    Only where its class keeps ``MiniGridEnv``'s ``gen_obs`` and ``gen_obs_grid``; returns
    whether it does now.
    """
    from minigrid.minigrid_env import MiniGridEnv

    base = env.unwrapped
    kind = type(base)
    if not isinstance(base, MiniGridEnv) or kind.gen_obs is not MiniGridEnv.gen_obs or (
            kind.gen_obs_grid is not MiniGridEnv.gen_obs_grid):
        return False
    base.gen_obs = _FastGenObs(base)
    return True


def make_env(env_id: str, render_mode: str | None = None, max_steps: int | None = None,
             fast: bool = True) -> gym.Env:
    """``gym.make(env_id)`` with MiniGrid's ``ImgObsWrapper`` (observation: the view, uint8).

    ``max_steps`` overrides the environment's time limit (MiniGrid's own, e.g. 250 for
    DoorKey-5x5); ``None`` keeps it. ``fast``: the view through :func:`fast_view` (the same
    observations).
    """
    import minigrid  # noqa: F401  (registers the environments)
    from minigrid.wrappers import ImgObsWrapper

    kwargs = {} if max_steps is None else {"max_steps": max_steps}
    try:
        env = gym.make(env_id, render_mode=render_mode, **kwargs)
    except gym.error.Error as error:
        raise ValueError(f"cannot make environment {env_id!r}: {error}") from None
    if "image" not in getattr(env.observation_space, "spaces", {}):
        env.close()
        raise ValueError(f"{env_id!r} is not a MiniGrid environment (no 'image' observation)")
    if fast:
        use_fast_view(env)
    return ImgObsWrapper(env)


def make_vector_env(env_id: str, num_envs: int, max_steps: int | None = None,
                    fast: bool = True) -> gym.vector.SyncVectorEnv:
    """``num_envs`` copies in one process, reset in the step that ends an episode.

    With ``AutoresetMode.SAME_STEP`` the observation returned by the step that ends an episode
    is already the next episode's first one; the last one is ``info["final_obs"][i]`` (where
    ``info["_final_obs"][i]``), which the trainer needs to bootstrap a truncated episode.
    ``fast``: as in :func:`make_env`.
    """
    return gym.vector.SyncVectorEnv(
        [lambda: make_env(env_id, max_steps=max_steps, fast=fast) for _ in range(num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
