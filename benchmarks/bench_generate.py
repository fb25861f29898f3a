"""Time full-size dataset generation (issue: RRC 3 x 6.4k < 60 s, Shepherd < 5 min).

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
    for task, policy in (("rrc", "time"), ("rrc", "random"), ("shepherd", "random")):
        config = GenerateConfig(task=task, policy=policy)
        start = time.perf_counter()
        generate_dataset(config, root / f"{task}-{policy}")
        seconds = time.perf_counter() - start
        print(f"{task}/{policy} sizes={config.sizes}: {seconds:.1f} s (incl. writing .npz)")


if __name__ == "__main__":
    main()
