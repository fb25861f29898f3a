"""MiniGrid environments for the agent: the 7x7x3 egocentric view only, batched synchronously.

``minigrid`` is imported on first use (it registers the ``MiniGrid-*`` ids with gymnasium).
"""

from __future__ import annotations

import gymnasium as gym


def make_env(env_id: str, render_mode: str | None = None, max_steps: int | None = None) -> gym.Env:
    """``gym.make(env_id)`` with MiniGrid's ``ImgObsWrapper`` (observation: the view, uint8).

    ``max_steps`` overrides the environment's time limit (MiniGrid's own, e.g. 250 for
    DoorKey-5x5); ``None`` keeps it.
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
    return ImgObsWrapper(env)


def make_vector_env(env_id: str, num_envs: int,
                    max_steps: int | None = None) -> gym.vector.SyncVectorEnv:
    """``num_envs`` copies in one process, reset in the step that ends an episode.

    With ``AutoresetMode.SAME_STEP`` the observation returned by the step that ends an episode
    is already the next episode's first one; the last one is ``info["final_obs"][i]`` (where
    ``info["_final_obs"][i]``), which the trainer needs to bootstrap a truncated episode.
    """
    return gym.vector.SyncVectorEnv(
        [lambda: make_env(env_id, max_steps=max_steps) for _ in range(num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
