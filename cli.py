"""The ``gatelord`` command: generate | train | evaluate | plan | diagnose | refine | table | sweep.

Each subcommand has a ``_add_<verb>_parser`` beside its ``cmd_<verb>``, which turns the flags
into the verb's job config and calls one job function of :mod:`jobs` (``jobs.generation``,
``jobs.training``, ``jobs.evaluation``, ``jobs.planning``, ...), then prints its results. The
choices (worlds, model types, planners) come from the registries. Every subcommand can be
called in-process as ``main([...])``. Exit codes: 0 success, 1 runtime failure, 2 bad input
(shown as one line; ``--debug`` shows the traceback).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

from core.locks import FolderLocked
from core.worlds import get_world, planning_world_names, world_names
from jobs.argtypes import count as _count
from jobs.argtypes import names as _names
from jobs.argtypes import positive_float as _positive_float
from jobs.argtypes import positive_int as _positive_int

logger = logging.getLogger("gatelord")

SCHEDULE_CHOICES = ("short", "paper", "gap", "plan")  # world_models.train's schedules
REFINE_TASKS = ("rrc", "shepherd", "fetch")  # a ground truth to replay plans on (jobs.refine)


class UserError(Exception):
    """Bad input from the command line: reported in one line, exit code 2."""


# --- helpers --------------------------------------------------------------------------------
def _progress_bar(total: int | None, desc: str, unit: str = "it"):
    """A tqdm bar on stderr when it is a terminal, else a no-op object with the same methods."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not sys.stderr.isatty(), leave=True)


def _model_types() -> tuple[str, ...]:
    from world_models.config import MODEL_TYPES

    return MODEL_TYPES


def _planners() -> list[str]:
    from planner import OPTIMIZERS

    return sorted(OPTIMIZERS)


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


