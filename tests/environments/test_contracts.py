import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import environments

IDS = list(environments.ENV_IDS.values())


@pytest.mark.parametrize("env_id", IDS)
def test_check_env_without_warnings(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    env.close()
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_and_actions_give_identical_trajectories(env_id):
    # with BilliardBall-v0's (0,)-shaped action space the uniform actions are empty arrays
    def run():
        env = gym.make(env_id)
        obs, info = env.reset(seed=11)
        rng = np.random.default_rng(0)
        out = [obs]
        for _ in range(60):
            obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, env.action_space.shape))
            out.append(obs)
            assert np.isfinite(obs).all() and env.observation_space.contains(obs)
            if trunc:
                break
        return np.stack(out), info

    (a, ia), (b, ib) = run(), run()
    np.testing.assert_array_equal(a, b)
    assert ia.keys() == ib.keys()
    for key in ia:
        np.testing.assert_array_equal(ia[key], ib[key], err_msg=key)


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("bad", [np.zeros(5), np.zeros((1, 2)), [np.nan, 0, 0], [np.inf, 0, 0]])
def test_bad_actions_raise_value_error_naming_shape_and_bounds(env_id, bad):
    env = gym.make(env_id)
    env.reset(seed=0)
    dim = env.action_space.shape[0]
    bad = np.asarray(bad, dtype=np.float64)
    if bad.ndim == 1 and bad.shape[0] == 3 and dim == 2:
        bad = bad[:2]
    # BilliardBall-v0 has no actions (shape (0,)): every non-empty action is the wrong shape
    match = "no actions" if dim == 0 else r"\[-1, 1\]"
    with pytest.raises(ValueError, match=match):
        env.step(bad)


@pytest.mark.parametrize("env_id", IDS)
def test_step_before_reset_says_what_to_call(env_id):
    env = gym.make(env_id).unwrapped
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(env.action_space.shape, np.float32))


@pytest.mark.parametrize(
    "env_id,colors",
    [
        ("RobotRemoteControl-v0", ["PINK", "GREY", "YELLOW", "LIGHT_GREEN"]),
        ("Shepherd-v0", ["PINK", "CYAN", "PURPLE", "YELLOW", "ORANGE", "BROWN"]),
    ],
)
def test_render_shows_every_object(env_id, colors):
    from environments import _render

    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=2)
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    flat = img.reshape(-1, 3)
    for name in colors:
        color = np.array(getattr(_render, name), np.uint8)
        assert (flat == color).all(axis=1).any(), f"{name} not drawn"
