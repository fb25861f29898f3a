"""The ``gatelord`` command: generate | train | evaluate | plan | diagnose | refine | table.

Each subcommand parses flags, builds a config, seeds, and calls one library function; all of
them can be called in-process as ``main([...])``. Exit codes: 0 success, 1 runtime failure,
2 bad input (shown as one line; ``--debug`` shows the traceback).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from core.locks import FolderLocked
from jobs.argtypes import count as _count
from jobs.argtypes import names as _names
from jobs.argtypes import positive_int as _positive_int

logger = logging.getLogger("gatelord")

TASK_CHOICES = ("rrc", "shepherd", "fetch")  # tasks with planning
MODEL_TASK_CHOICES = (*TASK_CHOICES, "billiard")  # tasks with data and world models
DEFAULT_FETCH_POLICY = Path("checkpoints/fetch-policy.pt")  # relative to the working directory
MODEL_CHOICES = ("gatelord", "lstm", "gru", "elman", "crnn")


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
def cmd_generate(args: argparse.Namespace) -> int:
    """Generate a balanced dataset folder (train/val/test .npz + meta.json)."""
    from environments.datasets import DEFAULT_POLICY, POLICIES, GenerateConfig, generate_dataset

    if args.task == "fetch":
        return _generate_fetch(args)
    fetch_only = [
        flag
        for flag, value in (
            ("--policy", args.policy),
            ("--rebuild-policy", args.rebuild_policy),
            ("--grasp-criterion", args.grasp_criterion),
            ("--workers", args.workers),
            ("--address", args.address),
            ("--backend", args.backend),
            ("--max-episodes", args.max_episodes),
            ("--shard-episodes", args.shard_episodes),
            ("--noise-scales", args.noise_scales),
            ("--format", args.format),
            ("--keep-shards", args.keep_shards),
            ("--expert-share", args.expert_share is not None),
        )
        if value
    ]
    if fetch_only:
        raise UserError(f"{', '.join(fetch_only)}: only for --task fetch")
    if args.task == "billiard":
        return _generate_billiard(args)
    if args.dataset is not None and args.dataset not in POLICIES[args.task]:
        raise UserError(
            f"--dataset for {args.task} must be one of {POLICIES[args.task]}, got {args.dataset!r}"
        )
    policy = args.dataset or DEFAULT_POLICY[args.task]
    try:
        config = GenerateConfig(
            task=args.task,
            policy=policy,
            sizes=args.sizes,
            seed=args.seed,
            steps=args.steps,
            constant_speed=args.constant_speed,
            action_beta=args.action_beta,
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


def _fetch_policy_path(args: argparse.Namespace) -> Path:
    """The data policy checkpoint: ``--policy``, else the default; rebuilt if asked."""
    path = args.policy if args.policy is not None else DEFAULT_FETCH_POLICY
    if args.rebuild_policy:
        from environments.fetch_policy import build_policy

        logger.info("building the data policy %s (environments/fetch_policy.py)", path)
        build_policy(path, seed=args.seed, progress=sys.stderr.isatty())
    elif not path.is_file():
        if args.policy is not None:
            raise UserError(f"--policy {path} does not exist")
        raise UserError(
            f"no data policy at {path}: pass --policy PATH, or --rebuild-policy to build it "
            "(distilled from the APEX-style expert, environments/fetch_policy.py; takes hours)"
        )
    return path


def _generate_fetch(args: argparse.Namespace) -> int:
    """``generate --task fetch``: sharded, resumable generation with the data policy."""
    import time

    from environments import fetch_data as fd

    dataset = args.dataset or "diverse"
    if dataset not in fd.DATASETS:
        raise UserError(f"--dataset for fetch must be one of {fd.DATASETS}, got {dataset!r}")
    if args.steps is not None:
        raise UserError(f"--steps: Fetch episodes have {fd.EPISODE_STEPS} steps (fixed)")
    if args.constant_speed or args.action_beta:
        raise UserError("--constant-speed and --action-beta are Shepherd options")
    workers = args.workers or 1
    backend = args.backend or ("ray" if workers > 1 or args.address else "local")
    if backend == "local" and (workers > 1 or args.address):
        raise UserError("--workers > 1 and --address need --backend ray")
    share = fd.EXPERT_SHARE[dataset] if args.expert_share is None else args.expert_share
    try:
        config = fd.FetchDataConfig(
            dataset=dataset,
            sources=fd.policy_sources(_fetch_policy_path(args), expert_share=share),
            sizes=args.sizes,
            seed=args.seed,
            grasp_criterion=args.grasp_criterion or "contact",
            noise_scales=args.noise_scales,
            shard_episodes=args.shard_episodes or fd.SHARD_EPISODES,
            max_episodes=args.max_episodes,
        )
    except fd.FetchDataError as err:
        raise UserError(str(err)) from None
    _set_threads(args.threads)
    logger.info(
        "generating fetch/%s sizes=%s into %s (%s backend, %d worker(s))",
        dataset, config.sizes, args.out, backend, workers,
    )  # fmt: skip
    bar = _progress_bar(sum(config.sizes), f"generate fetch/{dataset}", "seq")

    def progress(p: dict) -> None:
        bar.update(p["sequences"] - bar.n)
        quota = {split: f"{have}/{want}" for split, (have, want) in p["quota"].items()}
        bar.set_postfix(episodes=p["episodes"], **quota)

    start = time.perf_counter()
    try:
        with bar:
            result = fd.generate_fetch_dataset(
                config,
                args.out,
                backend=backend,
                workers=workers,
                address=args.address,
                progress=progress,
                keep_shards=args.keep_shards,
                minari=args.format == "minari",
            )
    except fd.FetchDataError as err:
        raise UserError(str(err)) from None
    from environments.datasets import load_meta

    meta = load_meta(result.path)
    summary = {
        split: {k: s[k] for k in ("sequences", "episodes_simulated", "yield")}
        | s["simulated_episodes"]
        for split, s in meta["statistics"].items()
    }
    logger.info("wrote %s in %.1f s", result.path, time.perf_counter() - start)
    state = f"{result.shards_generated} shards simulated, {result.shards_reused} reused"
    state = "up to date" if result.up_to_date else state
    print(f"dataset {result.path} (fetch/{dataset}, sizes {config.sizes}; {state}): {summary}")
    if args.format == "minari":
        print(f"Minari export: MINARI_DATASETS_PATH={result.path / 'minari'}, ids "
              f"gatelord/fetch-{dataset}/{{train,val,test}}-v0")  # fmt: skip
    return 0


def _generate_billiard(args: argparse.Namespace) -> int:
    """``generate --task billiard``: shots rolled out with ``mujoco.rollout``."""
    import time

    from environments import billiard_data as bd
    from environments.datasets import load_meta

    if args.dataset is not None or args.constant_speed or args.action_beta:
        raise UserError("--dataset, --constant-speed and --action-beta do not apply to billiard")
    try:
        config = bd.BilliardDataConfig(
            sizes=args.sizes or bd.DEFAULT_SIZES, seed=args.seed,
            steps=args.steps or bd.bb.STEPS, threads=args.sim_threads,
        )  # fmt: skip
    except ValueError as err:
        raise UserError(str(err)) from None
    logger.info("generating billiard sizes=%s into %s", config.sizes, args.out)
    bar = _progress_bar(sum(config.sizes), "generate billiard", "seq")
    start = time.perf_counter()
    with bar:
        out = bd.generate_billiard_dataset(
            config, args.out, progress=lambda done, _total: bar.update(done - bar.n)
        )
    stats = load_meta(out)["statistics"]
    logger.info("wrote %s in %.1f s", out, time.perf_counter() - start)
    print(f"dataset {out} (billiard, sizes {config.sizes}): {stats}")
    return 0


# --- train --------------------------------------------------------------------------------
def _load_sequences(folder: Path, split: str, task: str):
    """One split of a dataset folder as ``SequenceData``, checking the dataset's task."""
    from environments.datasets import load_meta, load_split
    from world_models.data import SequenceData

    meta = load_meta(folder)
    if meta["task"] != task:
        raise UserError(f"dataset {folder} is for task {meta['task']!r}, not {task!r}")
    return SequenceData.from_arrays(load_split(folder, split, meta)), meta


