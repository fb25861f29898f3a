import numpy as np
import pytest
import torch

from environments.shepherd import MASK, ShepherdEnv, ShepherdState


def make(
    agent=(0.0, -0.5),
    cage=(2.0, -0.5),
    sheep=(2.0, 0.95),
    speed=0.02,
    wall=0.5,
    gate_open=False,
    carried=False,
    caught=False,
    **kw,
):
    env = ShepherdEnv(**kw)
    env.reset(seed=0)
    f = lambda v: torch.tensor([v], dtype=torch.float32)  # noqa: E731
    b = lambda v: torch.tensor([v])  # noqa: E731
    env.set_state(
        ShepherdState(
            f(agent), f(cage), f(sheep), f(speed), f(wall), b(gate_open), b(carried), b(caught)
        )
    )
    return env


STAY = np.array([0.0, 0.0, -1.0], np.float32)


def test_observation_scaling():
    env = make(agent=(-0.95, -0.05), cage=(2.95, -0.95), sheep=(1.5, 0.9), wall=0.4)
    obs, *_ = env.step(STAY)
    np.testing.assert_allclose(obs, [-0.975, -0.05, 0.25, 0.88, 0.975, -0.95, 0.4], atol=1e-6)


def test_sheep_falls_at_its_speed_then_is_occluded_and_reads_as_the_mask():
    env = make(sheep=(2.0, 0.56), speed=0.03, wall=0.5)
    obs, *_, info = env.step(STAY)  # y = 0.53 >= 0.5: visible
    assert info["sheep_visible"]
    np.testing.assert_allclose(obs[2:4], [0.5, 0.53], atol=1e-6)
    obs, *_, info = env.step(STAY)  # y = 0.50: still visible (>= h)
    assert info["sheep_visible"]
    obs, *_, info = env.step(STAY)  # y = 0.47 < h: hidden
    assert not info["sheep_visible"]
    np.testing.assert_array_equal(obs[2:4], np.array(MASK, np.float32))
    for _ in range(30):  # waits at the closed gate, hidden
        obs, *_, info = env.step(STAY)
    assert not info["sheep_visible"]
    assert env.get_state().sheep[0, 1].item() == 0.0


def test_lever_opens_the_gate_within_0_2_only():
    env = make(agent=(-0.6, -0.1))  # d(lever) = 0.269
    *_, info = env.step(STAY)
    assert not info["gate_open"]
    env = make(agent=(-0.7, -0.1))  # d = 0.180 < 0.2
    *_, info = env.step(STAY)
    assert info["gate_open"]
    for _ in range(3):  # stays open after leaving
        *_, info = env.step(np.array([1.0, 0.0, -1.0], np.float32))
    assert info["gate_open"]


def test_lever_radius_is_scaled_for_planning():
    env = make(agent=(-0.6, -0.1), planning=True)  # 0.269 < 0.3
    *_, info = env.step(STAY)
    assert info["gate_open"]


def test_sheep_reappears_one_step_after_the_gate_opens_at_same_x_and_keeps_its_speed():
    env = make(agent=(-0.6, -0.1), sheep=(1.7, 0.0), speed=0.03, wall=0.4)
    left = np.array([-1.0, 0.0, -1.0], np.float32)  # agent -> (-0.7, -0.1): opens the gate
    obs, *_, info = env.step(left)
    assert info["gate_open"] and not info["sheep_visible"]
    np.testing.assert_array_equal(obs[2:4], np.array(MASK, np.float32))
    obs, *_, info = env.step(STAY)
    assert info["sheep_visible"]
    np.testing.assert_allclose(obs[2:4], [(1.7 - 1) / 2, -0.05], atol=1e-6)
    obs, *_ = env.step(STAY)
    np.testing.assert_allclose(obs[3], -0.08, atol=1e-6)
    for _ in range(60):
        obs, *_ = env.step(STAY)
    np.testing.assert_allclose(obs[3], -0.95, atol=1e-6)  # stops at the bottom border


