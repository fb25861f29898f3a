"""Refine a world model on the situations its planner visits (``gatelord refine``).

Beyond the paper. Supplement B.4 trains the Shepherd models once, on random-action
data, and plans with them. A planner, though, searches for the action sequences that its model
scores best, and so finds the model's errors away from the data: a cage that follows the
agent after it was dropped, a reappearing sheep that drifts towards the cage. The remedy of
model-based reinforcement learning is to aggregate data where the planner goes (DAgger, Ross
et al. 2011; the data-collection loop of PETS and iCEM's own experiments). Per round
``r = 1 .. rounds``:

1. **plan** ``episodes`` episodes with the current model (the planning env and the task's
   planner budget, as ``gatelord plan``; plan seed ``seed + r``, i.e. env seeds
   ``(seed + r) * 1000 + i`` - pick a ``seed`` far from the seeds you evaluate on, the default
   ``COLLECT_SEED`` is);
2. **replay** on the ground truth, from each episode's start state, what the planner had in
   mind at every step: the actions executed so far followed by the best plan and the next
   ``elites`` elites, cut to the data's length T (:func:`environments.datasets.replay`, the
   data's thresholds, not the planning env's enlarged radii; on Fetch the MuJoCo simulation,
   :func:`environments.fetch_data.replay_plans`, with the dataset's grasp criterion, from
   whole-episode data such as ``diverse``); a plan shorter than T is padded with zero actions
   (on Fetch: no motion, the gripper command held);
3. **fine-tune** the model, from its current weights, for ``epochs`` epochs on the base training
   split plus every round's sequences so far (a tenth of each round's episodes held out and
   added to ``base_val`` base validation sequences for the checkpoint choice), scheduled
   sampling continuing the model's own decay (``TrainConfig.ss_offset``: at p_min for the
   trained checkpoints here).

An ensemble checkpoint (:func:`world_models.checkpoint.save_ensemble`) is refined like a model:
the ensemble plans the collection episodes (the planner's default member-cost aggregation), and
every member is fine-tuned, from its own weights and with its own training settings, on the
same sequences; the round's model is the ensemble of the fine-tuned members.

Files, all under ``work`` (default: ``OUT`` without its suffix + ``-refine``): per round
``round{r}/settings.json``, ``round{r}/planner.npz`` (the replayed sequences, the dataset's
split format),
``round{r}/model.pt`` (+ resume file and ``metrics.jsonl``; for an ensemble, every member's in
``round{r}/member{i}/`` and ``model.pt`` the ensemble file of them) and ``refine.json`` (per
round: successes of the collection episodes, sequences, validation MSE, seconds; for an
ensemble the members' mean validation MSE, their latest best epoch and ``members``: each one's
``val_mse`` and ``best_epoch``). The last round's model is copied to ``OUT``. A rerun skips
finished rounds and resumes an interrupted fine-tuning, so Ctrl-C loses at most the episodes
of the round being collected; more
``rounds`` continue from the last one; a round made with other settings (start checkpoint,
data, episodes, seeds, epochs, planner) is an error that names them.

Symbols: C = replayed sequences, T = actions per sequence, A = act_dim.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.files import atomic_write, file_sha256, write_json, write_npz
from core.seeds import env_seeds
from environments.datasets import TASKS, load_dataset, replay
from jobs.planning import build_optimizer, planner_overrides
from planner import run_episode
from tasks.base import get_task
from world_models.checkpoint import ENSEMBLE_KIND, load_checkpoint, save_ensemble
from world_models.data import SequenceData
from world_models.ensemble import Ensemble
from world_models.train import TrainConfig, default_train_config, is_complete, resume_path, train

logger = logging.getLogger(__name__)

COLLECT_SEED = 1000  # plan seeds 1001, 1002, ...: env seeds 1_001_000 + i, far from evaluations
ROUND_FILES = ("planner.npz", "model.pt")
REFINE_TASKS = (*TASKS, "fetch")
"""Tasks with a ground truth to replay plans on (the torch simulators and Fetch's MuJoCo)."""
_HELD_DIMS = {"fetch": (3,)}  # action dims a short plan's padding holds (Fetch: the gripper)


@dataclasses.dataclass(frozen=True, kw_only=True)
class RefineConfig:
    """Settings of :func:`refine` (defaults: the Shepherd recipe in docs/results-shepherd.md)."""

    rounds: int = 3
    """Collect-and-fine-tune rounds."""
    episodes: int = 60
    """Planning episodes collected per round."""
    epochs: int = 60
    """Fine-tuning epochs per round."""
    elites: int = 2
    """Elites replayed per MPC step besides the best plan."""
    seed: int = COLLECT_SEED
    """Base plan seed of the collection episodes (round r plans with seed + r)."""
    base_val: int = 2000
    """Base validation sequences in the validation set of the fine-tuning."""
    val_fraction: float = 0.1
    """Fraction of each round's episodes held out for validation."""
    eval_every: int = 10
    """Validate (and maybe keep the checkpoint) every this many fine-tuning epochs."""

    def __post_init__(self) -> None:
        for name, minimum in (("rounds", 1), ("episodes", 2), ("epochs", 1), ("elites", 0),
                              ("base_val", 0), ("eval_every", 1)):  # fmt: skip
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ValueError(f"RefineConfig: {name} must be an int >= {minimum}, got {value!r}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(
                f"RefineConfig: val_fraction must be in (0, 1), got {self.val_fraction!r}"
            )


def collect_round(
    task_name: str,
    model: Any,
    *,
    episodes: int,
    seed: int,
    steps: int,
    elites: int = 2,
    overrides: dict[str, Any] | None = None,
    criterion: str = "contact",
    on_episode: Callable[[int, bool], None] | None = None,
    only: range | None = None,
) -> tuple[dict[str, np.ndarray], list[bool]]:
    """Plan ``episodes`` episodes with ``model`` and replay its plans on the ground truth.

    An episode depends only on its env seed (``run_episode`` reseeds env and planner), so any
    split of the episodes over workers (:func:`collect_round_parallel`) gives the same arrays.

    Args:
        task_name: one of :data:`REFINE_TASKS`.
        model: implements the rollout protocol (a learned model; the oracle works too).
        episodes: episodes to plan; episode ``i`` uses env seed ``seed * 1000 + i``.
        seed: plan seed.
        steps: T, actions per replayed sequence (the dataset's length).
        elites: elites replayed per step besides the best plan.
        overrides: optimizer settings (``planner_overrides``); default: the task's budget.
        criterion: Fetch: the dataset's grasp criterion for the ``grasped`` flags.
        on_episode: called with ``(episode index, success)`` after each episode.
        only: plan just these episode indices (of ``range(episodes)``); default all.

    Returns:
        ``(arrays, successes)``: the split arrays (``obs [C, T+1, D]``, ``actions [C, T, A]``,
        event flags, and ``episode [C]``, the index of the episode each sequence came from),
        and whether each planning episode succeeded.
    """
    task = get_task(task_name)
    env = task.make_env(planning=True)
    if overrides is None:
        overrides = planner_overrides("icem", None, None, None, task.planner_defaults)
    optimizer = build_optimizer(env, "icem", task.horizon, seed, overrides)
    act_dim, held = task.act_dim, _HELD_DIMS.get(task_name, ())
    parts: list[dict[str, np.ndarray]] = []
    successes: list[bool] = []
    seeds = env_seeds(seed, episodes)
    for i in range(episodes) if only is None else only:
        env_seed = seeds[i]
        env.reset(seed=env_seed)
        start = env.unwrapped.get_state()
        intended: list[torch.Tensor] = []  # [T, A] each
        executed: list[torch.Tensor] = []

        def on_step(step, intended=intended, executed=executed) -> None:
            prefix = torch.stack(executed) if executed else torch.zeros(0, act_dim)
            for seq in [step.plan.best_seq, *step.plan.elites[1 : 1 + elites]]:
                intended.append(_fit(torch.cat([prefix, seq.float().cpu()]), steps, held))
            executed.append(torch.as_tensor(step.action, dtype=torch.float32))

        record = run_episode(env, model, task, optimizer, seed=env_seed, on_step=on_step)
        successes.append(bool(record.success))
        plans = torch.stack(intended)
        if task_name == "fetch":  # the MuJoCo world (imported only here)
            from environments.fetch_data import replay_plans

            chunk = replay_plans(env, start, plans.numpy(), seed=env_seed, criterion=criterion)
        else:
            chunk = {k: v.numpy() for k, v in replay(task_name, start, plans).items()}
        chunk["episode"] = np.full(len(intended), i, dtype=np.int64)
        parts.append(chunk)
        if on_episode is not None:
            on_episode(i, record.success)
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return arrays, successes


def collect_round_parallel(
    task_name: str,
    checkpoint: str | Path,
    *,
    episodes: int,
    workers: int,
    address: str | None = None,
    on_episode: Callable[[int, bool], None] | None = None,
    **kwargs: Any,
) -> tuple[dict[str, np.ndarray], list[bool]]:
    """:func:`collect_round` with the episodes spread over ``workers`` Ray tasks.

    Each task loads ``checkpoint`` and plans a contiguous block of the episodes; the blocks are
    joined in episode order, so the result equals the serial one bit for bit. Ray is started
    with ``workers`` CPUs (or ``address`` joined) unless it runs already; one torch thread per
    task. ``on_episode`` is called per episode once its block is back.
    """
    from core.cluster import start_ray

    started = start_ray(workers, address)
    import ray

    try:
        task = ray.remote(num_cpus=1, max_retries=1)(_collect_block)
        blocks = max(1, min(workers, episodes))
        bounds = [k * episodes // blocks for k in range(blocks + 1)]
        refs = [task.remote(task_name, str(checkpoint), episodes, range(a, b), kwargs)
                for a, b in zip(bounds, bounds[1:], strict=False)]  # fmt: skip
        parts, successes = [], []
        for first, ref in zip(bounds, refs, strict=False):
            arrays, won = ray.get(ref)
            parts.append(arrays)
            successes.extend(won)
            for j, success in enumerate(won):
                if on_episode is not None:
                    on_episode(first + j, success)
    finally:
        if started:
            ray.shutdown()
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}, successes


def _collect_block(
    task_name: str, checkpoint: str, episodes: int, only: range, kwargs: dict[str, Any]
) -> tuple[dict[str, np.ndarray], list[bool]]:
    """Ray task body of :func:`collect_round_parallel`: one thread, the model from its file."""
    torch.set_num_threads(1)
    model, _ = load_checkpoint(checkpoint, task=task_name)
    return collect_round(task_name, model, episodes=episodes, only=only, **kwargs)


def _fit(actions: torch.Tensor, steps: int, held: tuple[int, ...] = ()) -> torch.Tensor:
    """Cut ``[L, A]`` actions to ``steps``, or pad them with zero actions to that length.

    The ``held`` dims of the padding keep the last action's value (Fetch's gripper command).
    """
    if len(actions) >= steps:
        return actions[:steps]
    pad = actions.new_zeros(steps - len(actions), actions.shape[1])
    if len(actions):
        for dim in held:
            pad[:, dim] = actions[-1, dim]
    return torch.cat([actions, pad])


def refine(
    task_name: str,
    checkpoint: str | Path,
    data: str | Path,
    out: str | Path,
    config: RefineConfig | None = None,
    *,
    work: str | Path | None = None,
    population: int | None = None,
    iterations: int | None = None,
    on_episode: Callable[[int, int, bool], None] | None = None,
    on_epoch: Callable[[int, dict[str, Any]], None] | None = None,
    workers: int = 1,
    address: str | None = None,
) -> dict[str, Any]:
    """Run the rounds of the module docstring and copy the last model to ``out``.

    Args:
        task_name: one of :data:`REFINE_TASKS`.
        checkpoint: the model to start from (trained on ``data``), or an ensemble file (every
            member refined, see the module docstring).
        data: the dataset folder the model was trained on (its train and val splits; on
            Fetch whole episodes, e.g. ``diverse``).
        out: where the refined checkpoint goes.
        config: the rounds' settings.
        work: folder of the rounds (default: ``out`` without suffix + ``-refine``).
        population: collection planner candidates per iteration (default: the task's).
        iterations: collection planner iterations (default: the task's).
        on_episode: called with ``(round, episode index, success)`` while collecting.
        on_epoch: called with ``(round, train progress dict)`` after each fine-tuning epoch.
        workers: Ray tasks that plan and replay a round's episodes (1: here, no Ray); the
            collected data are the same for any number.
        address: join this Ray cluster instead of starting a local one.

    Returns:
        The summary also written to ``work/refine.json``.

    Raises:
        ValueError: for a task without a ground truth here, a checkpoint or data of another
            task, or Fetch data of windows.
    """
    config = config or RefineConfig()
    if task_name not in REFINE_TASKS:
        raise ValueError(f"refine: task must be one of {REFINE_TASKS} (a ground truth to "
                         f"replay plans on), got {task_name!r}")  # fmt: skip
    checkpoint, out = Path(checkpoint), Path(out)
    work = Path(work) if work is not None else out.with_suffix("").with_name(f"{out.stem}-refine")
    work.mkdir(parents=True, exist_ok=True)
    task = get_task(task_name)
    model, meta = load_checkpoint(checkpoint, task=task_name, obs_dim=task.obs_dim,
                                  act_dim=task.act_dim)  # fmt: skip
    meta_data, splits = load_dataset(data, ("train", "val"))
    if meta_data["task"] != task_name:
        raise ValueError(f"refine: {data} holds {meta_data['task']!r} data, not {task_name!r}")
    steps = splits["train"]["actions"].shape[1]
    if task_name == "fetch" and steps != meta_data.get("episode_steps", steps):
        raise ValueError(f"refine: {data} holds {steps}-step windows of the "
                         f"{meta_data.get('episode_steps')}-step episodes "
                         f"({meta_data.get('dataset')!r}); Fetch refines on whole episodes, "
                         "e.g. the 'diverse' set")  # fmt: skip
    criterion = meta_data.get("grasp_criterion", "contact")
    if meta.get("kind") == ENSEMBLE_KIND:  # each member goes on with its own settings
        train_configs = [
            _finetune_config(task_name, member, info, config)
            for member, info in zip(model.members, meta["members"], strict=True)
        ]
    else:
        train_configs = [_finetune_config(task_name, model, meta, config)]
    overrides = planner_overrides("icem", population, iterations, None, task.planner_defaults)
    summary: dict[str, Any] = {
        "task": task_name, "checkpoint": str(checkpoint), "data": str(data),
        "config": dataclasses.asdict(config), "planner": overrides, "rounds": [],
    }  # fmt: skip
    collected: list[dict[str, np.ndarray]] = []
    current, start_sha = checkpoint, file_sha256(checkpoint)
    for r in range(1, config.rounds + 1):
        folder = work / f"round{r}"
        folder.mkdir(exist_ok=True)
        _check_settings(folder / "settings.json", {
            "round": r, "start": start_sha, "data": str(data),
            "episodes": config.episodes, "elites": config.elites, "plan_seed": config.seed + r,
            "epochs": config.epochs, "base_val": config.base_val,
            "val_fraction": config.val_fraction, "planner": overrides,
        })  # fmt: skip
        start = time.perf_counter()
        npz = folder / "planner.npz"
        if npz.exists():
            with np.load(npz) as f:
                arrays = {k: f[k] for k in f.files}
            successes = [bool(s) for s in arrays.pop("episode_success")]
        else:
            collect = dict(
                episodes=config.episodes, seed=config.seed + r, steps=steps, elites=config.elites,
                overrides=overrides, criterion=criterion,
                on_episode=None if on_episode is None else (lambda i, s, r=r: on_episode(r, i, s)),
            )  # fmt: skip
            if workers > 1:
                arrays, successes = collect_round_parallel(
                    task_name, current, workers=workers, address=address, **collect
                )
            else:
                model, _ = load_checkpoint(current, task=task_name)
                arrays, successes = collect_round(task_name, model, **collect)
            write_npz(npz, {**arrays, "episode_success": np.array(successes)})
        collected.append(arrays)
        logger.info("round %d: %d/%d collection episodes succeeded, %d sequences", r,
                    sum(successes), len(successes), len(arrays["obs"]))  # fmt: skip
        train_arr, val_arr = _round_splits(splits, collected, config)
        round_out = folder / "model.pt"
        if not _round_done(round_out):
            _finetune(
                current, round_out, train_arr, val_arr, train_configs, task_name,
                None if on_epoch is None else (lambda p, r=r: on_epoch(r, p)),
            )  # fmt: skip
        summary["rounds"].append({
            "round": r, "plan_seed": config.seed + r, "episodes": len(successes),
            "successes": sum(successes), "success_rate": sum(successes) / len(successes),
            "sequences": len(arrays["obs"]), "train_sequences": len(train_arr["obs"]),
            "val_sequences": len(val_arr["obs"]), **_trained(round_out),
            "seconds": time.perf_counter() - start,
        })  # fmt: skip
        current = round_out
        write_json(work / "refine.json", summary)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, lambda tmp: shutil.copyfile(current, tmp))
    summary["out"] = str(out)
    write_json(work / "refine.json", summary)
    return summary