def cmd_train(args: argparse.Namespace) -> int:
    """Train a world model with scheduled sampling; keep the best checkpoint atomically."""
    import dataclasses

    from world_models.config import default_model_config
    from world_models.model import build_model
    from world_models.train import default_train_config, train

    _set_threads(args.threads)
    train_data, meta = _load_sequences(args.data, "train", args.task)
    val_data, _ = _load_sequences(args.data, "val", args.task)
    gen_data = _load_sequences(args.gen_data, "val", args.task)[0] if args.gen_data else None
    if args.train_size:
        train_data = train_data.subset(slice(0, args.train_size))
    if args.val_size:
        val_data = val_data.subset(slice(0, args.val_size))
        gen_data = gen_data.subset(slice(0, args.val_size)) if gen_data is not None else None
    overrides = {"impl": args.impl} if args.impl else {}
    if args.no_init:
        overrides["use_init"] = False
    if args.gate:
        overrides["gate"] = args.gate
    if args.layers:
        overrides["num_layers"] = args.layers
    dataset = meta.get("dataset")
    model_config = default_model_config(args.task, args.model, dataset, **overrides)
    train_overrides = {
        k: v
        for k, v in (
            ("epochs", args.epochs),
            ("lr", args.lr),
            ("gate_lambda", args.gate_lambda),
            ("ss_decay", args.ss_decay),
            ("snapshots", args.snapshots),
        )
        if v is not None
    }
    config = default_train_config(
        args.task, args.model, args.schedule, dataset, args.regime, seed=args.seed,
        **train_overrides
    )
    import torch

    torch.manual_seed(args.seed)
    model = build_model(model_config)
    logger.info(
        "training %s on %s (%s) -> %s; %s",
        args.model,
        args.data,
        meta.get("policy", meta.get("dataset")),
        args.out,
        dataclasses.asdict(config),
    )
    bar = _progress_bar(config.epochs, f"train {args.task}/{args.model}", "epoch")

    def progress(p: dict) -> None:
        bar.update(p["epoch"] - bar.n)

        def fmt(v):
            return "-" if v is None else f"{v:.2e}"

        bar.set_postfix(
            loss=fmt(p["loss"]),
            val=fmt(p["val_mse"]),
            gen=fmt(p.get("gen_mse")),
            gate=fmt(p.get("gate_open_rate")),
            p=f"{p['teacher_prob']:.3f}",
        )

    with bar:
        result = train(
            model,
            train_data,
            val_data,
            config,
            out=args.out,
            task=args.task,
            resume=args.resume,
            progress=progress,
            gen_data=gen_data,
        )
    print(
        f"best checkpoint {result.checkpoint}: epoch {result.best_epoch}, val MSE "
        f"{result.best_val_mse:.3e}, {result.seconds_per_epoch:.2f} s/epoch"
    )
    return 0


