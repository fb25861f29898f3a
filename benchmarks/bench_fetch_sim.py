"""Fetch ground-truth speed: ``env.step`` vs the oracle's stripped step, 1 thread, one process.

The oracle (``environments.fetch.FetchSimulator``) restores a copy of the MuJoCo data with
``mujoco.mj_copyData``, sets ctrl and mocap as gymnasium-robotics' ``_set_action`` does and
runs ``mj_step`` x 20; it skips the env's observation dict, info and reward. Both are timed on
the same random actions (CPU time, so a busy neighbour on the shared cores does not count);
also printed: one iCEM planning step at the task's budget (40 x 3 iterations, horizon 30).

Usage: python benchmarks/bench_fetch_sim.py [--steps 2000] [--plan-steps 3]
"""

import argparse
import time

import gymnasium as gym
import numpy as np
import torch

import environments  # noqa: F401
from environments.fetch import FetchSimulator
from planner import make_optimizer
from tasks import get_task


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--plan-steps", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(1)
    clock = time.process_time
    env = gym.make("FetchPickAndPlacePO-v0")
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (args.steps, 4))
    start = clock()
    for i, a in enumerate(actions):
        if i % 50 == 0:
            env.reset(seed=i)
        env.step(a)
    env_rate = args.steps / (clock() - start)
    sim = FetchSimulator(env.unwrapped.mj_model)
    state = sim.snapshot(env.unwrapped.mj_data)
    seqs = actions.reshape(-1, 50, 4)
    start = clock()
    sim.rollout(state, seqs)
    sim_rate = seqs.shape[0] * seqs.shape[1] / (clock() - start)
    print(f"env.step        {env_rate:8.0f} steps/s")
    print(
        f"oracle step     {sim_rate:8.0f} steps/s   (oracle / env.step = {sim_rate / env_rate:.2f})"
    )

    task = get_task("fetch")
    obs, info = env.reset(seed=1)
    bound = task.for_episode(info)
    oracle = env.unwrapped.oracle()
    opt = make_optimizer(
        "icem", horizon=task.horizon, action_low=torch.full((4,), -1.0),
        action_high=torch.ones(4), generator=torch.Generator().manual_seed(0),
        **task.planner_defaults,
    )  # fmt: skip
    times = []
    for _ in range(args.plan_steps):
        start = clock()
        state = oracle.observe(None, None)
        result = opt.plan(lambda s, st=state: bound.cost(oracle.rollout(None, s, st).obs))
        times.append(clock() - start)
        env.step(result.action.numpy())
    print(f"iCEM step (40 x 3, H 30) on the oracle: {1e3 * np.median(times):.0f} ms")


if __name__ == "__main__":
    main()