def _round_done(round_out: Path) -> bool:
    """Whether a round's model is complete (an ensemble file is written once all members are)."""
    if not round_out.exists():
        return False
    return load_checkpoint(round_out)[1].get("kind") == ENSEMBLE_KIND or is_complete(round_out)


def _finetune(
    current: Path,
    round_out: Path,
    train_arr: dict[str, np.ndarray],
    val_arr: dict[str, np.ndarray],
    train_configs: list[TrainConfig],
    task_name: str,
    progress: Callable[[dict[str, Any]], None] | None,
) -> None:
    """Fine-tunes the model at ``current`` into ``round_out``; an ensemble member by member.

    Member i of an ensemble trains into ``member{i}/model.pt`` beside ``round_out`` (its own
    resume file and metrics there; a complete one is kept), then ``round_out`` becomes the
    ensemble file of the fine-tuned members.
    """
    model, _ = load_checkpoint(current, task=task_name)
    train_data, val_data = SequenceData.from_arrays(train_arr), SequenceData.from_arrays(val_arr)
    ensemble = isinstance(model, Ensemble)
    if ensemble:
        jobs = [
            (member, round_out.parent / f"member{i}" / "model.pt")
            for i, member in enumerate(model.members)
        ]
    else:
        jobs = [(model, round_out)]
    for (member, out), train_config in zip(jobs, train_configs, strict=True):
        if ensemble and is_complete(out):
            continue
        member.train()
        train(
            member, train_data, val_data, train_config, out=out, task=task_name,
            resume=out.exists() and resume_path(out).exists(), progress=progress,
        )  # fmt: skip
    if ensemble:
        save_ensemble(round_out, [out for _, out in jobs])


