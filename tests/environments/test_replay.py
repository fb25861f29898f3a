"""datasets.replay: ground-truth sequences from a planning start, in the data's world."""

import numpy as np
import pytest
import torch

from environments import robot_remote_control as rrc
from environments import shepherd as shp
from environments.datasets import EVENTS, replay
from tasks.base import get_task

INFO_KEYS = {"rrc": {"controlled": "controlled"},
             "shepherd": {"gate_open": "gate_open", "cage_carried": "cage_carried",
                          "caught": "caught", "visible": "sheep_visible"}}  # fmt: skip


@pytest.mark.parametrize("task_name", ["rrc", "shepherd"])
def test_replay_equals_the_data_env_stepped_from_a_planning_start(task_name):
    task = get_task(task_name)
    planning_env = task.make_env(planning=True)
    planning_env.reset(seed=3)
    start = planning_env.unwrapped.get_state()
    actions = torch.rand(4, 30, task.act_dim, generator=torch.Generator().manual_seed(1)) * 2 - 1
    actions[1, :, :2] = torch.tensor([-1.0, 0.4])  # one sequence that travels far
    out = replay(task_name, start, actions)
    assert out["obs"].shape == (4, 31, task.obs_dim) and torch.equal(out["actions"], actions)
    assert set(out) == {"obs", "actions", *EVENTS[task_name]}
    env = task.make_env(planning=False)  # the data's thresholds
    for c in range(4):
        env.reset(seed=0)
        env.unwrapped.set_state(start)
        obs = [env.unwrapped._obs()]
        flags = {name: [] for name in EVENTS[task_name]}
        for t in range(30):
            o, _, _, _, info = env.step(actions[c, t].numpy())
            obs.append(o)
            for name, key in INFO_KEYS[task_name].items():
                flags[name].append(info[key])
        np.testing.assert_allclose(out["obs"][c].numpy(), np.stack(obs), atol=1e-6)
        for name in EVENTS[task_name]:
            assert out[name][c, 1:].tolist() == flags[name], name


def test_replay_catches_with_the_data_radius_not_the_planning_one():
    # a released sheep falling past a dropped cage 0.12 to its side: caught within the planning
    # radius 0.15, not within the data's 0.1
    one = lambda *v: torch.tensor([v], dtype=torch.float32)  # noqa: E731
    start = shp.ShepherdState(
        agent=one(0.0, -0.5), cage=one(2.12, -0.325), sheep=one(2.0, -0.3), speed=one(0.025)[0],
        wall=one(0.5)[0], gate_open=torch.tensor([True]), carried=torch.tensor([False]),
        caught=torch.tensor([False]),
    )  # fmt: skip
    actions = torch.tensor([[[0.0, 0.0, -1.0]]])
    assert not replay("shepherd", start, actions)["caught"][0, 1]
    planning = shp.ShepherdSimulator(cage_radius=shp.CAGE_RADIUS * shp.PLANNING_SCALE)
    assert planning.step(start, actions[:, 0]).caught[0]
    near = start._replace(cage=one(2.08, -0.325))
    assert replay("shepherd", near, actions)["caught"][0, 1]


def test_replay_rejects_bad_input_naming_it():
    start = rrc.RRCState(torch.zeros(1, 2), torch.zeros(1, 2), torch.tensor([False]))
    with pytest.raises(ValueError, match="'fetch'"):
        replay("fetch", start, torch.zeros(1, 5, 2))
    with pytest.raises(ValueError, match=r"\[C, T, 2\].*\(1, 5, 3\)"):
        replay("rrc", start, torch.zeros(1, 5, 3))