# --- evaluate -------------------------------------------------------------------------------
def cmd_evaluate(args: argparse.Namespace) -> int:
    """Score a checkpoint: autoregressive MSE per split, gate statistics, latent plots."""
    from environments.datasets import load_meta
    from world_models.checkpoint import load_checkpoint
    from world_models.evaluate import DEFAULT_EVENTS, evaluate_model

    _set_threads(args.threads)
    task = load_meta(args.data)["task"]
    model, ckpt = load_checkpoint(args.model, task=task)
    model.eval()
    splits = {"test": _load_sequences(args.data, "test", task)[0]}
    if args.gen_data:
        splits["generalization"] = _load_sequences(args.gen_data, "test", task)[0]
    if args.size:
        splits = {k: v.subset(slice(0, args.size)) for k, v in splits.items()}
    event = DEFAULT_EVENTS[task]
    result = evaluate_model(model, splits, event=event, task=task, checkpoint=Path(args.model),
                            window=args.window, lead=args.lead)
    for name, scores in result["splits"].items():
        line = f"{task} {model.config.model_type} {name}: MSE {scores['mse']:.3e}"
        gates = scores.get("gates")
        if gates and gates.get("table"):
            t = gates["table"]
            line += (
                f"; gates vs {event} onset: hits {t['hits']:.3f}, misses {t['misses']:.3f}, "
                f"false alarms {t['false_alarms']:.3f}, correct rejections "
                f"{t['correct_rejections']:.3f}"
            )
        if scores.get("latent"):
            line += f"; latent dims changed {scores['latent'].get('dims_changed')}"
        print(line)
    if args.json:
        from jobs.planning import write_json

        write_json(result, args.json)
        logger.info("wrote %s", args.json)
    from world_models.plots import example_sequences

    data = splits.get("generalization", splits["test"])
    examples = example_sequences(task, data, event)
    if args.plots:
        from world_models.plots import plot_latents, plot_training_curves, plot_trajectory

        args.plots.mkdir(parents=True, exist_ok=True)
        path = plot_latents(model, data, examples[:3], args.plots / "latents.png", event=event)
        logger.info("wrote %s", path)
        if model.config.obs_dim == 2:
            path = plot_trajectory({model.config.model_type: model}, data, examples[0],
                                   args.plots / "trajectory.png")
            logger.info("wrote %s", path)
        history = ckpt.get("summary", {}).get("history")
        if history:
            logger.info("wrote %s", plot_training_curves(history, args.plots / "training.png"))
    if args.rerun:
        if model.config.obs_dim != 2:
            raise UserError(f"--rerun draws 2D observations (Billiard Ball); task {task!r} has "
                            f"{model.config.obs_dim}")
        from jobs.prediction_view import record_predictions

        path = record_predictions(model, data, examples, args.rerun)
        logger.info("wrote %s (open it with: rerun %s)", path, path)
    return 0


