"""Fetch ground-truth speed: ``env.step`` vs the oracle's stripped step, and its rollout threads.

The oracle (``environments.fetch.FetchSimulator``) restores a copy of the MuJoCo data with
``mujoco.mj_copyData``, sets ctrl and mocap as gymnasium-robotics' ``_set_action`` does and
runs ``mj_step`` x 20; it skips the env's observation dict, info and reward. Both are timed on
the same random actions with one worker (CPU time, so a busy neighbour on the shared cores does
not count); also printed: one iCEM planning step at the task's budget (40 x 3 iterations,
horizon 30) on the serial oracle, and whether ``mj_step`` releases the GIL (the main thread
runs on during a long ``mj_step`` call in another thread).

Threads: the same iCEM MPC steps (one episode, seed 1) planned by two identically seeded
optimizers, on a serial oracle and on one with ``--workers`` rollout threads, in this one process
and in wall-clock time (CPU time adds the threads up and hides the gain); the order of the two
alternates from step to step. Printed: the median ms of each, their ratio (serial / threaded),
each one's CPU / wall time (the cores the OS granted it), their total CPU times' ratio (the
threads' overhead: 1 = none), the load average before and after, and that both planned the same
actions bit for bit.

Usage: python benchmarks/bench_fetch_sim.py [--steps 2000] [--plan-steps 3] [--workers 2]
    [--ratio-steps 3]
"""

import argparse
import os
import threading
import time

import gymnasium as gym
import mujoco
import numpy as np
import torch

import environments  # noqa: F401
from environments.fetch import FetchSimulator, default_workers
from planner import make_optimizer
from tasks import get_task


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--plan-steps", type=int, default=3)
    p.add_argument("--workers", type=int, default=max(2, default_workers()))
    p.add_argument("--ratio-steps", type=int, default=3)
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
    sim = FetchSimulator(env.unwrapped.mj_model, workers=1)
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
    oracle, opt = env.unwrapped.oracle(workers=1), icem(task)
    times = []
    for _ in range(args.plan_steps):
        start = clock()
        result = plan_step(oracle, opt, bound)
        times.append(clock() - start)
        env.step(result.action.numpy())
    print(f"iCEM step (40 x 3, H 30) on the oracle: {1e3 * np.median(times):.0f} ms")
    gil_check(sim, state)
    threads(env, task, args.workers, args.ratio_steps)


def icem(task):
    """iCEM at the task's budget, seeded with 0."""
    return make_optimizer(
        "icem", horizon=task.horizon, action_low=torch.full((4,), -1.0),
        action_high=torch.ones(4), generator=torch.Generator().manual_seed(0),
        **task.planner_defaults,
    )  # fmt: skip


def plan_step(oracle, opt, bound):
    """One MPC planning step from the env's present (iCEM's ``PlanResult``)."""
    state = oracle.observe(None, None)
    return opt.plan(lambda s, st=state: bound.cost(oracle.rollout(None, s, st).obs))


def gil_check(sim: FetchSimulator, state, substeps: int = 2000) -> None:
    """Whether ``mj_step`` releases the GIL: this thread's longest pause during one long call."""
    data = sim.snapshot(state)
    done = threading.Event()
    took = []

    def call():
        start = time.perf_counter()
        mujoco.mj_step(sim.model, data, nstep=substeps)
        took.append(time.perf_counter() - start)
        done.set()

    worker = threading.Thread(target=call)
    last, pause, loops = time.perf_counter(), 0.0, 0
    worker.start()
    while not done.is_set():
        now = time.perf_counter()
        pause, last, loops = max(pause, now - last), now, loops + 1
    worker.join()
    print(
        f"GIL: one mj_step(nstep={substeps}) call of {1e3 * took[0]:.0f} ms in a thread; "
        f"meanwhile this thread looped {loops} times, longest pause {1e3 * pause:.0f} ms"
    )


def threads(env, task, workers: int, steps: int) -> None:
    """Serial vs threaded oracle on the same MPC steps, wall clock (see the module docstring)."""
    load = os.getloadavg()
    obs, info = env.reset(seed=1)
    bound = task.for_episode(info)
    serial = (env.unwrapped.oracle(workers=1), icem(task))
    threaded = (env.unwrapped.oracle(workers=workers), icem(task))
    wall = {id(serial): [], id(threaded): []}
    cpu = {id(serial): [], id(threaded): []}
    same = True
    for t in range(steps):
        results = {}
        for pair in (serial, threaded) if t % 2 == 0 else (threaded, serial):
            start, start_cpu = time.perf_counter(), time.process_time()
            results[id(pair)] = plan_step(*pair, bound)
            wall[id(pair)].append(time.perf_counter() - start)
            cpu[id(pair)].append(time.process_time() - start_cpu)
        a, b = results[id(serial)], results[id(threaded)]
        same &= torch.equal(a.action, b.action) and torch.equal(a.best_seq, b.best_seq)
        env.step(a.action.numpy())
    threaded[0].close()
    ms_serial, ms_threaded = (1e3 * np.median(wall[id(p)]) for p in (serial, threaded))
    share = [np.median(np.divide(cpu[id(p)], wall[id(p)])) for p in (serial, threaded)]
    work = np.sum(cpu[id(serial)]) / np.sum(cpu[id(threaded)])
    print(
        f"iCEM step wall clock, {steps} MPC steps: serial {ms_serial:.0f} ms, {workers} workers "
        f"{ms_threaded:.0f} ms, serial / threaded = {ms_serial / ms_threaded:.2f}x"
    )
    print(
        f"  CPU / wall: serial {share[0]:.2f}, threaded {share[1]:.2f} (the cores the OS granted); "
        f"CPU time serial / threaded {work:.2f}"
    )
    print(
        f"  identical plans: {same}; load average before {load[0]:.2f}, after "
        f"{os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs)"
    )


if __name__ == "__main__":
    main()
