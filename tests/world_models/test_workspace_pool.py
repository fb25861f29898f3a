"""The fast paths' workspace pool keeps the shapes an MPC step reuses."""

import torch

from world_models.config import default_model_config
from world_models.model import build_model
from world_models.rnn import _POOL_KEYS, WorkspacePool


def test_pool_evicts_the_least_recently_returned_shape():
    pool = WorkspacePool()
    for key in range(_POOL_KEYS):
        pool.give(key, f"ws{key}")
    pool.give(0, "ws0b")  # 0 becomes the most recently returned shape
    pool.give("new", "ws-new")  # evicts 1, the least recently returned
    assert pool.take(1) is None
    assert pool.take(0) == "ws0b" and pool.take(0) == "ws0"
    assert pool.take("new") == "ws-new"
    assert all(pool.take(key) == f"ws{key}" for key in range(2, _POOL_KEYS))


def _made_workspaces(model, steps: int) -> int:
    """Workspaces made by ``steps`` MPC-like steps: a growing observe, three rollout sizes."""
    pool = model.core._pool
    made = []
    take_for = pool.take_for

    def counting_take_for(spec, params, obs, act, make):
        def counted(*args):
            made.append(args[2])  # the batch
            return make(*args)

        return take_for(spec, params, obs, act, counted)

    pool.take_for = counting_take_for
    try:
        o_t = torch.zeros(4)
        for t in range(1, steps + 1):
            state = model.observe(torch.randn(t + 1, 4), torch.rand(t, 2))
            for n in (259, 207, 168):
                model.rollout(o_t, torch.rand(n, 10, 2), state)
    finally:
        pool.take_for = take_for
    return made


def test_mpc_steps_reuse_the_rollout_workspaces():
    torch.manual_seed(0)
    model = build_model(default_model_config("rrc", "gatelord")).eval()
    made = _made_workspaces(model, 4)
    # every observe has a new length; the rollouts' workspaces are made in the first step only
    assert sorted(b for b in made if b != 1) == [168, 207, 259]
    assert made.count(1) == 4
