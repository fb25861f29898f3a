import gymnasium as gym
import numpy as np
import pytest
import torch

import environments  # noqa: F401  (registers the ids)
from environments.robot_remote_control import RobotRemoteControlEnv, RRCState


def make(agent, robot, controlled=False, **kw):
    env = RobotRemoteControlEnv(**kw)
    env.reset(seed=0)
    env.set_state(
        RRCState(
            torch.tensor([agent], dtype=torch.float32),
            torch.tensor([robot], dtype=torch.float32),
            torch.tensor([controlled]),
        )
    )
    return env


def test_robot_does_not_move_before_control():
    env = make((-0.5, -0.5), (2.0, 0.0))
    for _ in range(5):
        obs, *_, info = env.step(np.array([0.5, 0.2], np.float32))
    assert not info["controlled"]
    np.testing.assert_allclose(obs[2:], [0.0, 0.0])
    np.testing.assert_allclose(obs[:2], [-0.5 + 0.25, -0.5 + 0.1], atol=1e-6)


def test_control_starts_below_0_1_and_stays():
    env = make((0.5, 0.3), (2.0, 0.0))
    obs, *_, info = env.step(np.array([0.0, 0.25], np.float32))  # agent at (0.5, 0.325): d = 0.175
    assert not info["controlled"]
    np.testing.assert_allclose(obs[2:], [0.0, 0.0])
    obs, *_, info = env.step(np.array([0.0, 1.0], np.float32))  # (0.5, 0.425): d = 0.075 < 0.1
    assert info["controlled"]
    np.testing.assert_allclose(obs[2:], [0.0, 0.1], atol=1e-6)  # robot moved on the onset step
    for k in range(1, 4):  # walk away: control stays, robot copies the commanded move
        obs, *_, info = env.step(np.array([-1.0, 0.0], np.float32))
        assert info["controlled"]
        np.testing.assert_allclose(obs[2:], [-0.1 * k, 0.1], atol=1e-6)


def test_control_threshold_is_strict_and_scaled_for_planning():
    env = make((0.5, 0.38), (2.0, 0.0))
    _, *_, info = env.step(np.zeros(2, np.float32))  # d = 0.12
    assert not info["controlled"]
    env = make((0.5, 0.38), (2.0, 0.0), planning=True)  # radius 0.15
    _, *_, info = env.step(np.zeros(2, np.float32))
    assert info["controlled"]


def test_robot_moves_when_agent_is_stopped_by_a_wall_and_is_clipped_to_its_room():
    env = make((-0.95, 0.0), (1.2, 0.0), controlled=True)
    obs, *_ = env.step(np.array([-1.0, 0.0], np.float32))
    np.testing.assert_allclose(obs[:2], [-0.95, 0.0], atol=1e-6)  # agent at the wall
    np.testing.assert_allclose(obs[2:], [1.1 - 2.0, 0.0], atol=1e-6)  # robot still moved
    obs, *_ = env.step(np.array([-1.0, 0.0], np.float32))
    np.testing.assert_allclose(obs[2:], [1.05 - 2.0, 0.0], atol=1e-6)  # clipped at x = 1.05


def test_success_within_goal_radius():
    env = make((0.5, 0.5), (2.5, -0.4), controlled=True, planning=True)
    _, reward, *_, info = env.step(np.zeros(2, np.float32))
    assert info["success"] and info["goal_distance"] == pytest.approx(0.1, abs=1e-6)
    assert reward == pytest.approx(-0.1, abs=1e-6)


def test_reset_is_reproducible_and_starts_in_the_rooms():
    env = gym.make("RobotRemoteControl-v0")
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    np.testing.assert_array_equal(a, b)
    starts = np.stack([env.reset(seed=s)[0] for s in range(200)])
    assert starts.min() >= -0.95 - 1e-6 and starts.max() <= 0.95 + 1e-6
    assert starts.dtype == np.float32


def test_time_limit_is_50():
    env = gym.make("RobotRemoteControl-v0")
    env.reset(seed=0)
    for t in range(50):  # noqa: B007
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated
    assert truncated and t == 49
