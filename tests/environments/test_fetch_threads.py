"""The Fetch oracle's threaded rollout: bit-identical to the serial one, its pool shut down."""

import gc
import json
import threading

import gymnasium as gym
import numpy as np
import pytest
import torch

import environments  # noqa: F401
from environments import fetch
from environments.fetch import FetchOracle, FetchSimulator
from environments.oracle import make_oracle
from planner import make_optimizer
from tasks import get_task


@pytest.fixture(scope="module")
def env():
    e = gym.make("FetchPickAndPlacePO-v0")
    yield e
    e.close()


def _sim_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("fetch-sim")]


def _started(before: int, workers: int) -> bool:
    """Pool threads are running: between 1 and ``workers - 1`` (the executor starts them as
    work arrives, and reuses one that is already idle)."""
    return 1 <= len(_sim_threads()) - before <= workers - 1


def _mid_episode_state(env, seed):
    """A state with the fingers closing near the cube (contacts, a warm start to copy)."""
    env.reset(seed=seed)
    for _ in range(4):
        env.step(np.array([0.4, -0.2, -0.6, -1.0], dtype=np.float32))
    return env.unwrapped.get_state()


@pytest.mark.parametrize("workers", [2, 3])
@pytest.mark.parametrize("n", [1, 2, 5, 7])  # smaller than / equal to / not divisible by workers
def test_threaded_rollout_is_bit_identical_to_serial(env, workers, n):
    state = _mid_episode_state(env, seed=n)
    actions = np.random.default_rng(n).uniform(-1.3, 1.3, (n, 6, 4)).astype(np.float32)
    serial = FetchSimulator(env.unwrapped.mj_model, workers=1)
    with FetchSimulator(env.unwrapped.mj_model, workers=workers) as threaded:
        obs, states = threaded.rollout(state, actions, return_states=True)
        obs_again = threaded.rollout(state, actions)  # the workers' data are reused
    ref_obs, ref_states = serial.rollout(state, actions, return_states=True)
    assert np.array_equal(obs, ref_obs) and np.array_equal(obs_again, ref_obs)
    assert np.array_equal(states, ref_states)
    # and each candidate is its own (the order is kept): a candidate alone gives its row
    last = serial.rollout(state, actions[-1:])
    assert np.array_equal(obs[-1:], last)


def test_threaded_rollout_of_distinct_candidates_keeps_their_order(env):
    state = _mid_episode_state(env, seed=3)
    rng = np.random.default_rng(3)
    actions = rng.uniform(-1, 1, (9, 5, 4))
    with FetchSimulator(env.unwrapped.mj_model, workers=4) as sim:
        obs = sim.rollout(state, actions)
        flipped = sim.rollout(state, actions[::-1])
    assert np.array_equal(flipped[::-1], obs)
    assert len({row.tobytes() for row in obs}) == 9  # the candidates really differ


def test_threaded_planning_is_bit_identical_over_two_mpc_steps(env):
    """A 2-step iCEM MPC run on the oracle: same actions, costs and plans for 1 and 3 workers."""
    task = get_task("fetch")

    def run(workers):
        obs, info = env.reset(seed=4)
        bound = task.for_episode(info)
        oracle = make_oracle(env, workers=workers)
        opt = make_optimizer(
            "icem", horizon=6, action_low=torch.full((4,), -1.0), action_high=torch.ones(4),
            generator=torch.Generator().manual_seed(0), num_samples=11, num_iterations=2,
            num_elites=3,
        )  # fmt: skip
        out = []
        for _ in range(2):
            state = oracle.observe(None, None)
            result = opt.plan(lambda s, st=state: bound.cost(oracle.rollout(None, s, st).obs))
            obs, *_ = env.step(result.action.numpy())
            out.append((result.action, result.best_cost, result.best_seq, obs))
        oracle.close()
        return out

    serial, threaded = run(1), run(3)
    for (a, c, seq, obs), (a2, c2, seq2, obs2) in zip(serial, threaded, strict=True):
        assert torch.equal(a, a2) and torch.equal(torch.as_tensor(c), torch.as_tensor(c2))
        assert torch.equal(seq, seq2) and np.array_equal(obs, obs2)