# --- plan -----------------------------------------------------------------------------------
def cmd_plan(args: argparse.Namespace) -> int:
    """Plan episodes with iCEM (or a baseline) and a model; print and write the results."""
    from jobs.planning import plan_task, write_json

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
            label=args.label,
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


# --- diagnose -------------------------------------------------------------------------------
def cmd_diagnose(args: argparse.Namespace) -> int:
    """Plan episodes, replay every best plan on the ground truth, give per-episode verdicts."""
    from jobs.diagnose import diagnose_task, summary_line, verdict_table
    from jobs.planning import write_json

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
        )
    print(summary_line(results))
    print(verdict_table(results), end="")
    if args.json:
        logger.info("diagnosis written to %s", write_json(results, args.json))
    if args.rerun:
        logger.info("Rerun recording written to %s (open with `rerun %s`)", args.rerun, args.rerun)
    return 0


# --- refine ---------------------------------------------------------------------------------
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
                         on_episode=on_episode, on_epoch=on_epoch)  # fmt: skip
    for r in summary["rounds"]:
        print(f"round {r['round']}: collection {r['successes']}/{r['episodes']} succeeded, "
              f"{r['sequences']} sequences; fine-tuned val MSE {r['val_mse']:.3e} "
              f"(epoch {r['best_epoch']}), {r['seconds']:.0f} s")  # fmt: skip
    print(f"refined checkpoint {summary['out']}")
    return 0


# --- table ----------------------------------------------------------------------------------
def cmd_fetch_policy(args: argparse.Namespace) -> int:
    """Build the Fetch data policy and print its report."""
    from environments.fetch_policy import build_policy

    _set_threads(1)
    report = build_policy(args.out, seed=args.seed, progress=sys.stderr.isatty())
    print(json.dumps(report.get("summary", report), indent=2, default=str))
    logger.info("wrote %s", args.out)
    return 0


