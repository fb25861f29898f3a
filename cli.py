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
            task=args.task,
            policy=policy,
            sizes=args.sizes,
            seed=args.seed,
            steps=args.steps,
            constant_speed=args.constant_speed,
        )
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


# --- plan -----------------------------------------------------------------------------------
def cmd_plan(args: argparse.Namespace) -> int:
    """Plan episodes with iCEM (or a baseline) and a model; print and write the results."""
    from tasks.planning import plan_task, write_json

    _set_threads(args.threads)
    bar = _progress_bar(args.episodes, f"plan {args.task} {Path(args.model).stem}", "ep")
    wins = [0, 0]

    def on_episode(record) -> None:
        wins[0] += int(record.success)
        wins[1] += 1
        bar.update(1)
        bar.set_postfix(success=f"{wins[0]}/{wins[1]} ({wins[0] / wins[1]:.0%})")

    with bar:
        results = plan_task(
            args.task,
            args.model,
            planner=args.planner,
            episodes=args.episodes,
            seed=args.seed,
            population=args.population,
            horizon=args.horizon,
            iterations=args.iterations,
            elites=args.elites,
            rerun=args.rerun,
            on_episode=on_episode,
        )
    lo, hi = results["success_ci95"]
    print(
        f"{results['task']} {results['model']} ({results['planner']}): success rate "
        f"{results['success_rate']:.2f} ({results['num_successes']}/{results['num_episodes']}), "
        f"95% CI [{lo:.2f}, {hi:.2f}], {results['ms_per_step']:.1f} ms per planning step"
    )
    if args.json:
        logger.info("results written to %s", write_json(results, args.json))
    if args.rerun:
        logger.info("Rerun recording written to %s (open with `rerun %s`)", args.rerun, args.rerun)
    return 0


# --- table ----------------------------------------------------------------------------------
def cmd_table(args: argparse.Namespace) -> int:
    """Aggregate plan results into Markdown/CSV (and PNG) success-rate tables."""
    from tasks.tables import write_tables

    written = write_tables(args.results, args.out, with_plot=args.plot)
    print(written["md"].read_text(), end="")
    for kind, path in written.items():
        logger.info("wrote %s table %s", kind, path)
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
        "--dataset",
        choices=("time", "random"),
        default=None,
        help="RRC policy: 'time' (D_time, default) or 'random' (D_random); Shepherd: 'random'",
    )
    p.add_argument("--out", required=True, type=Path, help="dataset folder to write")
    p.add_argument(
        "--sizes",
        type=_sizes,
        default=None,
        help="TRAIN,VAL,TEST sequences (default: RRC 6400,6400,6400; Shepherd 12800,6400,12800)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--steps", type=_positive_int, default=None, help="steps per sequence")
    p.add_argument(
        "--constant-speed",
        action="store_true",
        help="Shepherd: constant sheep speed 0.025 (the released code) instead of U[0.015, 0.035)",
    )
    p.add_argument("--threads", type=_positive_int, default=1, help="torch threads (default 1)")
    p.set_defaults(func=cmd_generate)

    from planner import OPTIMIZERS

    p = sub.add_parser(
        "plan",
        help="plan episodes with iCEM and a world model",
        description="Model-predictive control: at every step the model filters the real history, "
        "iCEM optimises action sequences on the model's predictions, and the env executes the "
        "first action. Prints the success rate with a 95%% interval and ms per planning step.",
    )
    p.add_argument("--task", required=True, choices=TASK_CHOICES)
    p.add_argument(
        "--model",
        required=True,
        help="'oracle' (ground-truth simulator), 'random' (random actions) or a checkpoint .pt",
    )
    p.add_argument("--episodes", type=_positive_int, default=20, help="episodes (default 20)")
    p.add_argument("--seed", type=int, default=0, help="base seed (episode i: seed*1000+i)")
    p.add_argument("--planner", choices=sorted(OPTIMIZERS), default="icem", help="optimizer")
    p.add_argument("--population", type=_positive_int, default=None, help="N (default 256)")
    p.add_argument(
        "--horizon", type=int, default=None, help="planning horizon (default: RRC 50, Shepherd 100)"
    )
    p.add_argument("--iterations", type=_positive_int, default=None, help="iterations (3)")
    p.add_argument("--elites", type=_positive_int, default=None, help="elites (default 10)")
    p.add_argument("--json", type=Path, default=None, help="write results JSON here")
    p.add_argument("--rerun", type=Path, default=None, help="write a Rerun recording (.rrd)")
    p.add_argument("--threads", type=_positive_int, default=1, help="torch threads (default 1)")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser(
        "table",
        help="success-rate tables from plan results",
        description="Aggregate `gatelord plan --json` files (one per seed) into a Markdown and a "
        "CSV table: success rate mean +/- std over seeds and a pooled 95%% interval per task and "
        "model; --plot adds a PNG bar chart.",
    )
    p.add_argument("results", nargs="+", type=Path, help="results JSON files")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("results/planning"),
        help="output prefix: writes PREFIX.md, PREFIX.csv (default results/planning)",
    )
    p.add_argument("--plot", action="store_true", help="also write PREFIX.png")
    p.set_defaults(func=cmd_table)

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