def _trained(round_out: Path) -> dict[str, Any]:
    """A round's ``best_epoch`` and ``val_mse``; for an ensemble also ``members`` (each's)."""
    meta = load_checkpoint(round_out)[1]
    if meta.get("kind") != ENSEMBLE_KIND:
        return {"best_epoch": meta["summary"]["best_epoch"], "val_mse": meta["summary"]["val_mse"]}
    members = [{"best_epoch": m["summary"]["best_epoch"], "val_mse": m["summary"]["val_mse"]}
               for m in meta["members"]]  # fmt: skip
    return {
        "best_epoch": max(m["best_epoch"] for m in members),
        "val_mse": sum(m["val_mse"] for m in members) / len(members),
        "members": members,
    }


def _finetune_config(task: str, model, meta: dict, config: RefineConfig) -> TrainConfig:
    """The checkpoint's own training settings, ``config.epochs`` long, continuing its decay.

    ``ss_offset`` is the checkpoint's epochs, so scheduled sampling goes on where the run
    stopped (at p_min for the schedules here) instead of starting over at p = 1.
    """
    summary = meta.get("summary", {})
    stored = summary.get("train_config")
    base = (TrainConfig.from_dict(stored) if stored
            else default_train_config(task, model.config.model_type))  # fmt: skip
    return dataclasses.replace(
        base, epochs=config.epochs, ss_offset=base.ss_offset + int(summary.get("epochs", 0)),
        snapshots=(), schedule="custom", eval_every=min(config.eval_every, config.epochs),
    )  # fmt: skip


