"""Planning speed: ms per MPC step (iCEM, N = 256, 3 iterations) per model type, 1 thread.

RRC uses H = 50, Shepherd H = 100. Learned models are untrained (speed does not depend on the
weights) with the task's default sizes; each is timed with its fast rollout (impl "fused") and,
for the ratio, with the plain per-step Python rollout of the same model (impl "reference"; the
Clockwork RNN has only that one). ``--rounds`` alternates the two paths that many times (each
round replans ``--steps`` MPC steps after a warm-up step), and the median over all rounds is
printed; ``--cpu-time`` times process CPU time instead of wall time (a busy neighbour on the
shared cores then does not count).

Usage: python benchmarks/bench_planning.py [--steps 10] [--rounds 1] [--cpu-time]
    [--tasks rrc shepherd]
"""

import argparse
import dataclasses
import time

import torch

from environments.oracle import OracleModel
from planner import make_optimizer
from tasks import get_task
from world_models.config import default_model_config
from world_models.model import MODEL_TYPES, build_model


def ms_per_step(task, model, env, steps: int, seed: int = 0, clock=time.perf_counter) -> list:
    low = torch.as_tensor(env.action_space.low)
    high = torch.as_tensor(env.action_space.high)
    opt = make_optimizer(
        "icem",
        horizon=task.horizon,
        action_low=low,
        action_high=high,
        generator=torch.Generator().manual_seed(seed),
    )
    obs, _ = env.reset(seed=seed)
    obs_hist, act_hist = [torch.as_tensor(obs)], []
    times = []
    for t in range(steps + 1):
        start = clock()
        with torch.no_grad():
            state = model.observe(
                torch.stack(obs_hist),
                torch.stack(act_hist) if act_hist else torch.zeros(0, task.act_dim),
            )
            o_t = obs_hist[-1]
            result = opt.plan(
                lambda seqs, o_t=o_t, state=state: task.cost(model.rollout(o_t, seqs, state).obs)
            )
        if t > 0:  # the first step includes one-off warm-up
            times.append(clock() - start)
        obs, *_ = env.step(result.action.numpy())
        obs_hist.append(torch.as_tensor(obs))
        act_hist.append(result.action)
    return [1e3 * t for t in times]


def _median(times: list) -> float:
    return sorted(times)[len(times) // 2]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--cpu-time", action="store_true", help="time process CPU time")
    parser.add_argument("--tasks", nargs="+", default=["rrc", "shepherd"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    clock = time.process_time if args.cpu_time else time.perf_counter
    for name in args.tasks:
        task = get_task(name)
        env = task.make_env(planning=True)
        print(f"== {name}: H = {task.horizon}, N = 256, 3 iterations (median ms per MPC step)")
        oracle = ms_per_step(task, OracleModel(env), env, args.steps, clock=clock)
        print(f"oracle: {_median(oracle):.1f} ms")
        for model_type in MODEL_TYPES:
            config = default_model_config(name, model_type)
            models = {}
            for impl in ("fused", "reference"):
                torch.manual_seed(0)
                models[impl] = build_model(dataclasses.replace(config, impl=impl)).eval()
            times = {impl: [] for impl in models}
            for _ in range(args.rounds):
                for impl, model in models.items():
                    times[impl] += ms_per_step(task, model, env, args.steps, clock=clock)
            fused, reference = _median(times["fused"]), _median(times["reference"])
            print(
                f"{model_type}: {fused:.1f} ms (reference per-step rollout "
                f"{reference:.1f} ms, ratio {reference / fused:.2f}x)"
            )


if __name__ == "__main__":
    main()