def cmd_table(args: argparse.Namespace) -> int:
    """Aggregate plan results (or a sweep folder) into Markdown/CSV (and PNG) tables."""
    from jobs.aggregate import is_sweep_folder, table_command
    from jobs.tables import write_tables

    if len(args.results) == 1 and is_sweep_folder(args.results[0]):
        out = None if args.out == Path("results/planning") else args.out  # default OUT/tables
        return table_command(args.results[0], out, reference=args.reference, tasks=args.tasks)
    if args.tasks:
        raise UserError(f"--tasks {','.join(args.tasks)}: only for a `gatelord sweep` folder, "
                        f"not for plan JSON files ({args.results[0]}, ...)")

    written = write_tables(args.results, args.out, with_plot=args.plot, reference=args.reference)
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
    p.add_argument("--task", required=True, choices=MODEL_TASK_CHOICES)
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
    fetch = p.add_argument_group("Fetch")
    fetch.add_argument(
        "--policy",
        type=Path,
        default=None,
        help="data policy checkpoint (environments/fetch_policy.py; default "
        f"{DEFAULT_FETCH_POLICY})",
    )
    fetch.add_argument(
        "--rebuild-policy",
        action="store_true",
        help="build the data policy first (fetch_policy.build_policy, into --policy or the "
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
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser(
        "train",
        help="train a world model",
        description="Train GateL0RD or a baseline RNN with scheduled sampling (p_i = max(decay^i, "
        "p_min)), Adam and gradient clipping as in supplement B.1; the model with the best "
        "autoregressive validation MSE is kept at --out (written atomically). The default "
        "'short' schedule fits this 2-core machine; 'paper' uses the supplement's epochs. "
        "--regime teacher trains with teacher forcing throughout (Sec. 6.1).",
    )
    p.add_argument("--task", required=True, choices=MODEL_TASK_CHOICES)
    p.add_argument("--model", required=True, choices=MODEL_CHOICES, help="model type")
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
        choices=("short", "paper", "gap", "plan"),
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
    p.add_argument("--gate", choices=("retanh", "sigmoid", "heaviside"), default=None)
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
    p.set_defaults(func=cmd_train)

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

    from planner import OPTIMIZERS

    p = sub.add_parser(
        "plan",
        help="plan episodes with iCEM and a world model",
        description="Model-predictive control: at every step the model filters the real history, "
        "iCEM optimises action sequences on the model's predictions, and the env executes the "
        "first action. Prints the success rate with a 95% interval and ms per planning step.",
    )
    p.add_argument("--task", required=True, choices=TASK_CHOICES)
    p.add_argument(
        "--model",
        required=True,
        help="'oracle' (ground-truth simulator), 'random' (random actions) or a checkpoint .pt",
    )
    _add_episode_options(p, episodes=20, planners=sorted(OPTIMIZERS), planner_help="optimizer")
    p.add_argument("--json", type=Path, default=None, help="write results JSON here")
    p.add_argument("--rerun", type=Path, default=None, help="write a Rerun recording (.rrd)")
    p.add_argument(
        "--label",
        default=None,
        help="name of the model in `gatelord table` (default: its model type), e.g. to tell two "
        "checkpoints of one type apart",
    )
    p.add_argument("--threads", type=_positive_int, default=1, help="torch threads (default 1)")
    p.set_defaults(func=cmd_plan)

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
    p.add_argument("--task", required=True, choices=TASK_CHOICES)
    p.add_argument("--model", required=True, help="'oracle' or a checkpoint .pt")
    _add_episode_options(
        p,
        episodes=5,
        planners=sorted(name for name in OPTIMIZERS if name != "random"),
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
    p.add_argument("--threads", type=_positive_int, default=1, help="torch threads (default 1)")
    p.set_defaults(func=cmd_diagnose)

    p = sub.add_parser(
        "refine",
        help="fine-tune a world model on the situations its planner visits",
        description="Beyond the paper (issue 9; jobs/refine.py): per round, plan --episodes "
        "episodes with the current model, replay at every step the executed actions followed "
        "by the best plan and --elites elites on the ground truth from the episode's start "
        "(the data's thresholds), and fine-tune the model for --epochs epochs on the base "
        "training split plus all replayed sequences so far (p at p_min). The rounds' data and "
        "models go to --work; a rerun skips finished rounds. RRC and Shepherd.",
    )
    p.add_argument("--task", required=True, choices=("rrc", "shepherd"))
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
    p.set_defaults(func=cmd_refine)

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
        "--tasks",
        type=_names,
        default=None,
        metavar="TASKS",
        help="for a sweep folder: only the cells of these tasks (comma-separated, e.g. shepherd), "
        "in every table, the cost and the notes - one table per task, e.g. with --out "
        "FOLDER/tables/shepherd; an unknown task is an error that lists the ones present",
    )
    p.set_defaults(func=cmd_table)

    from jobs.sweep import add_sweep_parser

    add_sweep_parser(sub)

    p = sub.add_parser(
        "fetch-policy",
        help="build the Fetch data policy (APEX-style expert + distillation)",
        description="Distil the policy that `generate --task fetch` runs from the guided iCEM "
        "expert on the MuJoCo ground truth (environments/fetch_policy.py: behaviour-cloning "
        "bootstrap, expert episodes, DAgger relabelling; about 40 min on one core) and write it "
        "as a weights-only checkpoint with its report (expert and policy success rates).",
    )
    p.add_argument("--out", type=Path, default=DEFAULT_FETCH_POLICY, help="checkpoint to write")
    p.add_argument("--seed", type=int, default=0, help="seed of the training episodes (0-7)")
    p.set_defaults(func=cmd_fetch_policy)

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