def test_pool_starts_on_demand_and_is_shut_down(env):
    state = _mid_episode_state(env, seed=1)
    before = len(_sim_threads())
    sim = FetchSimulator(env.unwrapped.mj_model, workers=3)
    sim.rollout(state, np.zeros((1, 2, 4)))  # one candidate: no threads
    assert len(_sim_threads()) == before
    sim.rollout(state, np.zeros((5, 2, 4)))
    assert _started(before, 3)  # at most 2: the caller takes the first block
    sim.close()
    assert len(_sim_threads()) == before
    sim.close()  # idempotent
    sim.rollout(state, np.zeros((3, 2, 4)))  # usable after close: a fresh pool
    assert _started(before, 3)
    del sim
    gc.collect()
    assert len(_sim_threads()) == before  # garbage collection stops the threads
    oracle = FetchOracle(env, workers=2)
    oracle.rollout(None, torch.zeros(4, 2, 4), state)
    assert _started(before, 2)
    oracle.close()
    assert len(_sim_threads()) == before


def test_workers_default_and_validation(env):
    model = env.unwrapped.mj_model
    assert FetchSimulator(model).workers == fetch.default_workers()
    assert 1 <= fetch.default_workers() <= fetch.MAX_DEFAULT_WORKERS
    assert env.unwrapped.oracle(workers=3).sim.workers == 3
    assert make_oracle(env, workers=2).sim.workers == 2
    for bad in (0, -1, 1.5, "2", True):
        with pytest.raises(ValueError, match="positive integer"):
            FetchSimulator(model, workers=bad)
    with pytest.raises(ValueError, match="MuJoCo"):
        make_oracle(gym.make("Shepherd-v0"), workers=2)


def test_plan_cli_sim_workers_gives_the_serial_results(tmp_path):
    """``gatelord plan --task fetch --model oracle --sim-workers 3`` = the serial plan job."""
    from cli import build_parser, main
    from jobs.planning import plan_task

    budget = ["--population", "5", "--horizon", "3", "--iterations", "1", "--elites", "2"]
    out = tmp_path / "plan.json"
    code = main(["-q", "plan", "--task", "fetch", "--model", "oracle", "--episodes", "1",
                 "--seed", "2", *budget, "--sim-workers", "3", "--json", str(out)])  # fmt: skip
    assert code == 0
    threaded = json.loads(out.read_text())
    serial = plan_task("fetch", "oracle", episodes=1, seed=2, population=5, horizon=3,
                       iterations=1, elites=2, sim_workers=1)  # fmt: skip
    for record in (*threaded["episodes"], *serial["episodes"]):
        record.pop("ms_per_step")
    assert threaded["episodes"] == json.loads(json.dumps(serial["episodes"]))
    with pytest.raises(ValueError, match="oracle"):
        plan_task("fetch", "random", episodes=1, sim_workers=2)
    args = build_parser().parse_args(["plan", "--task", "fetch", "--model", "oracle"])
    assert args.sim_workers is None  # the simulator's default
    with pytest.raises(SystemExit):
        main(["plan", "--task", "fetch", "--model", "oracle", "--sim-workers", "0"])


def test_plan_job_passes_sim_workers_to_the_oracle():
    from jobs.planning import PlanJob, plan

    seen = []
    job = PlanJob(task="fetch", model="oracle", episodes=1, seed=3, population=4, horizon=2,
                  iterations=1, elites=2, sim_workers=3)  # fmt: skip
    plan(job, on_episode=lambda record: seen.append({t.name for t in _sim_threads()}))
    assert len(seen[0]) == 2  # the oracle's pool: 3 workers, the caller one of them


def test_a_forked_child_starts_its_own_pool(env):
    """The parent's pool threads do not exist after ``fork``: the child's rollout must not wait
    for them."""
    import os
    import time

    state = _mid_episode_state(env, seed=5)
    actions = np.random.default_rng(5).uniform(-1, 1, (4, 3, 4))
    sim = FetchSimulator(env.unwrapped.mj_model, workers=2)
    expected = sim.rollout(state, actions)  # the parent's pool is running now
    pid = os.fork()
    if pid == 0:  # the child: exit code 0 if its threaded rollout is the parent's
        ok = np.array_equal(sim.rollout(state, actions), expected)
        os._exit(0 if ok else 1)
    deadline = time.monotonic() + 60
    while (done := os.waitpid(pid, os.WNOHANG))[0] == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    if done[0] == 0:
        os.kill(pid, 9)
        os.waitpid(pid, 0)
        pytest.fail("the forked child's rollout hung")
    assert os.waitstatus_to_exitcode(done[1]) == 0
    sim.close()
