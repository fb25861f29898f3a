"""Planner overhead: milliseconds per plan() call with a trivial cost (no model rollout).

Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_planner.py [--samples 256 --horizon 100]
All numbers come from one process, so compare them as ratios on a shared machine. The row
``"noise": "library"`` is iCEM's default sampler with the ``colorednoise`` library call itself
(the reference of :mod:`core.noise`'s bit-identical fast path, which the ``colorednoise`` row
uses): the same plans, the old cost.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import time

import torch

import core.noise
from planner import make_optimizer


def _trivial_cost(seqs: torch.Tensor) -> torch.Tensor:
    return (seqs**2).sum(dim=(1, 2))


@contextlib.contextmanager
def _library_noise():
    """iCEM's default sampler through the ``colorednoise`` library call (the reference path)."""
    fast = core.noise._powerlaw_fast
    core.noise._powerlaw_fast = core.noise.powerlaw_series
    try:
        yield
    finally:
        core.noise._powerlaw_fast = fast


def bench(name: str, repeats: int, samples: int, horizon: int, act_dim: int, **fields) -> dict:
    library = fields.pop("noise", None) == "library"
    with _library_noise() if library else contextlib.nullcontext():
        row = _bench(name, repeats, samples, horizon, act_dim, **fields)
    return {**row, "noise": "library"} if library else row


def _bench(name: str, repeats: int, samples: int, horizon: int, act_dim: int, **fields) -> dict:
    if name != "random":
        fields["num_samples"] = samples
    opt = make_optimizer(
        name,
        horizon=horizon,
        action_low=-torch.ones(act_dim),
        action_high=torch.ones(act_dim),
        generator=torch.Generator().manual_seed(0),
        **fields,
    )
    opt.reset()
    for _ in range(5):  # warm-up, and reach the warm-started regime
        opt.plan(_trivial_cost)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = opt.plan(_trivial_cost)
        times.append((time.perf_counter() - start) * 1e3)
    return {
        "optimizer": name,
        **{k: v for k, v in fields.items() if k != "num_samples"},
        "median_ms": round(statistics.median(times), 3),
        "min_ms": round(min(times), 3),
        "evaluated_per_call": result.num_evaluated,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--samples", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--act-dim", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cases = [
        ("icem", {"noise_backend": "colorednoise", "noise": "library"}),
        ("icem", {"noise_backend": "colorednoise"}),
        ("icem", {"noise_backend": "torch"}),
        ("cem", {}),
        ("random_shooting", {}),
        ("random", {}),
    ]
    for name, fields in cases:
        row = bench(name, args.repeats, args.samples, args.horizon, args.act_dim, **fields)
        print(json.dumps(row))


if __name__ == "__main__":
    main()
