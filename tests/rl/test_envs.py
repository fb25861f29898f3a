"""rl.envs: the fast view equals MiniGrid's own in every environment of the paper's experiments."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
from minigrid.minigrid_env import MiniGridEnv

from rl.envs import fast_view, make_env, make_vector_env

B7 = ("MiniGrid-DoorKey-8x8-v0", "MiniGrid-DoorKey-16x16-v0", "MiniGrid-RedBlueDoors-8x8-v0",
      "MiniGrid-SimpleCrossingS9N3-v0", "MiniGrid-LavaCrossingS9N2-v0",
      "MiniGrid-KeyCorridorS3R2-v0", "MiniGrid-KeyCorridorS3R3-v0",
      "MiniGrid-MemoryS13Random-v0", "MiniGrid-MemoryS17Random-v0")
# left, right, forward, pickup, drop, toggle, done: forward, pickup and toggle often enough to
# carry keys and open doors
ACTION_P = (0.15, 0.15, 0.4, 0.1, 0.05, 0.15, 0.0)


def _walk(env: gym.Env, steps: int, seed: int) -> dict[str, int]:
    """Random steps comparing the two views at every one; returns what the views covered."""
    base = env.unwrapped
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    seen = {"steps": 0, "carrying": 0, "open door in view": 0, "hidden cells": 0}
    directions = set()
    for _ in range(steps):
        expected = MiniGridEnv.gen_obs(base)["image"]
        view = fast_view(base)
        assert view.dtype == np.uint8 and view.shape == expected.shape
        np.testing.assert_array_equal(view, expected)
        seen["steps"] += 1
        seen["carrying"] += base.carrying is not None
        door_open = (view[..., 0] == 4) & (view[..., 2] == 0)  # type door, state open
        seen["open door in view"] += bool(door_open.any())
        seen["hidden cells"] += bool((view[..., 0] == 0).any())
        directions.add(base.agent_dir)
        _, _, term, trunc, _ = env.step(int(rng.choice(7, p=ACTION_P)))
        if term or trunc:
            env.reset()
    seen["directions"] = len(directions)
    return seen


@pytest.mark.parametrize("env_id", B7)
def test_the_fast_view_equals_minigrids(env_id):
    env = make_env(env_id, fast=False)
    seen = _walk(env, 600, seed=0)
    env.close()
    assert seen["directions"] == 4 and seen["hidden cells"] > 0


def test_the_fast_view_covers_carried_objects_open_doors_and_other_view_sizes():
    totals: dict[str, int] = {}
    for size in (3, 5, 9):
        env = gym.make("MiniGrid-DoorKey-8x8-v0", agent_view_size=size)
        seen = _walk(env, 1500, seed=size)
        env.close()
        for key, value in seen.items():
            totals[key] = totals.get(key, 0) + value
    env = gym.make("MiniGrid-Empty-8x8-v0")  # sees through walls
    assert env.unwrapped.see_through_walls
    _walk(env, 300, seed=1)
    env.close()
    assert totals["carrying"] > 100 and totals["open door in view"] > 10


def test_make_env_uses_the_fast_view_and_keeps_the_observations():
    fast, stock = make_env("MiniGrid-DoorKey-5x5-v0"), make_env("MiniGrid-DoorKey-5x5-v0",
                                                                fast=False)
    assert "gen_obs" in vars(fast.unwrapped) and "gen_obs" not in vars(stock.unwrapped)
    rng = np.random.default_rng(0)
    a, _ = fast.reset(seed=3)
    b, _ = stock.reset(seed=3)
    for _ in range(300):
        np.testing.assert_array_equal(a, b)
        action = int(rng.choice(7, p=ACTION_P))
        a, ra, ta, ua, _ = fast.step(action)
        b, rb, tb, ub, _ = stock.step(action)
        assert (ra, ta, ua) == (rb, tb, ub)
        if ta or ua:
            (a, _), (b, _) = fast.reset(), stock.reset()
    copied = pickle.loads(pickle.dumps(fast))  # the patched environment still pickles
    assert copied.unwrapped.gen_obs.env is copied.unwrapped
    np.testing.assert_array_equal(copied.step(2)[0], fast.step(2)[0])
    vec = make_vector_env("MiniGrid-DoorKey-5x5-v0", 2)
    assert all("gen_obs" in vars(env.unwrapped) for env in vec.envs)
    vec.close()


def test_an_environment_with_its_own_view_keeps_it():
    class OwnView(type(gym.make("MiniGrid-Empty-5x5-v0").unwrapped)):
        def gen_obs(self):
            return super().gen_obs()

    from rl.envs import use_fast_view

    env = OwnView()
    assert not use_fast_view(env) and "gen_obs" not in vars(env)
