"""Helpers of the sweep tests (also imported by Ray workers: keep it light)."""

import argparse
import os
from pathlib import Path

from cli import _add_sweep_parser, _sweep_spec
from jobs.cell import run_cell
from jobs.grid import SweepSpec, expand_grid

# cells of a few seconds: 1 epoch on 64 sequences, a tiny planner
FAST = {"epochs": 1, "population": 16, "horizon": 5, "iterations": 1, "elites": 4}


def parse(argv):
    """``gatelord sweep ARGV`` parsed as cli.py would (a sub-parser of a main parser)."""
    parser = argparse.ArgumentParser(prog="gatelord")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_sweep_parser(sub)
    return parser.parse_args(["sweep", *argv])


def spec_of(argv):
    return _sweep_spec(parse(argv))


def make_cells(data, models=("gatelord",), seeds=(0,), **settings):
    spec = SweepSpec(
        tasks=("rrc",),
        models=tuple(models),
        seeds=tuple(seeds),
        data={"rrc": str(data["time"])},
        gen_data={"rrc": str(data["random"])},
        settings={**FAST, **settings},
    )
    return expand_grid(spec)


def crash_once(cell, out):
    """Runner whose first attempt at the seed-1 cell kills its process after one epoch."""
    marker = Path(out) / f"crashed-{cell.name}"
    if cell.seed != 1 or marker.exists():
        return run_cell(cell, out)

    def on_progress(stage, info):
        if stage == "train" and info.get("epoch", 0) >= 1:
            marker.write_text(str(os.getpid()))
            os._exit(3)

    return run_cell(cell, out, on_progress=on_progress)


def sleep_forever(cell, out):
    """Runner that records its pid and blocks (for the Ctrl-C test)."""
    import time

    (Path(out) / f"pid-{cell.name}").write_text(str(os.getpid()))
    time.sleep(600)
    return {"name": cell.name, "status": "done"}


# RL cells of a few seconds: DoorKey-5x5, 1024 frames in 8 updates of 4 x 32 steps, 40-step
# episodes, a checkpoint every 2 updates, 5 evaluation episodes (and 5 zero-shot on 6x6)
RL_FAST = {"frames": 1024, "num_envs": 4, "steps_per_env": 32, "batch_size": 64,
           "recurrence": 16, "max_steps": 40, "eval_episodes": 5, "checkpoint_every": 2,
           "zero_shot": {"MiniGrid-DoorKey-5x5-v0": "MiniGrid-DoorKey-6x6-v0"}}


def make_rl_cells(models=("gatelord",), seeds=(0,), **settings):
    spec = SweepSpec(envs=("MiniGrid-DoorKey-5x5-v0",), models=tuple(models), seeds=tuple(seeds),
                     settings={**RL_FAST, **settings})
    return expand_grid(spec)


def crash_rl_once(cell, out):
    """Runner whose first attempt at a seed-1 RL cell kills its process in update 3 (after the
    checkpoint of update 2)."""
    marker = Path(out) / f"crashed-{cell.name}"
    if cell.seed != 1 or marker.exists():
        return run_cell(cell, out)

    def on_progress(stage, info):
        if stage == "train" and info.get("frames", 0) >= 3 * 128:
            marker.write_text(str(os.getpid()))
            os._exit(3)

    return run_cell(cell, out, on_progress=on_progress)
