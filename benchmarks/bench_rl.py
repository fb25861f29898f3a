"""Frames per second of the PPO training loop (rl/ppo.py), GateL0RD against the LSTM.

One process, one torch thread, the paper's settings (16 envs x 128 steps per update, 4 epochs,
batch 256, BPTT 32) on the same environment. The cells are measured in turns (LSTM, GateL0RD,
LSTM, ...) after one warm-up update each, so load changes on the machine hit both alike. For
each cell it prints the frames/s of the whole loop (collect + update) and of its two parts, and
the ratio GateL0RD / LSTM.

Usage: OMP_NUM_THREADS=1 python benchmarks/bench_rl.py [--updates 3] [--env MiniGrid-DoorKey-5x5-v0]
"""

from __future__ import annotations

import argparse
import time

import torch

from rl.ppo import PPO, PPOConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=3, help="timed updates per cell")
    parser.add_argument("--env", default="MiniGrid-DoorKey-5x5-v0")
    parser.add_argument("--cells", default="lstm,gatelord,gru")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cells = args.cells.split(",")
    trainers, times = {}, {c: [0.0, 0.0] for c in cells}
    for cell in cells:
        torch.manual_seed(0)
        trainers[cell] = PPO(PPOConfig(env_id=args.env, cell=cell))
        trainers[cell].train_step()  # warm-up
    for _ in range(args.updates):
        for cell in cells:
            trainer = trainers[cell]
            start = time.perf_counter()
            exps = trainer.collect()
            mid = time.perf_counter()
            trainer.update(exps)
            end = time.perf_counter()
            times[cell][0] += mid - start
            times[cell][1] += end - mid
    frames = args.updates * PPOConfig().frames_per_update
    fps = {}
    print(f"{args.env}, {args.updates} updates of {PPOConfig().frames_per_update} frames per cell")
    print(f"{'cell':10s} {'loop f/s':>10s} {'collect f/s':>12s} {'update f/s':>11s}")
    for cell in cells:
        collect, update = times[cell]
        fps[cell] = frames / (collect + update)
        print(f"{cell:10s} {fps[cell]:10.0f} {frames / collect:12.0f} {frames / update:11.0f}")
    if "lstm" in fps and "gatelord" in fps:
        print(f"GateL0RD / LSTM loop time: {fps['lstm'] / fps['gatelord']:.2f}x")
    for trainer in trainers.values():
        trainer.close()


if __name__ == "__main__":
    main()
