"""The ``gatelord`` command: generate | train | evaluate | plan | table.

Each subcommand parses flags, builds a config, seeds, and calls one library function; all of
them can be called in-process as ``main([...])``. Exit codes: 0 success, 1 runtime failure,
2 bad input (shown as one line; ``--debug`` shows the traceback).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

logger = logging.getLogger("gatelord")

TASK_CHOICES = ("rrc", "shepherd")


class UserError(Exception):
    """Bad input from the command line: reported in one line, exit code 2."""


# --- helpers --------------------------------------------------------------------------------
def _progress_bar(total: int, desc: str, unit: str = "it"):
    """A tqdm bar on stderr when it is a terminal, else a no-op object with the same methods."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not sys.stderr.isatty(), leave=True)


def _sizes(text: str) -> tuple[int, int, int]:
    try:
        sizes = tuple(int(s) for s in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--sizes must be TRAIN,VAL,TEST integers (e.g. 800,200,200), got {text!r}"
        ) from None
    if len(sizes) != 3 or min(sizes) < 2:
        raise argparse.ArgumentTypeError(
            f"--sizes must be three integers >= 2 as TRAIN,VAL,TEST, got {text!r}"
        )
    return sizes


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _set_threads(n: int) -> None:
    import torch

    torch.set_num_threads(n)


# --- generate -------------------------------------------------------------------------------
def cmd_generate(args: argparse.Namespace) -> int:
    """Generate a balanced dataset folder (train/val/test .npz + meta.json)."""
    from environments.datasets import GenerateConfig, generate_dataset

    if args.task == "shepherd" and args.dataset not in (None, "random"):
        raise UserError(f"--dataset for shepherd must be 'random', got {args.dataset!r}")
    policy = args.dataset or ("time" if args.task == "rrc" else "random")
    try:
        config = GenerateConfig(
            task=args.task, policy=policy, sizes=args.sizes, seed=args.seed, steps=args.steps,
            constant_speed=args.constant_speed,
        )  # fmt: skip
    except ValueError as err:
        raise UserError(str(err)) from None
    _set_threads(args.threads)
    logger.info("generating %s/%s sizes=%s into %s", config.task, policy, config.sizes, args.out)
    bar = _progress_bar(sum(config.sizes), f"generate {config.task}/{policy}", "seq")

    def progress(done: int, total: int) -> None:
        bar.update(done - bar.n)

    import time

    start = time.perf_counter()
    with bar:
        out = generate_dataset(config, args.out, progress=progress)
    from environments.datasets import load_meta

    stats = load_meta(out)["statistics"]
    logger.info("wrote %s in %.1f s; statistics %s", out, time.perf_counter() - start, stats)
    print(f"dataset {out} ({config.task}/{policy}, sizes {config.sizes}): {stats}")
    return 0


# --- parser ---------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="gatelord",
        description="GateL0RD toolkit: generate partially observable datasets, train world "
        "models, evaluate them, plan with iCEM and tabulate success rates.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for user errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "generate",
        help="generate a dataset",
        description="Generate a balanced dataset with the paper's policies (supplement B.3, "
        "B.4): RRC D_time (action size grows linearly with t) or D_random, both with control in "
        "half the sequences; Shepherd with the lever hit in 75%% and the sheep caught in 25%%.",
    )
    p.add_argument("--task", required=True, choices=TASK_CHOICES)
    p.add_argument(
        "--dataset", choices=("time", "random"), default=None,
        help="RRC policy: 'time' (D_time, default) or 'random' (D_random); Shepherd: 'random'",
    )  # fmt: skip
    p.add_argument("--out", required=True, type=Path, help="dataset folder to write")
    p.add_argument(
        "--sizes", type=_sizes, default=None,
        help="TRAIN,VAL,TEST sequences (default: RRC 6400,6400,6400; Shepherd 12800,6400,12800)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--steps", type=_positive_int, default=None, help="steps per sequence")
    p.add_argument(
        "--constant-speed", action="store_true",
        help="Shepherd: constant sheep speed 0.025 (the released code) instead of U[0.015, 0.035)",
    )  # fmt: skip
    p.add_argument("--threads", type=_positive_int, default=1, help="torch threads (default 1)")
    p.set_defaults(func=cmd_generate)

    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``gatelord`` command line; returns the exit code."""
    os.environ.setdefault("RERUN_DISABLE_ANALYTICS", "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING if args.quiet else (logging.DEBUG if args.verbose else logging.INFO)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (UserError, ValueError, FileNotFoundError, PermissionError) as err:
        if args.debug:
            raise
        print(f"gatelord {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