def test_grasp_needs_distance_below_0_1_and_positive_grasp_action():
    grasp = np.array([0.0, 0.0, 1.0], np.float32)
    env = make(agent=(1.0, -0.5), cage=(1.12, -0.5))  # d = 0.12
    *_, info = env.step(grasp)
    assert not info["cage_carried"]
    env = make(agent=(1.0, -0.5), cage=(1.08, -0.5))  # d = 0.08
    *_, info = env.step(STAY)  # a[2] <= 0: no grasp
    assert not info["cage_carried"]
    *_, info = env.step(grasp)
    assert info["cage_carried"]
    obs, *_, info = env.step(np.array([1.0, 0.0, 0.5], np.float32))  # carried: moves with agent
    assert info["cage_carried"]
    np.testing.assert_allclose(obs[4:6], [(1.18 - 1) / 2, -0.5], atol=1e-6)
    # a[2] = 0 drops: the cage still moves on this step (move comes before grasp/drop)
    *_, info = env.step(np.array([1.0, 0.0, 0.0], np.float32))
    assert not info["cage_carried"]
    *_, info = env.step(np.array([1.0, 0.0, 0.0], np.float32))  # then it stays behind
    np.testing.assert_allclose(env.get_state().cage[0].numpy(), [1.28, -0.5], atol=1e-6)


def test_catching_needs_a_dropped_cage_and_an_open_gate():
    # sheep released, falling onto the cage, but the gate flag decides
    on_cage = dict(cage=(2.0, -0.3), sheep=(2.0, -0.25), speed=0.02)
    env = make(gate_open=False, **on_cage)
    *_, info = env.step(STAY)
    assert not info["caught"]
    env = make(gate_open=True, carried=True, agent=(2.0, -0.3), **on_cage)
    *_, info = env.step(np.array([0.0, 0.0, 1.0], np.float32))  # still carried
    assert info["cage_carried"] and not info["caught"]
    obs, reward, *_, info = env.step(STAY)  # dropped now: caught
    assert info["caught"] and reward == 1.0
    y = obs[3]
    for _ in range(5):
        obs, *_ = env.step(STAY)
    assert obs[3] == y  # the caught sheep stops


def test_planning_start_holds_the_cage_at_the_right():
    env = ShepherdEnv(planning=True)
    obs, info = env.reset(seed=4)
    assert info["cage_carried"]
    np.testing.assert_allclose(obs[0], (2.9 - 1) / 2, atol=1e-6)
    np.testing.assert_array_equal(obs[0:2], obs[4:6])


@pytest.mark.parametrize("seed", range(5))
def test_start_distribution(seed):
    env = ShepherdEnv()
    obs, info = env.reset(seed=seed)
    assert 0.25 <= obs[2] < 0.75 and obs[3] == pytest.approx(0.95)
    assert 0.35 <= obs[6] < 0.65
    s = env.get_state()
    assert 0.015 <= s.speed.item() < 0.035
    assert ShepherdEnv(constant_speed=True).reset(seed=seed) and True
    env = ShepherdEnv(constant_speed=True)
    env.reset(seed=seed)
    assert env.get_state().speed.item() == pytest.approx(0.025)


def test_waiting_sheep_is_caught_only_after_it_reappears_below_the_gate():
    # cage right below the gate, sheep waiting hidden at the gate, agent opens the gate
    env = make(agent=(-0.6, -0.1), cage=(2.0, -0.1), sheep=(2.0, 0.0), speed=0.02, wall=0.5)
    obs, *_, info = env.step(np.array([-1.0, 0.0, -1.0], np.float32))  # gate opens
    assert info["gate_open"] and not info["caught"] and not info["sheep_visible"]
    obs, *_, info = env.step(STAY)  # reappears at y = -0.05, 0.05 from the cage: caught
    assert info["caught"] and info["sheep_visible"]
    np.testing.assert_allclose(obs[3], -0.05, atol=1e-6)
