"""Throughput of Billiard Ball shot simulation (environments/billiard.py), four ways.

Every shot is independent of any action, so the generator may batch them. Measured on the
same shots, in one process:

* ``env.step`` - the Gymnasium env, 20 ``mj_step`` calls per step in Python (the reference);
* ``simulate`` with ``mujoco.rollout``, 1 thread and 2 threads (what the generator uses);
* a Ray pool of 2 workers, each running ``simulate`` with 1 thread on half the shots (Ray is
  started beforehand; its start-up is reported apart).

Prints shots/s and the ratios to the reference, and checks that every path gives the same
observations as ``env.step``.

Usage: OMP_NUM_THREADS=1 python benchmarks/bench_billiard_data.py [--shots 2048]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from environments import billiard as bb


def env_loop(position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    env = bb.BilliardBallEnv()
    out = np.empty((len(position), bb.STEPS + 1, 2), dtype=np.float32)
    for i, (p, v) in enumerate(zip(position, velocity, strict=True)):
        out[i, 0], _ = env.reset(options={"position": p, "velocity": v})
        for t in range(bb.STEPS):
            out[i, t + 1] = env.step()[0]
    return out


def _remote_simulate(position, velocity):
    return bb.simulate(position, velocity, threads=1)["obs"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--shots", type=int, default=2048)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    position, velocity = bb.sample_shots(rng, args.shots)
    n_ref = max(64, args.shots // 8)  # the Python loop on a subset (it is slow), per shot

    start = time.perf_counter()
    reference = env_loop(position[:n_ref], velocity[:n_ref])
    rates = {"env.step (Python loop)": n_ref / (time.perf_counter() - start)}
    for threads in (1, 2):
        start = time.perf_counter()
        obs = bb.simulate(position, velocity, threads=threads)["obs"]
        rates[f"mujoco.rollout, {threads} thread(s)"] = args.shots / (time.perf_counter() - start)
        assert np.array_equal(obs[:n_ref], reference), "rollout differs from env.step"
    try:
        import ray
    except ImportError:
        ray = None
    if ray is not None:
        start = time.perf_counter()
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        print(f"ray.init: {time.perf_counter() - start:.1f} s (not counted)")
        remote = ray.remote(num_cpus=1)(_remote_simulate)
        ray.get([remote.remote(position[:2], velocity[:2]) for _ in range(2)])  # warm workers
        start = time.perf_counter()
        half = args.shots // 2
        parts = ray.get([remote.remote(position[:half], velocity[:half]),
                         remote.remote(position[half:], velocity[half:])])
        rates["Ray pool, 2 workers x 1 thread"] = args.shots / (time.perf_counter() - start)
        assert np.array_equal(np.concatenate(parts)[:n_ref], reference), "Ray differs"
        ray.shutdown()
    base = rates["env.step (Python loop)"]
    print(f"{args.shots} shots of {bb.STEPS} steps ({bb.STEPS * bb.SUBSTEPS} MuJoCo steps each); "
          f"all paths equal env.step on the first {n_ref}")
    for name, rate in rates.items():
        print(f"  {name:34s} {rate:8.1f} shots/s   {rate / base:5.2f}x env.step")


if __name__ == "__main__":
    main()