def _float_list(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers like 0,0.1,0.5, got {text!r}") from None
    if not values or min(values) < 0:
        raise argparse.ArgumentTypeError(f"expected numbers >= 0, got {text!r}")
    return values


def _epoch_list(text: str) -> tuple[int, ...]:
    try:
        epochs = tuple(int(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected epochs like 80,300, got {text!r}") from None
    if not epochs or min(epochs) < 1:
        raise argparse.ArgumentTypeError(f"epochs must be >= 1, got {text!r}")
    return epochs


def _add_episode_options(
    p: argparse.ArgumentParser, *, episodes: int, planners: list[str], planner_help: str
) -> None:
    """The episode and planner options that ``plan`` and ``diagnose`` share."""
    p.add_argument(
        "--episodes", type=_positive_int, default=episodes, help=f"episodes (default {episodes})"
    )
    p.add_argument("--seed", type=int, default=0, help="base seed (episode i: seed*1000+i)")
    p.add_argument("--planner", choices=planners, default="icem", help=planner_help)
    p.add_argument(
        "--population", type=_positive_int, default=None, help="N (default 256; Fetch 40)"
    )
    p.add_argument(
        "--horizon",
        type=int,
        default=None,
        help="planning horizon (default: RRC 50, Shepherd 100, Fetch 30)",
    )
    p.add_argument("--iterations", type=_positive_int, default=None, help="iterations (3)")
    p.add_argument("--elites", type=_positive_int, default=None, help="elites (default 10)")


def _set_threads(n: int) -> None:
    import torch

    torch.set_num_threads(n)


# --- generate -------------------------------------------------------------------------------
def _add_generate_parser(sub: Any) -> None:
    p = sub.add_parser(
        "generate",
        help="generate a dataset",
        description="Generate a balanced dataset with the paper's policies (supplement B.3, "
        "B.4): RRC D_time (action size grows linearly with t) or D_random, both with control in "
        "half the sequences; Shepherd as the authors' released generator: every sequence starts "
        "with the cage carried, grasps come in phases, four equal parts (gate never opened; "
        "opened between 30% and 70% of the steps, agent starting left / right; sheep caught), "
        "so the lever is hit in 75% and the sheep caught in 25%. Fetch (B.5, D.7, D.8): "
        "50-step episodes of the distilled data policy plus colored noise of a per-episode "
        "scale; 'diverse' keeps them whole, 'grasp' / 'grasp-later' cut 25-step windows with "
        "the first grasp at step 5 / 6-10; sharded, resumable (rerun the same command), "
        "optionally on Ray. Billiard (B.2): 50-step shots on the MuJoCo table, equal counts per "
        "initial-speed bin, at least 15% pocketed per bin, 12800,3200,3200.",
    )
    p.add_argument("--task", required=True, choices=world_names())
    p.add_argument(
        "--dataset",
        default=None,
        help="RRC policy: 'time' (D_time, default) or 'random' (D_random); Shepherd: "
        "'released' (default, as the authors' generator) or 'random' (this toolkit's first "
        "version: i.i.d. actions, cage not carried at the start); Fetch: 'diverse' (default; "
        "12800,6400,6400), 'grasp' (3200,640,640) or 'grasp-later' (640,3200,640; val is the "
        "generalisation set)",
    )
    p.add_argument("--out", required=True, type=Path, help="dataset folder to write")
    p.add_argument(
        "--sizes",
        type=_sizes,
        default=None,
        help="TRAIN,VAL,TEST sequences (default: RRC 6400,6400,6400; Shepherd 12800,6400,12800; "
        "Fetch per --dataset; Billiard 12800,3200,3200, multiples of 4)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--steps", type=_positive_int, default=None, help="steps per sequence")
    p.add_argument(
        "--constant-speed",
        action="store_true",
        help="Shepherd: constant sheep speed 0.025 (the released code) instead of U[0.015, 0.035)",
    )
    p.add_argument(
        "--action-beta",
        type=float,
        default=0.0,
        help="Shepherd: 0 (default) keeps the released generator's i.i.d. actions; > 0 draws half "
        "of every part's sequences from colored noise with this exponent (iCEM plans with 3), "
        "so that the data show the smooth moves and long carry phases of planned actions",
    )
    p.add_argument("--threads", type=_positive_int, default=1, help="torch threads (default 1)")
    p.add_argument(
        "--sim-threads",
        type=_positive_int,
        default=None,
        help="Billiard: mujoco.rollout threads (default: one per CPU)",
    )
    _add_fetch_generate_options(p.add_argument_group("Fetch"))
    p.set_defaults(func=cmd_generate)


def _add_fetch_generate_options(fetch: Any) -> None:
    """The options of ``generate --task fetch`` (:func:`jobs.generation.generate_fetch`)."""
    from jobs.generation import DEFAULT_FETCH_POLICY

    fetch.add_argument(
        "--policy",
        type=Path,
        default=None,
        help="data policy checkpoint (jobs/fetch_policy.py; default "
        f"{DEFAULT_FETCH_POLICY})",
    )
    fetch.add_argument(
        "--rebuild-policy",
        action="store_true",
        help="build the data policy first (`gatelord fetch-policy`, into --policy or the "
        "default path; slow), then generate",
    )
    fetch.add_argument(
        "--grasp-criterion",
        choices=("contact", "geometric"),
        default=None,
        help="'contact' (default: both fingers touch the object, then it rises 1 cm within 5 "
        "steps) or 'geometric' (supplement B.5: |rel x|, |rel y| < 0.0005, |rel z| < 0.15)",
    )
    fetch.add_argument(
        "--backend", choices=("local", "ray"), default=None,
        help="'local' (in-process; default with one worker) or 'ray'",
    )  # fmt: skip
    fetch.add_argument(
        "--workers", type=_positive_int, default=None, help="Ray CPUs of a local cluster"
    )
    fetch.add_argument("--address", default=None, help="join this Ray cluster (ray start --head)")
    fetch.add_argument(
        "--max-episodes",
        type=_positive_int,
        default=None,
        help="grasp datasets: episodes per split at most (default 20 x the split's size); the "
        "run fails early when the measured yield cannot fill a quota within it",
    )
    fetch.add_argument(
        "--shard-episodes", type=_positive_int, default=None,
        help="episodes per shard (default 200)",
    )  # fmt: skip
    fetch.add_argument(
        "--noise-scales",
        type=_float_list,
        default=None,
        help="per-episode noise scales, comma-separated (default diverse 0,0.1,0.25,0.5,1; "
        "grasp sets 0,0.05,0.1,0.2)",
    )
    fetch.add_argument(
        "--format",
        choices=("npz", "minari"),
        default=None,
        help="'npz' (default) or 'minari': also export every split as a Minari dataset under "
        "OUT/minari (ids gatelord/fetch-DATASET/SPLIT-v0)",
    )
    fetch.add_argument(
        "--keep-shards", action="store_true", help="keep OUT/shards after completion"
    )
    fetch.add_argument(
        "--expert-share",
        type=float,
        default=None,
        metavar="F",
        help="share of the episodes from the guided expert (policy-guided iCEM on the ground "
        "truth, guided by --policy) instead of the distilled policy, in [0, 1]; default 0.0025 "
        "for diverse (an expert episode costs ~40 s of CPU against ~0.07 s for a policy one: "
        "~64 expert episodes, ~43 CPU-minutes for 25.6k episodes), 0 for the grasp sets (their "
        "windows are filtered from many episodes; the policy's grasps fill them)",
    )


_FETCH_FLAGS = (  # (flag, dest): the options of ``generate --task fetch`` only
    ("--policy", "policy"),
    ("--rebuild-policy", "rebuild_policy"),
    ("--grasp-criterion", "grasp_criterion"),
    ("--workers", "workers"),
    ("--address", "address"),
    ("--backend", "backend"),
    ("--max-episodes", "max_episodes"),
    ("--shard-episodes", "shard_episodes"),
    ("--noise-scales", "noise_scales"),
    ("--format", "format"),
    ("--keep-shards", "keep_shards"),
    ("--expert-share", "expert_share"),
)


def _generate_options(args: argparse.Namespace) -> dict[str, Any]:
    """The world's own generator options from the flags; flags of other worlds are errors."""
    world = get_world(args.task)

    def check_dataset() -> None:
        if args.dataset is not None and args.dataset not in world.datasets:
            raise UserError(f"--dataset for {args.task} must be one of {tuple(world.datasets)}, "
                            f"got {args.dataset!r}")  # fmt: skip

    if args.task == "fetch":
        check_dataset()
        if args.steps is not None:
            from environments.fetch_data import EPISODE_STEPS

            raise UserError(f"--steps: Fetch episodes have {EPISODE_STEPS} steps (fixed)")
        if args.constant_speed or args.action_beta:
            raise UserError("--constant-speed and --action-beta are Shepherd options")
        options = {dest: getattr(args, dest) for _, dest in _FETCH_FLAGS}
        options["minari"] = options.pop("format") == "minari"
        return {key: value for key, value in options.items() if value is not None}
    values = {flag: getattr(args, dest) for flag, dest in _FETCH_FLAGS}
    given = [flag for flag, value in values.items() if value is not None and value is not False]
    if given:
        raise UserError(f"{', '.join(given)}: only for --task fetch")
    if args.task == "billiard":
        if args.dataset is not None or args.constant_speed or args.action_beta:
            raise UserError(
                "--dataset, --constant-speed and --action-beta do not apply to billiard"
            )
        options = {"steps": args.steps, "threads": args.sim_threads}
        return {key: value for key, value in options.items() if value is not None}
    check_dataset()
    options = {"steps": args.steps}
    if args.constant_speed:
        options["constant_speed"] = True
    if args.action_beta:
        options["action_beta"] = args.action_beta
    return {key: value for key, value in options.items() if value is not None}


def cmd_generate(args: argparse.Namespace) -> int:
    """Generate a dataset folder (train/val/test .npz + meta.json) with the world's generator."""
    from jobs.generation import GenerateJob, generate

    job = GenerateJob(world=args.task, out=args.out, dataset=args.dataset, sizes=args.sizes,
                      seed=args.seed, options=_generate_options(args))  # fmt: skip
    _set_threads(args.threads)
    bar = _progress_bar(None, f"generate {job.label}", "seq")

    def progress(done: int, total: int, **info: Any) -> None:
        bar.total = total
        bar.update(done - bar.n)
        if "quota" in info:
            quota = {split: f"{have}/{want}" for split, (have, want) in info["quota"].items()}
            bar.set_postfix(episodes=info.get("episodes"), **quota)

    with bar:
        result = generate(job, progress=progress)
    state = f"; {result['state']}" if result.get("state") else ""
    print(f"dataset {result['path']} ({result['label']}, sizes {result['sizes']}{state}): "
          f"{result['summary']}")  # fmt: skip
    if result.get("minari"):
        print(f"Minari export: MINARI_DATASETS_PATH={result['minari']}, ids "
              f"gatelord/fetch-{result['dataset']}/{{train,val,test}}-v0")  # fmt: skip
    return 0


# --- train ----------------------------------------------------------------------------------
def _add_train_parser(sub: Any) -> None:
    from world_models.config import GATE_TYPES

    p = sub.add_parser(
        "train",
        help="train a world model",
        description="Train GateL0RD or a baseline RNN with scheduled sampling (p_i = max(decay^i, "
        "p_min)), Adam and gradient clipping as in supplement B.1; the model with the best "
        "autoregressive validation MSE is kept at --out (written atomically). The default "
        "'short' schedule fits this 2-core machine; 'paper' uses the supplement's epochs. "
        "--regime teacher trains with teacher forcing throughout (Sec. 6.1).",
    )
    p.add_argument("--task", required=True, choices=world_names())
    p.add_argument("--model", required=True, choices=_model_types(), help="model type")
    p.add_argument("--data", required=True, type=Path, help="dataset folder (train/val)")
    p.add_argument(
        "--gen-data",
        type=Path,
        default=None,
        help="generalisation dataset (e.g. RRC D_random); its val split is scored as gen MSE",
    )
    p.add_argument("--seed", type=int, default=0, help="seed for init, batches and sampling")
    p.add_argument("--out", required=True, type=Path, help="checkpoint .pt to write")
    p.add_argument(
        "--schedule",
        choices=SCHEDULE_CHOICES,
        default="short",
        help="short: fits this machine (RRC 300 epochs, Shepherd 80, Fetch 1000 on the grasp "
        "sets and 300 on the diverse set, Billiard 300; default); paper: the supplement's epochs "
        "(RRC 5000, Shepherd 10000, Fetch 5000, Billiard 5000); gap: RRC only, the paper's "
        "settings cut at the shortest length measured to show GateL0RD's generalisation gap "
        "over GRU; plan: Shepherd only, 2500 epochs with p at p_min from epoch 400 (models "
        "that plan: docs/results.md; 60-80 min per model here)",
    )
    p.add_argument(
        "--regime",
        choices=("scheduled", "teacher"),
        default="scheduled",
        help="scheduled: scheduled sampling (default); teacher: teacher forcing at every epoch "
        "(p = 1; Billiard with Table 1's teacher-forcing learning rates)",
    )
    p.add_argument(
        "--snapshots",
        type=_epoch_list,
        default=None,
        help="comma-separated epochs (multiples of the evaluation interval) at which the best "
        "checkpoint so far is also kept as OUT.eN.pt, e.g. 80,300",
    )
    p.add_argument("--epochs", type=_positive_int, default=None, help="override the epochs")
    p.add_argument("--lr", type=float, default=None, help="override the learning rate")
    p.add_argument("--gate-lambda", type=float, default=None, help="override the L0 weight")
    p.add_argument("--ss-decay", type=float, default=None, help="scheduled-sampling decay k")
    p.add_argument(
        "--impl",
        choices=("fused", "reference"),
        default=None,
        help="fused (default) or the per-step reference path",
    )
    p.add_argument("--gate", choices=GATE_TYPES, default=None)
    p.add_argument(
        "--layers",
        type=int,
        choices=(1, 2, 3),
        default=None,
        help="GateL0RD: depth of the g- and r-networks; baselines: stacked cells (default: the "
        "supplement's for the task and dataset, e.g. 3 on the Fetch diverse set, else 1)",
    )
    p.add_argument("--no-init", action="store_true", help="no f_init: h_0 = 0")
    p.add_argument("--train-size", type=_positive_int, default=None, help="use the first N")
    p.add_argument("--val-size", type=_positive_int, default=None, help="use the first N")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run")
    p.add_argument("--threads", type=_positive_int, default=1, help="torch threads (default 1)")
    _add_selection_arguments(p)
    p.set_defaults(func=cmd_train)


def _add_selection_arguments(p: argparse.ArgumentParser) -> None:
    """``gatelord train``'s options of checkpoint selection for planning (jobs.selection)."""
    from core.seeds import SELECTION_SEED, seed_range
    from jobs.selection import DEFAULT_EPISODES

    span = seed_range("selection")
    g = p.add_argument_group(
        "selection for planning",
        "keep the checkpoint that plans a fixed set of validation episodes best (most "
        "successes; a tie goes to the lower validation MSE) instead of the lowest validation "
        "MSE; the episodes' env seeds are SEED * 1000 + i, disjoint from every seed of reported "
        "numbers (docs/planning.md, 'Seed ranges')",
    )
    g.add_argument("--select-plan-every", type=_positive_int, default=None, metavar="N",
                   help="plan the validation episodes every N epochs (a multiple of the "
                   "evaluation interval) and after the last one")  # fmt: skip
    g.add_argument("--select-episodes", type=_positive_int, default=None,
                   metavar="K", help=f"episodes per round (default {DEFAULT_EPISODES})")
    g.add_argument("--select-seed", type=int, default=None,
                   help=f"plan seed of the episodes, {span.first}-{span.last} (default "
                   f"{SELECTION_SEED}: env seeds {SELECTION_SEED * 1000} + i)")  # fmt: skip
    g.add_argument("--select-population", type=_positive_int, default=None,
                   help="iCEM candidates per iteration (default: the task's)")
    g.add_argument("--select-iterations", type=_positive_int, default=None,
                   help="iCEM iterations (default: the task's, 3)")
    g.add_argument("--select-horizon", type=_positive_int, default=None,
                   help="planning horizon (default: the task's)")


def _selection(args: argparse.Namespace):
    """The :class:`~jobs.selection.PlanSelection` of the train options, None without it."""
    from jobs.selection import PlanSelection

    names = ("episodes", "seed", "population", "iterations", "horizon")
    values = {name: getattr(args, f"select_{name}") for name in names}
    given = {name: value for name, value in values.items() if value is not None}
    if args.select_plan_every is None:
        if given:
            flags = ", ".join(f"--select-{n}" for n in given)
            raise UserError(f"{flags}: only with --select-plan-every N")
        return None
    return PlanSelection(every=args.select_plan_every, **given)


def _train_job(args: argparse.Namespace):
    """The :class:`~jobs.training.TrainJob` of ``gatelord train``'s flags."""
    from jobs.training import TrainJob

    model_overrides: dict[str, Any] = {"impl": args.impl} if args.impl else {}
    if args.no_init:
        model_overrides["use_init"] = False
    if args.gate:
        model_overrides["gate"] = args.gate
    if args.layers:
        model_overrides["num_layers"] = args.layers
    train_overrides = {
        key: getattr(args, key)
        for key in ("epochs", "lr", "gate_lambda", "ss_decay", "snapshots")
        if getattr(args, key) is not None
    }
    return TrainJob(
        world=args.task, model=args.model, data=args.data, gen_data=args.gen_data, out=args.out,
        schedule=args.schedule, regime=args.regime, seed=args.seed,
        model_overrides=model_overrides, train_overrides=train_overrides,
        train_size=args.train_size, val_size=args.val_size, resume=args.resume,
        select=_selection(args),
    )  # fmt: skip


def cmd_train(args: argparse.Namespace) -> int:
    """Train a world model with scheduled sampling; keep the best checkpoint atomically."""
    from jobs.training import train

    _set_threads(args.threads)
    job = _train_job(args)
    bar = _progress_bar(None, f"train {args.task}/{args.model}", "epoch")

    def fmt(value: float | None) -> str:
        return "-" if value is None else f"{value:.2e}"

    def progress(p: dict) -> None:
        bar.total = p["epochs"]
        bar.update(p["epoch"] - bar.n)
        bar.set_postfix(
            loss=fmt(p["loss"]), val=fmt(p["val_mse"]), gen=fmt(p.get("gen_mse")),
            gate=fmt(p.get("gate_open_rate")), p=f"{p['teacher_prob']:.3f}",
        )  # fmt: skip

    with bar:
        result = train(job, progress=progress)
    print(
        f"best checkpoint {result['checkpoint']}: epoch {result['best_epoch']}, val MSE "
        f"{result['val_mse']:.3e}, {result['seconds_per_epoch']:.2f} s/epoch"
    )
    selection = result.get("selection")
    if selection is not None:
        print(
            f"selected for planning: {selection.get('successes')}/{selection.get('episodes')} "
            f"episodes; {selection['rounds']} rounds, {selection['select_s']:.1f} s planning vs "
            f"{selection['train_s']:.1f} s training"
        )
    return 0


# --- evaluate -------------------------------------------------------------------------------
def _add_evaluate_parser(sub: Any) -> None:
    p = sub.add_parser(
        "evaluate",
        help="evaluate a checkpoint",
        description="Autoregressive prediction MSE on the test split of --data (and of "
        "--gen-data as 'generalization'), gate openings against the hidden event onsets "
        "(supplement Table 2), latent dimensions used, and optional PNG plots.",
    )
    p.add_argument("--model", required=True, type=Path, help="checkpoint .pt")
    p.add_argument("--data", required=True, type=Path, help="dataset folder (test split)")
    p.add_argument("--gen-data", type=Path, default=None, help="generalisation dataset")
    p.add_argument("--size", type=_positive_int, default=None, help="use the first N sequences")
    p.add_argument(
        "--window",
        type=_count,
        default=None,
        help="inputs after an event onset that still count a gate opening as a hit (default: "
        "the task's, 0 as in the paper for RRC and Shepherd, 2 for the Fetch grasp, 1 for a "
        "Billiard collision)",
    )
    p.add_argument(
        "--lead",
        type=_count,
        default=None,
        help="inputs before an event onset that count a gate opening as a hit (default: the "
        "task's, 0 for RRC, Shepherd and a Billiard collision, 2 for the Fetch grasp)",
    )
    p.add_argument("--json", type=Path, default=None, help="write the scores as JSON")
    p.add_argument(
        "--plots",
        type=Path,
        default=None,
        help="folder for PNGs: latents (h_t - h_0 of example sequences), training curves, and "
        "for Billiard the predicted vs real trajectory with the gate openings (Fig. 16a)",
    )
    p.add_argument(
        "--rerun",
        type=Path,
        default=None,
        help="Billiard: write a Rerun recording (.rrd) of example sequences, predicted vs real "
        "ball with the gate openings, latents and collision flags",
    )
    p.add_argument("--threads", type=_positive_int, default=1, help="torch threads (default 1)")
    p.set_defaults(func=cmd_evaluate)


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Score a checkpoint: autoregressive MSE per split, gate statistics, latent plots."""
    from jobs.evaluation import EvaluateJob, evaluate

    _set_threads(args.threads)
    result = evaluate(EvaluateJob(
        checkpoint=args.model, data=args.data, gen_data=args.gen_data, size=args.size,
        window=args.window, lead=args.lead, json=args.json, plots=args.plots, rerun=args.rerun,
    ))  # fmt: skip
    for name, scores in result["splits"].items():
        line = f"{result['task']} {result['model_type']} {name}: MSE {scores['mse']:.3e}"
        gates = scores.get("gates")
        if gates and gates.get("table"):
            t = gates["table"]
            line += (
                f"; gates vs {result['event']} onset: hits {t['hits']:.3f}, misses "
                f"{t['misses']:.3f}, false alarms {t['false_alarms']:.3f}, correct rejections "
                f"{t['correct_rejections']:.3f}"
            )
        if scores.get("latent"):
            line += f"; latent dims changed {scores['latent'].get('dims_changed')}"
        print(line)
    for member in result.get("members", []):  # an ensemble: the lines above are its mean's
        mses = ", ".join(f"{name} MSE {mse:.3e}" for name, mse in member["mse"].items())
        print(f"  member {member['source']} (seed {member['seed']}): {mses}")
    return 0


# --- plan -----------------------------------------------------------------------------------
def _add_plan_parser(sub: Any) -> None:
    p = sub.add_parser(
        "plan",
        help="plan episodes with iCEM and a world model",
        description="Model-predictive control: at every step the model filters the real history, "
        "iCEM optimises action sequences on the model's predictions, and the env executes the "
        "first action. Prints the success rate with a 95% interval and ms per planning step.",
    )
    p.add_argument("--task", required=True, choices=planning_world_names())
    p.add_argument(
        "--model",
        required=True,
        help="'oracle' (ground-truth simulator), 'random' (random actions) or a checkpoint .pt",
    )
    _add_episode_options(p, episodes=20, planners=_planners(), planner_help="optimizer")
    p.add_argument("--json", type=Path, default=None, help="write results JSON here")
    p.add_argument("--rerun", type=Path, default=None, help="write a Rerun recording (.rrd)")
    p.add_argument(
        "--label",
        default=None,
        help="name of the model in `gatelord table` (default: its model type; an ensemble's "
        "TYPE-ensK[-COST]), e.g. to tell two checkpoints of one type apart",
    )
    _add_ensemble_cost_options(p)
    p.add_argument("--threads", type=_positive_int, default=1, help="torch threads (default 1)")
    p.add_argument(
        "--sim-workers", type=_positive_int, default=None,
        help="--model oracle on fetch: threads of the MuJoCo rollouts (default min(2, CPUs)); "
        "the results are bit-identical for any number",
    )  # fmt: skip
    _add_fast_tanh_option(p)
    p.set_defaults(func=cmd_plan)


def _add_fast_tanh_option(p: argparse.ArgumentParser) -> None:
    """``--fast-tanh`` (``plan``, ``diagnose``)."""
    p.add_argument(
        "--fast-tanh", action="store_true",
        help="checkpoints with a fused rollout (GateL0RD, GRU, LSTM, Elman): compute the "
        "rollouts' tanh with a rational approximation (within 4.1e-7; faster on the compiled "
        "loops), recorded as fast_tanh in the results and as -fasttanh in the default label",
    )  # fmt: skip



def _add_ensemble_cost_options(p: argparse.ArgumentParser) -> None:
    """How an ensemble checkpoint's member costs are aggregated (``plan``, ``diagnose``)."""
    from planner import ENSEMBLE_COSTS

    p.add_argument(
        "--ensemble-cost", choices=ENSEMBLE_COSTS, default="mean",
        help="ensemble checkpoints: the task cost per member, aggregated as the mean (default), "
        "mean + kappa * std ('pessimistic') or one member per candidate ('fixed', PETS TS-inf)",
    )  # fmt: skip
    p.add_argument("--kappa", type=float, default=1.0, help="std weight of 'pessimistic' (1.0)")


def cmd_plan(args: argparse.Namespace) -> int:
    """Plan episodes with iCEM (or a baseline) and a model; print and write the results."""
    from jobs.planning import PlanJob, plan

    _set_threads(args.threads)
    job = PlanJob(
        task=args.task, model=args.model, planner=args.planner, episodes=args.episodes,
        seed=args.seed, population=args.population, horizon=args.horizon,
        iterations=args.iterations, elites=args.elites, label=args.label, json=args.json,
        rerun=args.rerun, ensemble_cost=args.ensemble_cost, kappa=args.kappa,
        sim_workers=args.sim_workers, fast_tanh=args.fast_tanh,
    )  # fmt: skip
    bar = _progress_bar(args.episodes, f"plan {args.task} {Path(args.model).stem}", "ep")
    wins = [0, 0]

    def on_episode(record) -> None:
        wins[0] += int(record.success)
        wins[1] += 1
        bar.update(1)
        bar.set_postfix(success=f"{wins[0]}/{wins[1]} ({wins[0] / wins[1]:.0%})")

    with bar:
        results = plan(job, on_episode=on_episode)
    lo, hi = results["success_ci95"]
    print(
        f"{results['task']} {results['model']} ({results['planner']}): success rate "
        f"{results['success_rate']:.2f} ({results['num_successes']}/{results['num_episodes']}), "
        f"95% CI [{lo:.2f}, {hi:.2f}], {results['ms_per_step']:.1f} ms per planning step"
    )
    if args.rerun:
        logger.info("Rerun recording written to %s (open with `rerun %s`)", args.rerun, args.rerun)
    return 0


# --- diagnose -------------------------------------------------------------------------------
def _add_diagnose_parser(sub: Any) -> None:
    p = sub.add_parser(
        "diagnose",
        help="tell model errors from planner errors in planning episodes",
        description="Plan episodes as `gatelord plan` does and, at every MPC step, replay the "
        "executed plan's best sequence in the ground-truth simulator from the true state: "
        "imagined vs real cost, imagined vs real success, where the predicted observations "
        "diverge. Failed episodes get a verdict: 'model error' (an imagined success that "
        "really fails, the predictions diverging by then; or the oracle, with the same budget "
        "from the true state at t = 0 or at the step of lowest imagined cost, finds a really "
        "succeeding plan that the model rates worse than its own failing best), 'planner "
        "error' (the oracle finds such a plan and the model rates it at least as good as its "
        "own best, which did not look like success), 'both' or 'unclear'. Prints a summary "
        "line and a Markdown table.",
    )
    p.add_argument("--task", required=True, choices=planning_world_names())
    p.add_argument("--model", required=True, help="'oracle' or a checkpoint .pt")
    _add_episode_options(
        p,
        episodes=5,
        planners=[name for name in _planners() if name != "random"],
        planner_help="optimizer (default icem)",
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=0.05,
        help="max |predicted - real| over the observation dims, in observation units, above "
        "which a plan step counts as diverged (default 0.05)",
    )
    p.add_argument("--json", type=Path, default=None, help="write the diagnosis JSON here")
    p.add_argument(
        "--rerun",
        type=Path,
        default=None,
        help="write a Rerun recording (.rrd) with the imagined and the real best plan per step",
    )
    _add_ensemble_cost_options(p)
    _add_fast_tanh_option(p)
    p.add_argument("--threads", type=_positive_int, default=1, help="torch threads (default 1)")
    p.set_defaults(func=cmd_diagnose)


def cmd_diagnose(args: argparse.Namespace) -> int:
    """Plan episodes, replay every best plan on the ground truth, give per-episode verdicts."""
    from core.files import write_json
    from jobs.diagnose import diagnose_task, summary_line, verdict_table

    _set_threads(args.threads)
    bar = _progress_bar(args.episodes, f"diagnose {args.task} {Path(args.model).stem}", "ep")
    counts: dict[str, int] = {}

    def on_episode(episode: dict) -> None:
        counts[episode["verdict"]] = counts.get(episode["verdict"], 0) + 1
        bar.update(1)
        bar.set_postfix({name: n for name, n in sorted(counts.items())})

    with bar:
        results = diagnose_task(
            args.task,
            args.model,
            planner=args.planner,
            episodes=args.episodes,
            seed=args.seed,
            population=args.population,
            horizon=args.horizon,
            iterations=args.iterations,
            elites=args.elites,
            threshold=args.threshold,
            rerun=args.rerun,
            on_episode=on_episode,
            ensemble_cost=args.ensemble_cost,
            kappa=args.kappa,
            fast_tanh=args.fast_tanh,
        )
    print(summary_line(results))
    print(verdict_table(results), end="")
    if args.json:
        logger.info("diagnosis written to %s", write_json(args.json, results))
    if args.rerun:
        logger.info("Rerun recording written to %s (open with `rerun %s`)", args.rerun, args.rerun)
    return 0


# --- refine ---------------------------------------------------------------------------------
def _add_refine_parser(sub: Any) -> None:
    p = sub.add_parser(
        "refine",
        help="fine-tune a world model on the situations its planner visits",
        description="Beyond the paper (jobs/refine.py): per round, plan --episodes "
        "episodes with the current model, replay at every step the executed actions followed "
        "by the best plan and --elites elites on the ground truth from the episode's start "
        "(the data's thresholds), and fine-tune the model for --epochs epochs on the base "
        "training split plus all replayed sequences so far (p at p_min). The rounds' data and "
        "models go to --work; a rerun skips finished rounds. RRC, Shepherd and Fetch (on "
        "whole-episode data such as the diverse set; the MuJoCo replay).",
    )
    p.add_argument("--task", required=True, choices=REFINE_TASKS)
    p.add_argument("--model", required=True, type=Path, help="checkpoint .pt to start from")
    p.add_argument("--data", required=True, type=Path,
                   help="dataset folder the model was trained on (train and val splits)")
    p.add_argument("--out", required=True, type=Path, help="refined checkpoint .pt to write")
    p.add_argument("--work", type=Path, default=None,
                   help="folder of the rounds (default: OUT without suffix + '-refine')")
    p.add_argument("--rounds", type=_positive_int, default=3, help="rounds (default 3)")
    p.add_argument("--episodes", type=_positive_int, default=60,
                   help="planning episodes collected per round (default 60)")
    p.add_argument("--epochs", type=_positive_int, default=60,
                   help="fine-tuning epochs per round (default 60)")
    p.add_argument("--elites", type=_count, default=2,
                   help="elites replayed per step besides the best plan (default 2)")
    p.add_argument("--seed", type=int, default=1000,
                   help="collection plan seed base: round r plans env seeds (SEED + r) * 1000 + i "
                   "(default 1000, away from the seeds evaluations use)")
    p.add_argument("--population", type=_positive_int, default=None,
                   help="collection planner candidates per iteration (default: the task's)")
    p.add_argument("--iterations", type=_positive_int, default=None,
                   help="collection planner iterations (default: the task's)")
    p.add_argument("--threads", type=_positive_int, default=1, help="torch threads (default 1)")
    p.add_argument("--workers", type=_positive_int, default=1,
                   help="Ray tasks that plan and replay each round's episodes, one CPU each "
                   "(default 1: in this process, no Ray); the data are the same for any number")
    p.add_argument("--address", default=None,
                   help="join this Ray cluster (`ray start --head`) instead of a local one")
    p.set_defaults(func=cmd_refine)


def cmd_refine(args: argparse.Namespace) -> int:
    """Collect planning episodes, replay the plans on the ground truth, fine-tune; repeat."""
    from jobs.refine import RefineConfig, refine

    _set_threads(args.threads)
    config = RefineConfig(rounds=args.rounds, episodes=args.episodes, epochs=args.epochs,
                          elites=args.elites, seed=args.seed)  # fmt: skip
    bar = _progress_bar(config.rounds * (config.episodes + config.epochs),
                        f"refine {args.task} {args.model.stem}", "it")  # fmt: skip
    wins: dict[int, list[int]] = {}

    def on_episode(r: int, _i: int, success: bool) -> None:
        won = wins.setdefault(r, [0, 0])
        won[0] += int(success)
        won[1] += 1
        bar.update(1)
        bar.set_postfix(round=r, collected=f"{won[0]}/{won[1]}")

    def on_epoch(r: int, p: dict) -> None:
        bar.update(1)
        val = "-" if p["val_mse"] is None else f"{p['val_mse']:.2e}"
        bar.set_postfix(round=r, loss=f"{p['loss']:.2e}", val=val)

    with bar:
        summary = refine(args.task, args.model, args.data, args.out, config, work=args.work,
                         population=args.population, iterations=args.iterations,
                         on_episode=on_episode, on_epoch=on_epoch, workers=args.workers,
                         address=args.address)  # fmt: skip
    for r in summary["rounds"]:
        print(f"round {r['round']}: collection {r['successes']}/{r['episodes']} succeeded, "
              f"{r['sequences']} sequences; fine-tuned val MSE {r['val_mse']:.3e} "
              f"(epoch {r['best_epoch']}), {r['seconds']:.0f} s")  # fmt: skip
    print(f"refined checkpoint {summary['out']}")
    return 0


# --- table ----------------------------------------------------------------------------------
def _add_table_parser(sub: Any) -> None:
    p = sub.add_parser(
        "table",
        help="success-rate tables from plan results",
        description="Aggregate `gatelord plan --json` files (one per seed) into a Markdown and a "
        "CSV table: success rate mean +/- std over seeds and a pooled 95% interval per task and "
        "model; --plot adds a PNG bar chart. The column 'p (Fisher, vs ref)' is the p-value of "
        "a two-sided Fisher exact test of the row's pooled successes/failures against the "
        "reference row of the same task (shown as 'ref'; in the CSV: columns successes, "
        "reference, p_value, empty on the reference row). The reference is, per task, the row "
        "with the highest pooled success rate (the oracle, when present) unless --reference "
        "names one.",
    )
    p.add_argument(
        "results",
        nargs="+",
        type=Path,
        help="results JSON files, or one `gatelord sweep` output folder (evaluation and "
        "planning tables over seeds, written to FOLDER/tables unless --out is given)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("results/planning"),
        help="output prefix: writes PREFIX.md, PREFIX.csv (default results/planning)",
    )
    p.add_argument("--plot", action="store_true", help="also write PREFIX.png")
    p.add_argument(
        "--reference",
        default=None,
        metavar="MODEL",
        help="model (as in the table's model column, e.g. gatelord or gru; MODEL/PLANNER where "
        "one model has rows for several planners) that every other row of each task is tested "
        "against (default: per task, the row with the highest pooled success rate); an unknown "
        "name is an error that lists the available ones. For a sweep folder: a row label (MODEL "
        "or MODEL-VARIANT, e.g. gru or gatelord-sigmoid), the reference of both the planning "
        "table and FOLDER/tables/comparison.md (each row's mean test and generalisation MSE "
        "against it, Welch's t-test on the log MSE over seeds, seeds on which it is higher; "
        "default there: the task's GateL0RD row)",
    )
    p.add_argument(
        "--success-rate",
        type=float,
        default=0.9,
        metavar="RATE",
        help="for the RL cells of a sweep folder: the training success rate over the last 100 "
        "episodes whose frames to reach are reported and tested (default 0.9)",
    )
    p.add_argument(
        "--tasks",
        type=_names,
        default=None,
        metavar="TASKS",
        help="for a sweep folder: only the cells of these tasks (comma-separated, e.g. shepherd), "
        "in every table, the cost and the notes - one table per task, e.g. with --out "
        "FOLDER/tables/shepherd; an unknown task is an error that lists the ones present",
    )
    p.set_defaults(func=cmd_table)


def cmd_table(args: argparse.Namespace) -> int:
    """Aggregate plan results (or a sweep folder) into Markdown/CSV (and PNG) tables."""
    from jobs.aggregate import is_sweep_folder, table_command
    from jobs.tables import write_tables

    if len(args.results) == 1 and is_sweep_folder(args.results[0]):
        out = None if args.out == Path("results/planning") else args.out  # default OUT/tables
        return table_command(args.results[0], out, reference=args.reference, tasks=args.tasks,
                             success_rate=args.success_rate)
    if args.tasks:
        raise UserError(f"--tasks {','.join(args.tasks)}: only for a `gatelord sweep` folder, "
                        f"not for plan JSON files ({args.results[0]}, ...)")

    written = write_tables(args.results, args.out, with_plot=args.plot, reference=args.reference)
    print(written["md"].read_text(), end="")
    for kind, path in written.items():
        logger.info("wrote %s table %s", kind, path)
    return 0


# --- sweep ----------------------------------------------------------------------------------
_SWEEP_DESCRIPTION = """\
Run a grid of tasks x model types x seeds x named variants. Every cell trains a
world model, evaluates it and (with --plan-episodes) plans with it, into
OUT/TASK-MODEL-VARIANT-sSEED/ (log: OUT/logs/NAME.log). A rerun skips finished
cells, redoes cells whose settings changed (only the stages that changed) or
whose files are partial, and resumes an interrupted training (such cells run
first); Ctrl-C or SIGTERM stops cleanly. Cells run as Ray tasks (one CPU each; a cell whose
worker dies is retried) or one after another in this process. At the end the
evaluation and planning tables are written to OUT/tables (again: `gatelord table
OUT`)."""

_SWEEP_EPILOG = """\
examples:
  gatelord sweep --tasks rrc --models gatelord,gru --seeds 0,1 --data data/rrc-time \\
      --gen-data data/rrc-random --out runs/sweeps/demo --epochs 20 --plan-episodes 5
  gatelord sweep --config sweeps/smoke.toml --backend local
  gatelord sweep --config sweeps/smoke.toml --dry-run    # cells and their state

on a Ray cluster (project installed and data + OUT at the same paths on every machine):
  ray start --head --port 6379 --num-cpus 16 --disable-usage-stats   # head machine
  ray start --address HEAD_IP:6379 --num-cpus 16                      # every other one
  gatelord sweep --config sweeps/smoke.toml --address HEAD_IP:6379

TOML file (--config; the command line overrides it):
  [grid]      tasks = ["rrc"], models = ["gatelord", "gru"], seeds = "0-4", out = "DIR"
  [data]      rrc = "data/rrc-time"        (dataset per task; [gen_data] likewise)
  [settings]  every cell: epochs = 300, plan_episodes = 5, lr = 0.005, ...
  [variants.NAME]  settings of one named variant, e.g. gate = "sigmoid"; optional
              models = [...] / tasks = [...] restrict it to part of the grid
  [run]       backend, workers, address, retries, reuse = ["OTHER_SWEEP_DIR", ...]

RL cells (docs/rl.md, "Sweeps"): [grid] envs = ["MiniGrid-DoorKey-8x8-v0", ...] instead of
tasks, models from gatelord, lstm, gru; setting keys: the PPOConfig fields (frames, lr,
num_envs, ...), zero_shot, zero_shot_every, zero_shot_episodes, eval_episodes, eval_seed,
checkpoint_every; a table value {ENV = value} is per environment. E.g.:
  gatelord sweep --config sweeps/minigrid.toml --envs MiniGrid-DoorKey-8x8-v0 --seeds 0-4
  gatelord sweep --config sweeps/minigrid.toml --set frames=100000 --dry-run

setting keys (TOML and --set): ModelConfig fields (gate, gate_noise_std, output_gate,
gate_penalty, use_init, num_layers, latent_dim, impl, ...), TrainConfig fields (epochs,
lr, gate_lambda, p_min, ss_decay, batch_size, eval_every, ...), schedule, no_init,
no_output_gate, gate_noise, data, gen_data, train_size, val_size, eval_size,
plan_episodes, plan_seed, planner, population, horizon, iterations, elites.
The full description: jobs/sweep.py (module docstring)."""


def _add_sweep_parser(sub: Any) -> None:
    """The ``sweep`` subcommand: its grid, settings and run options."""
    p = sub.add_parser(
        "sweep",
        help="run a grid of train -> evaluate -> plan cells (locally or on Ray)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=_SWEEP_DESCRIPTION,
        epilog=_SWEEP_EPILOG,
    )
    grid = p.add_argument_group("grid")
    _add_sweep_grid_options(grid)
    grid.add_argument(
        "--envs", type=_names, default=None,
        help="comma-separated MiniGrid environment ids: a grid of RL cells (PPO agents, "
        "--models gatelord,lstm,gru) instead of --tasks",
    )  # fmt: skip
    settings = p.add_argument_group("settings (override the file's, variants included)")
    settings.add_argument("--epochs", type=_positive_int, default=None, help="training epochs")
    settings.add_argument(
        "--schedule",
        choices=SCHEDULE_CHOICES,
        default=None,
        help="training schedule (see `gatelord train --help`)",
    )
    settings.add_argument(
        "--plan-episodes",
        type=_count,
        default=None,
        metavar="K",
        help="plan K episodes with every trained model (default 0: no planning)",
    )
    settings.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any setting key (e.g. lr=0.001, gate=sigmoid, no_init=true, eval_size=500)",
    )
    _add_sweep_run_options(p.add_argument_group("run"))
    p.set_defaults(func=cmd_sweep)


def _add_sweep_grid_options(grid: Any, out: bool = True) -> None:
    grid.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE.toml",
        help="grid file (sweeps/*.toml); the options below override it",
    )
    grid.add_argument(
        "--tasks", type=_names, default=None,
        help=f"comma-separated worlds: {','.join(world_names())}",
    )  # fmt: skip
    grid.add_argument(
        "--models",
        type=_names,
        default=None,
        help=f"comma-separated model types: {','.join(_model_types())}",
    )
    grid.add_argument("--seeds", default=None, help="seeds: 0,1,2 or 0-19")
    grid.add_argument(
        "--variants",
        type=_names,
        default=None,
        help="run only these variants of the --config file (comma-separated)",
    )
    grid.add_argument(
        "--data",
        action="append",
        default=[],
        metavar="[TASK=]DIR",
        help="dataset folder (train/val/test); TASK=DIR for one task of several; repeatable",
    )
    grid.add_argument(
        "--gen-data",
        action="append",
        default=[],
        metavar="[TASK=]DIR",
        help="generalisation dataset (val: gen MSE in training; test: evaluated)",
    )
    if out:
        grid.add_argument("--out", type=Path, default=None, help="sweep folder")


def _add_sweep_run_options(run: Any) -> None:
    run.add_argument(
        "--backend",
        choices=("ray", "local"),
        default=None,
        help="ray (default when installed) or local (one cell after another)",
    )
    run.add_argument(
        "--workers",
        type=_positive_int,
        default=None,
        help="CPUs of the local Ray cluster = cells at once (default: all cores)",
    )
    run.add_argument(
        "--address",
        default=None,
        help="join a running Ray cluster (`ray start --head`), e.g. HOST:6379",
    )
    run.add_argument(
        "--retries",
        type=_count,
        default=None,
        help="Ray retries of a cell whose worker died (default 2)",
    )
    run.add_argument(
        "--reuse",
        action="append",
        default=None,
        metavar="DIR",
        help="another sweep folder: cells done there with the same settings are copied in "
        "instead of run (repeatable; replaces [run] reuse of the file)",
    )
    run.add_argument(
        "--dry-run",
        action="store_true",
        help="list the cells and their state (done/stale/partial/new); run nothing",
    )
    run.add_argument("--no-tables", action="store_true", help="do not write OUT/tables at the end")


def _sweep_spec(args: argparse.Namespace):
    """The :class:`~jobs.grid.SweepSpec` of ``--config`` (if any) with the flags on top."""
    import dataclasses

    from jobs.grid import (
        SweepError,
        SweepSpec,
        load_sweep_file,
        parse_path_map,
        parse_seeds,
        parse_setting,
    )

    overrides: dict[str, Any] = dict(parse_setting(text) for text in args.set)
    for key in ("epochs", "schedule", "plan_episodes"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    cli = SweepSpec(
        tasks=args.tasks,
        models=args.models,
        seeds=parse_seeds(args.seeds) if args.seeds is not None else None,
        data=parse_path_map(args.data, "--data"),
        gen_data=parse_path_map(args.gen_data, "--gen-data"),
        overrides=overrides,
        out=str(args.out) if args.out is not None else None,
        envs=getattr(args, "envs", None),
        run={
            "backend": args.backend,
            "workers": args.workers,
            "address": args.address,
            "retries": args.retries,
            "reuse": args.reuse,
        },
    )
    spec = load_sweep_file(args.config).merged(cli) if args.config else cli
    if args.variants:
        if not spec.variants:
            raise SweepError("--variants needs a --config file that defines [variants.NAME]")
        unknown = [v for v in args.variants if v not in spec.variants]
        if unknown:
            raise SweepError(
                f"--variants: unknown {', '.join(map(repr, unknown))}; the file defines "
                f"{', '.join(spec.variants)}"
            )
        spec = dataclasses.replace(spec, variants={v: spec.variants[v] for v in args.variants})
    return spec


def cmd_sweep(args: argparse.Namespace) -> int:
    """``gatelord sweep``: 0 all done, 1 some failed, 130 after Ctrl-C, 143 after SIGTERM."""
    import dataclasses

    from jobs.sweep import default_backend, sweep_command

    spec = _sweep_spec(args)
    backend = spec.run.get("backend") or default_backend()
    if backend == "local" and args.workers is None and args.address is None:
        # the file's Ray options do not apply to a local run
        spec = dataclasses.replace(spec, run={**spec.run, "workers": None, "address": None})
    return sweep_command(spec, dry_run=args.dry_run, tables=not args.no_tables)


# --- ensemble -------------------------------------------------------------------------------
def _add_ensemble_parser(sub: Any) -> None:
    p = sub.add_parser(
        "ensemble",
        help="combine K checkpoints of one world into an ensemble checkpoint",
        description="Writes one ensemble .pt from member checkpoints (same world and config, "
        "other weights), or from the cells of a sweep folder (--sweep DIR with the grid of one "
        "task, model type and variant; --train runs those cells first, locally or on Ray). "
        "plan, diagnose and evaluate take the file like any checkpoint.",
    )
    p.add_argument("members", nargs="*", type=Path, help="member checkpoint files")
    p.add_argument("--out", dest="ensemble_out", type=Path, required=True, help="ensemble .pt")
    p.add_argument("--sweep", type=Path, default=None, help="sweep folder of the members' cells")
    p.add_argument("--train", action="store_true", help="run the --sweep cells first")
    _add_sweep_grid_options(p.add_argument_group("the members' cells (with --sweep)"), out=False)
    p.add_argument("--epochs", type=_positive_int, default=None, help="training epochs")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a setting")
    _add_sweep_run_options(p.add_argument_group("run (with --train)"))
    p.set_defaults(func=cmd_ensemble, schedule=None, plan_episodes=None)


def cmd_ensemble(args: argparse.Namespace) -> int:
    """Build an ensemble checkpoint; print its members."""
    from jobs.ensemble import EnsembleJob, build_ensemble

    spec = None
    if args.sweep is not None:
        spec = _sweep_spec(argparse.Namespace(**{**vars(args), "out": args.sweep}))
    elif args.train or args.dry_run:
        raise UserError("--train and --dry-run need --sweep DIR (the members' cells)")
    if args.dry_run:  # the cells' states, as gatelord sweep --dry-run lists them
        from jobs.sweep import sweep_command

        return sweep_command(spec, dry_run=True)
    job = EnsembleJob(out=args.ensemble_out, members=tuple(args.members), sweep=args.sweep,
                      spec=spec, train=args.train)  # fmt: skip
    result = build_ensemble(job)
    print(f"{result['out']}: {len(result['members'])} {result['model_type']} members of "
          f"{result['task']}, seeds {[m['seed'] for m in result['members']]}")
    return 0


# --- fetch-policy -----------------------------------------------------------------------------
def _add_fetch_policy_parser(sub: Any) -> None:
    from jobs.generation import DEFAULT_FETCH_POLICY

    p = sub.add_parser(
        "fetch-policy",
        help="build the Fetch data policy (APEX-style expert + distillation)",
        description="Distil the policy that `generate --task fetch` runs from the guided iCEM "
        "expert on the MuJoCo ground truth (jobs/fetch_policy.py: behaviour-cloning "
        "bootstrap, expert episodes, DAgger relabelling; about 40 min on one core) and write it "
        "as a weights-only checkpoint with its report (expert and policy success rates).",
    )
    p.add_argument("--out", type=Path, default=DEFAULT_FETCH_POLICY, help="checkpoint to write")
    p.add_argument("--seed", type=int, default=0, help="seed of the training episodes (0-7)")
    p.set_defaults(func=cmd_fetch_policy)


def cmd_fetch_policy(args: argparse.Namespace) -> int:
    """Build the Fetch data policy and print its report."""
    from jobs.fetch_policy import FetchPolicyConfig, build_fetch_policy

    _set_threads(1)
    config = FetchPolicyConfig(out=args.out, seed=args.seed, progress=sys.stderr.isatty())
    report = build_fetch_policy(config)
    print(json.dumps(report.get("summary", report), indent=2, default=str))
    logger.info("wrote %s", args.out)
    return 0


# --- rl -------------------------------------------------------------------------------------
RL_CELLS = ("gatelord", "lstm", "gru")  # rl.model.CELLS


def _add_rl_parser(sub: Any) -> None:
    p = sub.add_parser(
        "rl", help="train and evaluate PPO agents in MiniGrid (LSTM, GRU or GateL0RD cell)",
        description="Reinforcement learning in MiniGrid with a recurrent PPO actor-critic "
        "(jobs/rl.py, rl/): `rl train` trains and checkpoints (resumable), `rl evaluate` "
        "reports success rate, mean reward and gate openings, also on another env id.",
    )
    rl_sub = p.add_subparsers(dest="rl_command", required=True, metavar="ACTION")
    t = rl_sub.add_parser("train", help="train an agent (resumes a folder of the same settings)")
    t.add_argument("--env", default="MiniGrid-DoorKey-5x5-v0", help="MiniGrid env id")
    t.add_argument("--cell", choices=RL_CELLS, default="gatelord", help="recurrent cell")
    t.add_argument("--frames", type=_positive_int, default=200_000, help="frames to train for")
    t.add_argument("--seed", type=int, default=0, help="seed of model, sampling and envs")
    t.add_argument("--out", type=Path, required=True, help="output folder (policy.pt, log.json)")
    t.add_argument("--lr", type=float, default=None, help="Adam learning rate (default 1e-3)")
    t.add_argument("--envs", type=_positive_int, default=None, help="parallel envs (16)")
    t.add_argument("--adam-eps", type=_positive_float, default=None,
                   help="Adam's epsilon (default 1e-4, supplement B.6; torch-ac and "
                        "rl-starter-files use 1e-8)")
    t.add_argument("--max-grad-norm", type=_positive_float, default=None,
                   help="gradient-norm clip (default 0.1, supplement B.6)")
    t.add_argument("--checkpoint-every", type=_positive_int, default=10,
                   help="updates between checkpoints")
    t.add_argument("--zero-shot-env", default=None, metavar="ID",
                   help="also evaluate the current policy on this env id during training "
                   "(zero-shot transfer over training, into log.json's rows)")
    t.add_argument("--zero-shot-every", type=_positive_int, default=None, metavar="N",
                   help="updates between the zero-shot evaluations (default 10)")
    t.add_argument("--zero-shot-episodes", type=_positive_int, default=None, metavar="K",
                   help="episodes per zero-shot evaluation (default 20; episode k seeded "
                   "1e9 + k)")
    t.set_defaults(func=cmd_rl_train)
    e = rl_sub.add_parser("evaluate", help="evaluate a trained agent")
    e.add_argument("--policy", type=Path, required=True, help="training folder or its policy.pt")
    e.add_argument("--env", default=None, help="env id (default: the one trained on)")
    e.add_argument("--episodes", type=_positive_int, default=100, help="episodes to run")
    e.add_argument("--seed", type=int, default=1_000_000, help="episode k is seeded seed + k")
    e.add_argument("--argmax", action="store_true", help="most likely action, not sampled")
    e.add_argument("--json", type=Path, default=None, help="also write the results here")
    e.add_argument("--video", "--gif", dest="video", type=Path, default=None,
                   help="also write the first --video-episodes episodes as a video: an "
                   "animated GIF (.gif) or an MP4 (.mp4, needs the video extra)")
    e.add_argument("--rerun", type=Path, default=None,
                   help="also write the first --video-episodes episodes as a Rerun recording "
                   "(.rrd: frames, the agent's view, actions, rewards, GateL0RD's gates)")
    e.add_argument("--video-episodes", "--gif-episodes", dest="video_episodes",
                   type=_positive_int, default=3, help="episodes in the video and recording")
    e.set_defaults(func=cmd_rl_evaluate)
    c = rl_sub.add_parser("plot", help="learning curves of training runs (mean +/- std)")
    c.add_argument("runs", nargs="+", type=Path, help="training folders (grouped by env, cell)")
    c.add_argument("--out", type=Path, required=True, help="PNG to write")
    c.set_defaults(func=cmd_rl_plot)


def cmd_rl_train(args: argparse.Namespace) -> int:
    """Train a MiniGrid agent with a tqdm bar (frames/s, return, success)."""
    from jobs.rl import RLTrainJob, ppo_config, train_rl

    _set_threads(1)
    zero_shot_flags = {"zero_shot_every": args.zero_shot_every,
                       "zero_shot_episodes": args.zero_shot_episodes}
    if args.zero_shot_env is None and any(v is not None for v in zero_shot_flags.values()):
        raise UserError("--zero-shot-every and --zero-shot-episodes: only with --zero-shot-env")
    config = ppo_config(env_id=args.env, cell=args.cell, frames=args.frames, seed=args.seed,
                        lr=args.lr, num_envs=args.envs, adam_eps=args.adam_eps,
                        max_grad_norm=args.max_grad_norm)
    bar = _progress_bar(config.frames, f"rl {config.cell} {config.env_id}", unit="frame")
    zero_shot: dict = {}

    def on_update(row: dict) -> None:
        bar.n = min(row["frames"], config.frames)
        if "zero_shot" in row:  # the latest zero-shot success stays on the bar
            zero_shot["zero_shot"] = f"{row['zero_shot']['success']:.2f}"
        bar.set_postfix(fps=f"{row['fps']:.0f}", ret=f"{row['return']:.2f}",
                        success=f"{row['success']:.2f}", **zero_shot)

    job = RLTrainJob(out=args.out, ppo=config, checkpoint_every=args.checkpoint_every,
                     zero_shot_env=args.zero_shot_env,
                     **{k: v for k, v in zero_shot_flags.items() if v is not None})
    try:
        summary = train_rl(job, on_update)
    finally:
        bar.close()
    print(json.dumps(summary, indent=2))
    return 0


def cmd_rl_evaluate(args: argparse.Namespace) -> int:
    """Evaluate a trained MiniGrid agent and print the statistics."""
    from core.files import write_json
    from jobs.rl import RLEvaluateJob, evaluate_rl

    _set_threads(1)
    if args.video is not None:
        from jobs.rl import check_video_path

        check_video_path(args.video)  # before the evaluation
    result = evaluate_rl(RLEvaluateJob(policy=args.policy, env_id=args.env,
                                       episodes=args.episodes, seed=args.seed,
                                       argmax=args.argmax))
    if args.json is not None:
        write_json(args.json, result)
    print(json.dumps({k: v for k, v in result.items() if k != "returns"}, indent=2))
    if args.video is not None or args.rerun is not None:
        from jobs.rl import record_episodes

        rec = record_episodes(args.policy, args.video, rerun=args.rerun, env_id=args.env,
                              episodes=args.video_episodes, seed=args.seed, argmax=args.argmax)
        for path in (rec["path"], rec["rerun"]):
            if path is not None:
                logger.info("wrote %s (%d frames)", path, rec["frames"])
    return 0

def cmd_rl_plot(args: argparse.Namespace) -> int:
    """Plot success rate and mean reward against frames, mean +/- std over seeds."""
    from jobs.rl import learning_curves, plot_learning_curves

    curves = learning_curves(args.runs)
    plot_learning_curves(curves, args.out)
    for name, curve in curves.items():
        print(f"{name}: seeds {curve['seeds']}, final success {curve['success_mean'][-1]:.2f}, "
              f"return {curve['return_mean'][-1]:.3f} at {curve['frames'][-1]} frames")
        for env, zs in curve.get("zero_shot", {}).items():
            print(f"  zero-shot on {env}: seeds {zs['seeds']}, success "
                  f"{zs['success_mean'][-1]:.2f}, reward {zs['reward_mean'][-1]:.3f} at "
                  f"{zs['frames'][-1]} frames")
    logger.info("wrote %s", args.out)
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
    for add in (
        _add_generate_parser, _add_train_parser, _add_evaluate_parser, _add_plan_parser,
        _add_diagnose_parser, _add_refine_parser, _add_table_parser, _add_sweep_parser,
        _add_fetch_policy_parser,
        _add_ensemble_parser,
        _add_rl_parser,
    ):  # fmt: skip
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``gatelord`` command line; returns the exit code."""
    os.environ.setdefault("RERUN_DISABLE_ANALYTICS", "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING if args.quiet else (logging.DEBUG if args.verbose else logging.INFO)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)  # MuJoCo's EGL import chatter
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (UserError, ValueError, FileNotFoundError, PermissionError, FolderLocked) as err:
        if args.debug:
            raise
        print(f"gatelord {args.command}: error: {err}", file=sys.stderr)
        return getattr(err, "exit_code", 2)


if __name__ == "__main__":
    sys.exit(main())
