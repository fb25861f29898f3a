"""Time full-size dataset generation (goals: RRC 3 x 6.4k < 60 s, Shepherd < 5 min).

Usage: python benchmarks/bench_generate.py [--out DIR]   (1 torch thread)
"""

import argparse
import tempfile
import time
from pathlib import Path

import torch

from environments.datasets import GenerateConfig, generate_dataset


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    root = args.out or Path(tempfile.mkdtemp(prefix="gatelord-bench-"))
    cases = (("rrc", "time", 0.0), ("rrc", "random", 0.0), ("shepherd", "random", 0.0),
             ("shepherd", "released", 0.0), ("shepherd", "released", 3.0))  # fmt: skip
    for task, policy, beta in cases:
        config = GenerateConfig(task=task, policy=policy, action_beta=beta)
        start = time.perf_counter()
        generate_dataset(config, root / f"{task}-{policy}-{beta}")
        seconds = time.perf_counter() - start
        name = f"{task}/{policy}" + (f" --action-beta {beta:g}" if beta else "")
        print(f"{name} sizes={config.sizes}: {seconds:.1f} s (incl. writing .npz)")


if __name__ == "__main__":
    main()