def _round_splits(
    splits: dict[str, dict[str, np.ndarray]],
    collected: list[dict[str, np.ndarray]],
    config: RefineConfig,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Base train + all collected (minus held-out episodes); base val head + held-out ones."""
    keys = list(splits["train"].keys())
    held = [a["episode"] >= _first_held_out(int(a["episode"].max()) + 1, config.val_fraction)
            for a in collected]  # fmt: skip
    train_arr = {k: np.concatenate([splits["train"][k]] + [a[k][~h] for a, h in
                                                           zip(collected, held, strict=True)])
                 for k in keys}  # fmt: skip
    val_arr = {k: np.concatenate([splits["val"][k][: config.base_val]] +
                                 [a[k][h] for a, h in zip(collected, held, strict=True)])
               for k in keys}  # fmt: skip
    return train_arr, val_arr


def _check_settings(path: Path, settings: dict[str, Any]) -> None:
    """Record a round's settings, or raise if the round was made with other ones."""
    settings = json.loads(json.dumps(settings))  # as stored (tuples become lists)
    if path.exists():
        stored = json.loads(path.read_text())
        if stored != settings:
            diffs = ", ".join(f"{k}: {stored.get(k)!r} -> {v!r}" for k, v in settings.items()
                              if stored.get(k) != v)  # fmt: skip
            raise ValueError(f"refine: {path.parent} was made with other settings ({diffs}); "
                             "remove it or pass another --work")  # fmt: skip
        return
    write_json(path, settings)


def _first_held_out(episodes: int, fraction: float) -> int:
    """Index of the first held-out episode: the last ``fraction`` of them, at least one."""
    return episodes - max(1, round(fraction * episodes))


__all__ = [
    "COLLECT_SEED",
    "REFINE_TASKS",
    "RefineConfig",
    "collect_round",
    "collect_round_parallel",
    "refine",
]
