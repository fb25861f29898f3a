"""Throughput of the Fetch dataset generator (environments/fetch_data.py).

Prints, for the generation stage: episodes/s per core with ``env.step`` and with the fast step
(and that both give the same arrays), sequences per hour per core for ``diverse`` and
``grasp`` (local backend, one process), and the wall-time ratio of 2 Ray workers to 1 on the
same shards (Ray started beforehand, so its start-up is reported apart).

The data policy is ``--policy PATH`` (a ``fetch_mlp`` checkpoint), else
``checkpoints/fetch-policy.pt`` if it exists, else a proportional reach-grasp-lift controller
defined here for the benchmark only (its cost per call is small next to a step).

Usage: OMP_NUM_THREADS=1 python benchmarks/bench_fetch_data.py [--episodes 40] [--policy PATH]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from environments import fetch_data as fd

TABLE_Z = 0.42469


class Controller:
    """Benchmark-only proportional reach-grasp-lift-carry controller."""

    fingerprint = "bench-controller-v1"

    def __call__(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        grip, obj, rel = state[:, :3], state[:, 3:6], state[:, 6:9]
        width = state[:, 9] + state[:, 10]
        xy = np.hypot(rel[:, 0], rel[:, 1])
        near = (xy < 0.01) & (np.abs(rel[:, 2]) < 0.015)
        held = near & (width > 0.03) & (width < 0.06)
        target = np.where((xy > 0.01)[:, None], obj + [0, 0, 0.05], obj)
        carry = np.where((obj[:, 2] < TABLE_Z + 0.04)[:, None], obj + [0, 0, 0.05], goal)
        target = np.where(held[:, None], carry, target)
        a = np.zeros((len(state), 4))
        a[:, :3] = np.clip((target - grip) * 20.0, -1, 1)
        a[:, :3] = np.where((near & ~held & (width >= 0.06))[:, None], 0.0, a[:, :3])
        a[:, 3] = np.where(near, -1.0, 1.0)
        return a


def source(path: Path | None) -> fd.PolicySource:
    default = Path("checkpoints/fetch-policy.pt")
    if path is None and default.is_file():
        path = default
    if path is not None:
        print(f"policy: {path}")
        return fd.source_from_path(path)
    print("policy: the benchmark's proportional controller (no fetch-policy.pt found)")
    return fd.PolicySource("bench-controller", Controller())


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=40, help="episodes per measurement")
    parser.add_argument("--policy", type=Path, default=None)
    parser.add_argument("--no-ray", action="store_true", help="skip the 1 vs 2 worker ratio")
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    src = (source(args.policy),)
    n = args.episodes
    scales = fd.NOISE_SCALES["diverse"]
    fd.generate_shard(fd.ShardSpec("train", 0, 10**9, 2, src, scales))  # warm-up: env, policy
    rates = {}
    results = {}
    for fast in (False, True):
        spec = fd.ShardSpec("train", 0, 10**9, n, src, scales, fast_step=fast)
        results[fast], seconds = timed(lambda spec=spec: fd.generate_shard(spec))
        rates[fast] = n / seconds
        name = "fast step" if fast else "env.step "
        print(f"{name}: {rates[fast]:6.1f} episodes/s per core ({n * 50 / seconds:.0f} steps/s)")
    same = all(
        np.array_equal(results[False][k], results[True][k]) for k in results[True] if k != "seconds"
    )
    print(f"fast / env.step: {rates[True] / rates[False]:.2f}x, identical arrays: {same}")

    root = Path(tempfile.mkdtemp(prefix="gatelord-bench-fetch-"))
    shard = max(2, n // 8)
    for dataset, sizes in (("diverse", (n, n // 4, n // 4)), ("grasp", (n // 2, n // 8, n // 8))):
        cfg = fd.FetchDataConfig(
            dataset=dataset, sources=src, sizes=sizes, shard_episodes=shard, seed=1,
            max_episodes=1_000_000,  # measure the rate, whatever the policy's grasp yield
        )  # fmt: skip
        result, seconds = timed(lambda c=cfg, d=dataset: fd.generate_fetch_dataset(c, root / d))
        eps = sum(result.episodes.values())
        print(
            f"{dataset:8s} sizes {sizes}: {sum(sizes) / seconds * 3600:8.0f} sequences/h per core "
            f"({eps} episodes, {eps / seconds:.1f} episodes/s, incl. writing the files)"
        )

    if args.no_ray:
        shutil.rmtree(root, ignore_errors=True)
        return
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    cfg = fd.FetchDataConfig(
        dataset="diverse", sources=src, sizes=(n, n // 2, n // 2), shard_episodes=shard, seed=2
    )
    walls = {}
    for workers in (1, 2):
        _, start_s = timed(
            lambda w=workers: ray.init(
                num_cpus=w,
                include_dashboard=False,
                log_to_driver=False,
                runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "RAY_USAGE_STATS_ENABLED": "0"}},
            )
        )
        out = root / f"ray-{workers}"
        _, walls[workers] = timed(
            lambda w=workers, o=out: fd.generate_fetch_dataset(cfg, o, backend="ray", workers=w)
        )
        ray.shutdown()
        print(
            f"ray {workers} worker(s): {walls[workers]:.1f} s for {sum(cfg.sizes)} episodes "
            f"(ray.init {start_s:.1f} s apart)"
        )
    print(f"2 workers / 1 worker speed-up: {walls[1] / walls[2]:.2f}x (ideal 2 on 2 free cores)")
    shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
