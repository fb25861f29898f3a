"""One generic fit loop for every world model (supplement B.1).

Training minimises ``MSE(pred_obs, obs[:, 1:]) + gate_lambda * gate_reg`` with Adam and global
gradient-norm clipping, under scheduled sampling: in epoch i (counted from 0) each input after
the first k is the real observation with probability ``p_i = max(ss_decay ** i, p_min)`` and the
model's own prediction otherwise. Every ``eval_every`` epochs the model is scored by fully
autoregressive rollouts (teacher_prob = 0, eval mode) on the validation set and, if given, a
generalisation set; the best-validation weights are kept as a checkpoint at ``out`` and a resume
file beside it lets an interrupted run continue bit for bit. Bit for bit holds on one machine
type: another CPU makes MKL and PyTorch choose other kernels, whose results differ in the last
bits, so the summary records the machine of every leg of a run (``legs``, :func:`machine`).
A :class:`Selector` keeps the checkpoint that another score ranks best instead (the planning
success of validation episodes: :mod:`jobs.selection` builds one) without changing the training.

Files written next to ``out`` (all replaced atomically, so an interrupt never leaves them
half-written):
    ``out``: best-validation checkpoint (:func:`world_models.checkpoint.save_checkpoint`).
    ``resume_path(out)``: current weights, optimizer and RNG states, history (weights_only).
    ``metrics.jsonl``: one JSON line per evaluation (the ``history`` records).

Symbols used in shapes: B = batch size, T = actions per sequence, D = obs_dim.
"""

from __future__ import annotations

import json
import logging
import math
import platform
import shutil
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from core.files import atomic_write, write_torch
from core.rng import isolated_rng
from core.worlds import get_world, world_names
from world_models.checkpoint import load_checkpoint, save_checkpoint
from world_models.config import MODEL_TYPES
from world_models.data import SequenceData, iter_batches
from world_models.evaluate import autoregressive_scores

logger = logging.getLogger(__name__)

__all__ = [
    "REGIMES",
    "Selector",
    "TrainConfig",
    "TrainResult",
    "clip_and_step",
    "default_train_config",
    "is_complete",
    "machine",
    "make_optimizer",
    "resume_path",
    "train",
]

_STATE_VERSION = 1
_SCHEDULES = ("paper", "short", "gap", "plan", "custom")
_MODEL_SEED_OFFSET = 7919  # the model's generator (noise, sampling) is seeded with seed + this
# Settings that may change when resuming: they do not alter the weights of the epochs run.
_RESUMABLE_CHANGES = frozenset({"epochs", "eval_every", "num_threads", "snapshots"})

REGIMES = ("scheduled", "teacher")
"""Training regimes: scheduled sampling (every task's default) or teacher forcing throughout
(p = 1, Sec. 6.1: it fails for autoregressive prediction)."""
# The per-world numbers (learning rates, lambda, p_min, schedules' epochs) are the registry's
# (core.worlds: training, training_by_model, training_by_dataset, schedules,
# schedules_by_dataset, teacher_lr); the rules that combine them are here.
_SHORT_SS_FRACTION = 0.4  # a short run's teacher probability reaches p_min at 40% of its epochs
# ... or, where p_min = 0 (Billiard), the paper's p at 40% of its 5000 epochs: 0.998 ** 2000
_SHORT_SS_FLOOR = 0.998**2000
GAP_EPOCHS = get_world("rrc").schedules["gap"]["epochs"]
"""Epochs of the RRC ``gap`` schedule: the paper's settings (ss_decay 0.998) cut there."""
PLAN_EPOCHS = get_world("shepherd").schedules["plan"]["epochs"]
"""Epochs of the Shepherd ``plan`` schedule (a schedule for models that plan)."""
PLAN_SS_EPOCHS = get_world("shepherd").schedules["plan"]["ss_epochs"]
"""The ``plan`` schedule's p reaches p_min at this epoch whatever the run's length, so a run
cut at N epochs, or a snapshot of a longer run at N, is the same model."""


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Hyperparameters of :func:`train` (supplement B.1)."""

    epochs: int
    """Number of passes over the training set."""
    lr: float
    """Adam learning rate (supplement Table 1)."""
    gate_lambda: float
    """Weight lambda of the gate regularisation mean(Theta(Lambda)); no effect without gates."""
    p_min: float
    """Lowest scheduled-sampling probability of feeding the real input."""
    batch_size: int = 128
    """Sequences per minibatch."""
    betas: tuple[float, float] = (0.9, 0.999)
    """Adam beta_1, beta_2."""
    eps: float = 1e-4
    """Adam epsilon."""
    grad_clip: float = 0.1
    """Threshold on the global L2 norm of all gradients."""
    ss_decay: float = 0.998
    """k in p_i = max(k ** (i + ss_offset), p_min), i = epoch index from 0 (the paper: 0.998)."""
    ss_offset: int = 0
    """Epochs of decay already behind when this run starts (a model trained further, e.g. by
    ``gatelord refine``: its first epoch continues the decay instead of starting at p = 1).
    Left out of :meth:`to_dict` while 0, so configs written before it existed stay equal."""
    seed: int = 0
    """Seed of the batch shuffles, gate noise and scheduled sampling (not of the weights)."""
    balance_key: str | None = None
    """Event to balance batches on (half with, half without it), e.g. "controlled" for RRC."""
    eval_every: int = 1
    """Validate (and maybe checkpoint) every this many epochs and after the last one."""
    num_threads: int | None = 1
    """torch intra-op threads during training; None leaves the current setting."""
    schedule: str = "custom"
    """Name of the schedule the config came from: "paper", "short", "gap", "plan", "custom"."""
    snapshots: tuple[int, ...] = ()
    """Epoch counts at which the best checkpoint so far is also copied to ``model.eN.pt``
    (what a run cut at N epochs keeps); must be multiples of ``eval_every``."""

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "eval_every", "seed", "ss_offset"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"TrainConfig: {name} must be an int, got {value!r}")
        checks = [
            ("epochs", self.epochs >= 1, "an int >= 1"),
            ("lr", self.lr > 0, "> 0"),
            ("gate_lambda", self.gate_lambda >= 0, ">= 0"),
            ("p_min", 0 <= self.p_min <= 1, "in [0, 1]"),
            ("batch_size", self.batch_size >= 1, "an int >= 1"),
            ("betas", len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas), "2 in [0, 1)"),
            ("eps", self.eps > 0, "> 0"),
            ("grad_clip", self.grad_clip > 0, "> 0"),
            ("ss_decay", 0 < self.ss_decay <= 1, "in (0, 1]"),
            ("ss_offset", self.ss_offset >= 0, "an int >= 0"),
            ("eval_every", self.eval_every >= 1, "an int >= 1"),
            ("num_threads", self.num_threads is None or self.num_threads >= 1, "None or >= 1"),
        ]
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(
                    f"TrainConfig: {name} must be {expected}, got {getattr(self, name)!r}"
                )
        if self.schedule not in _SCHEDULES:
            raise ValueError(
                f"TrainConfig: schedule must be one of {_SCHEDULES}, got {self.schedule!r}"
            )
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        snaps = tuple(int(n) for n in self.snapshots)
        bad = [n for n in snaps if n < 1 or n % self.eval_every]
        if bad:
            raise ValueError(
                f"TrainConfig: snapshots must be epochs >= 1 that are multiples of eval_every "
                f"({self.eval_every}), got {bad}"
            )
        object.__setattr__(self, "snapshots", tuple(sorted(set(snaps))))

    def teacher_prob(self, epoch: int) -> float:
        """Scheduled-sampling probability p_i = max(ss_decay ** (i + ss_offset), p_min)."""
        return max(self.ss_decay ** (epoch + self.ss_offset), self.p_min)

    def to_dict(self) -> dict[str, Any]:
        """Returns the config as a JSON-able dict."""
        values = asdict(self)
        values["betas"] = list(self.betas)
        values["snapshots"] = list(self.snapshots)
        if not self.ss_offset:
            del values["ss_offset"]
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrainConfig:
        """Rebuilds a config from :meth:`to_dict` output; unknown keys raise ``ValueError``."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(
                f"TrainConfig.from_dict: unknown keys {unknown}, known: {sorted(known)}"
            )
        values = dict(values)
        for key in ("betas", "snapshots"):
            if key in values:
                values[key] = tuple(values[key])
        return cls(**values)


def default_train_config(
    task: str, model_type: str, schedule: str = "short", dataset: str | None = None,
    regime: str = "scheduled", **overrides: Any
) -> TrainConfig:
    """Returns the training settings of the paper, or a short version, for a task and model.

    ``"paper"``: RRC 5000 epochs (supplement B.3; the reported numbers come from 5k-10k epoch
    runs), Shepherd 10000 epochs, ss_decay 0.998, evaluation every 50 epochs. ``"short"``: RRC
    300 epochs, Shepherd 80, each about 10 minutes for the slowest model type (LSTM/GRU) with one
    torch thread on two CPU cores (GateL0RD about half that). ``"gap"`` (RRC only): the paper's
    settings cut at ``GAP_EPOCHS`` epochs, the shortest run measured to show GateL0RD's
    generalisation gap over GRU (README). As 0.998 ** 300 is still 0.55, a
    short schedule compresses the scheduled-sampling decay: ``ss_decay = p_min ** (1 / (0.4 *
    epochs))``, so p reaches p_min at 40% of the run, as the paper's RRC schedule does
    (0.998 ** 1956 = 0.02 of 5000 epochs; supplement D.2, Fig. 18a); where p_min is 0 (Billiard,
    5000 paper / 300 short epochs) it reaches the paper's p at 40% of its run, 0.998 ** 2000 =
    0.018. The decay is derived from the final ``epochs``, so overriding ``epochs`` rescales it
    unless ``ss_decay`` is given.

    The numbers are the registry's (:func:`core.worlds.get_world`), merged in this order: the
    world's ``training``, its ``training_by_model`` for ``model_type``, ``training_by_dataset``
    for ``dataset``, the schedule's entry in ``schedules`` and ``schedules_by_dataset`` (an
    ``ss_epochs`` there sets ``ss_decay = p_min ** (1 / ss_epochs)``), the regime, then
    ``overrides``.

    Args:
        task: a world of the registry ("rrc", "shepherd", "fetch", "billiard", ...).
        model_type: model type name (only the Clockwork RNN changes the RRC learning rate).
        schedule: "short", "paper", "gap" or "plan" (those the world defines).
        dataset: the training data's dataset name (``meta.json``); Fetch "diverse" trains with
            Table 1's full-data rate 0.001 instead of 0.005.
        regime: "scheduled" (scheduled sampling, the default) or "teacher" (teacher forcing at
            every epoch: p_min = 1; Billiard takes Table 1's teacher-forcing rates).
        **overrides: any :class:`TrainConfig` field.

    Returns:
        The config.

    Raises:
        ValueError: for an unknown task, model type, schedule or field.
    """
    if task not in world_names():
        raise ValueError(
            f"default_train_config: task must be one of {sorted(world_names())}, got {task!r}"
        )
    schedules = [name for name in _SCHEDULES if name != "custom"]
    if schedule not in schedules:
        raise ValueError(
            f"default_train_config: schedule must be one of {sorted(schedules)}, got {schedule!r}"
        )
    world = get_world(task)
    if schedule not in world.schedules:
        having = sorted(name for name in world_names() if schedule in get_world(name).schedules)
        raise ValueError(
            f"default_train_config: schedule {schedule!r} is defined for {having} only, got "
            f"task {task!r}"
        )
    if model_type not in MODEL_TYPES:
        raise ValueError(
            f"default_train_config: model_type must be one of {MODEL_TYPES}, got {model_type!r}"
        )
    if regime not in REGIMES:
        raise ValueError(f"default_train_config: regime must be one of {REGIMES}, got {regime!r}")
    unknown = sorted(set(overrides) - {f.name for f in fields(TrainConfig)})
    if unknown:
        raise ValueError(f"default_train_config: unknown TrainConfig fields {unknown}")
    values: dict[str, Any] = dict(world.training)
    values.update(world.training_by_model.get(model_type, {}))
    values.update(world.training_by_dataset.get(dataset, {}))
    values.update(world.schedules[schedule])
    values.update(world.schedules_by_dataset.get(schedule, {}).get(dataset, {}))
    ss_epochs = values.pop("ss_epochs", None)
    if ss_epochs is not None:  # p reaches p_min at epoch ss_epochs, whatever the length
        values["ss_decay"] = values["p_min"] ** (1.0 / ss_epochs)
    values["schedule"] = schedule
    if regime == "teacher":
        values.update(p_min=1.0, ss_decay=1.0)
        values["lr"] = world.teacher_lr.get(model_type, world.teacher_lr.get("*", values["lr"]))
    values.update(overrides)
    if schedule == "short" and "ss_decay" not in overrides and values["p_min"] < 1:
        decay_epochs = max(1.0, _SHORT_SS_FRACTION * values["epochs"])
        target = values["p_min"] if values["p_min"] > 0 else _SHORT_SS_FLOOR
        values["ss_decay"] = min(0.998, target ** (1.0 / decay_epochs))
    return TrainConfig(**values)


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` returns; the model passed in holds the final (last-epoch) weights."""

    history: list[dict[str, Any]]
    """One record per evaluation (also in ``metrics.jsonl``)."""
    best_epoch: int
    """Epochs completed when the best checkpoint was taken."""
    best_val_mse: float
    """Autoregressive validation MSE of the best checkpoint."""
    epochs_completed: int
    """Epochs trained in total, across resumes."""
    seconds_per_epoch: float
    """Mean training seconds per epoch (without evaluation) over the whole run."""
    checkpoint: Path
    """Path of the best-validation checkpoint."""
    state_path: Path
    """Path of the resume file."""
    metrics_path: Path
    """Path of ``metrics.jsonl``."""
    selection: dict[str, Any] | None = None
    """With a :class:`Selector`: the checkpoint summary's ``selection`` entry, else None."""


@dataclass(frozen=True)
class Selector:
    """Keeps the checkpoint that a score of the model ranks best, instead of the lowest val MSE.

    :func:`train` calls ``score(model, epochs_done)`` at every evaluation, after validation,
    with the model in eval mode. It returns None (this evaluation is no candidate) or a dict
    with a float ``"score"`` (higher is better) and any other JSON-able fields; the dict, with
    the seconds it took as ``"seconds"``, becomes the history record's ``"selection"``. The
    checkpoint kept at ``out`` is the candidate with the highest score, a tie going to the
    lower validation MSE, and the earlier epoch after that (before the first candidate, the
    first evaluation's weights are kept). The global torch RNG state is restored after each
    call, so scoring never changes the weights that training goes on to reach.
    """

    score: Callable[[torch.nn.Module, int], dict[str, Any] | None]
    """The scoring function: ``(model, epochs_done) -> {"score": float, ...} | None``."""
    settings: dict[str, Any]
    """What defines the score (JSON-able); a run resumes only with the same settings."""


def snapshot_path(out: Path, epochs: int) -> Path:
    """Best checkpoint after ``epochs``: ``run/model.pt`` -> ``run/model.e300.pt``."""
    return Path(out).with_suffix(f".e{epochs}.pt")


def resume_path(out: Path) -> Path:
    """Resume file of the checkpoint ``out``: ``run/model.pt`` -> ``run/model.state.pt``."""
    return Path(out).with_suffix(".state.pt")


def _write_metrics(path: Path, history: list[dict[str, Any]]) -> None:
    lines = "".join(json.dumps(record) + "\n" for record in history)
    atomic_write(path, lambda tmp: tmp.write_text(lines))


def _validate(
    model: torch.nn.Module, data: SequenceData | None
) -> tuple[float | None, float | None]:
    """Autoregressive MSE and gate-open rate on ``data`` (None, None without data)."""
    if data is None:
        return None, None
    scores = autoregressive_scores(model, data)
    return scores["mse"], scores["gate_open_rate"]


def _train_epoch(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    data: SequenceData,
    config: TrainConfig,
    teacher_prob: float,
    batch_gen: torch.Generator,
    model_gen: torch.Generator,
) -> tuple[float, float]:
    """Runs one epoch; returns the mean total loss and mean MSE over sequences."""
    model.train()
    device = next(model.parameters()).device
    sum_loss = torch.zeros((), device=device)
    sum_mse = torch.zeros((), device=device)
    for idx in iter_batches(data, config.batch_size, batch_gen, config.balance_key):
        obs = data.obs[idx].to(device)  # [B, T + 1, D]
        actions = data.actions[idx].to(device)  # [B, T, act_dim]
        output = model(obs, actions, teacher_prob=teacher_prob, generator=model_gen)
        mse = F.mse_loss(output.pred_obs, obs[:, 1:])
        loss = mse + config.gate_lambda * output.gate_reg
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        clip_and_step(model.parameters(), optimizer, config.grad_clip)
        sum_loss += loss.detach() * len(idx)
        sum_mse += mse.detach() * len(idx)
    return sum_loss.item() / len(data), sum_mse.item() / len(data)


def make_optimizer(params: Iterable[Tensor], config: TrainConfig) -> torch.optim.Adam:
    """Adam with the config's lr, betas and eps; the fused kernel on CPU and CUDA.

    Fused and plain Adam compute the same update; the fused one is a single kernel over all
    parameters instead of about ten small ops per parameter (it halves the optimizer's share of
    a training step, see benchmarks/bench_world_models.py).
    """
    params = list(params)
    fused = all(p.device.type in ("cpu", "cuda") for p in params) or None
    return torch.optim.Adam(params, lr=config.lr, betas=config.betas, eps=config.eps, fused=fused)


def clip_and_step(
    params: Iterable[Tensor], optimizer: torch.optim.Optimizer, max_norm: float
) -> None:
    """Global grad-norm clipping (one foreach norm over all parameters), then the step."""
    torch.nn.utils.clip_grad_norm_(params, max_norm, foreach=True)
    optimizer.step()


def machine() -> dict[str, str]:
    """What decides this machine's floating-point results: CPU model, kernel level, torch build.

    Two machines that differ here can give different weights for the same seed and data.
    """
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as info:
            cpu = next(
                (line.split(":", 1)[1].strip() for line in info if line.startswith("model name")),
                cpu,
            )
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch": str(torch.__version__),
    }


def _load_state(
    path: Path, config: TrainConfig, task: str, model: torch.nn.Module
) -> dict[str, Any]:
    if not path.is_file():
        raise FileNotFoundError(f"train: resume=True but there is no resume file {path}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if state.get("format_version") != _STATE_VERSION:
        raise ValueError(
            f"train: {path} has format {state.get('format_version')}, expected {_STATE_VERSION}"
        )
    if state["task"] != task:
        raise ValueError(f"train: {path} was written for task {state['task']!r}, not {task!r}")
    model_config = model.config.to_dict()
    if state["model_config"] != model_config:
        diffs = sorted(k for k in model_config if state["model_config"].get(k) != model_config[k])
        raise ValueError(f"train: {path} was written for another model (differs in {diffs})")
    saved, current = TrainConfig.from_dict(state["train_config"]).to_dict(), config.to_dict()
    changed = sorted(
        k for k in {*saved, *current}
        if k not in _RESUMABLE_CHANGES and saved.get(k) != current.get(k)
    )  # fmt: skip
    if changed:
        diffs = ", ".join(f"{k}: {saved.get(k)!r} -> {current.get(k)!r}" for k in changed)
        raise ValueError(f"train: cannot resume {path} with changed settings ({diffs})")
    return state


def train(
    model: torch.nn.Module,
    train_data: SequenceData,
    val_data: SequenceData,
    config: TrainConfig,
    *,
    out: Path,
    task: str,
    resume: bool = False,
    progress: Callable[[dict[str, Any]], None] | None = None,
    gen_data: SequenceData | None = None,
    selector: Selector | None = None,
) -> TrainResult:
    """Trains ``model`` in place and keeps its best-validation checkpoint at ``out``.

    Reproducible: the same model initialisation, data and config give bit-identical weights on
    one machine type (on another CPU, MKL's and PyTorch's kernels can differ in the last bits,
    which long runs amplify; the summary's ``legs`` name the machines); ``resume=True``
    continues from the resume file exactly as if the run had not stopped. A
    ``KeyboardInterrupt`` (also one raised by ``progress``) leaves the last good checkpoint and
    resume file intact and is re-raised. Epochs in records are counts of completed epochs.

    Args:
        model: a :class:`world_models.model.WorldModel` (any type; see the module contract).
        train_data: training split, obs [S, T + 1, D], actions [S, T, act_dim].
        val_data: validation split; its autoregressive MSE selects the checkpoint.
        config: training settings.
        out: checkpoint path; the resume file and ``metrics.jsonl`` are written beside it.
        task: task name stored in the checkpoint (e.g. "rrc").
        resume: continue from ``resume_path(out)`` instead of starting over.
        progress: called after every epoch with {epoch, epochs, loss, val_mse, gen_mse,
            gate_open_rate, teacher_prob, epoch_s}; the scores are the latest evaluation's
            (None before the first).
        gen_data: optional generalisation split, scored like ``val_data`` as ``gen_mse``.
        selector: choose the kept checkpoint by its score instead of the validation MSE
            (:class:`Selector`); the checkpoint's summary and the result then carry
            ``selection``: ``{epoch, score, ..., rounds, select_s, train_s, select_fraction}``
            (the kept candidate's fields, the scoring rounds, seconds spent scoring and
            training, and their ratio).

    Returns:
        The history and the best checkpoint's epoch and validation MSE.

    Raises:
        FileNotFoundError: if ``resume`` is set and there is no resume file.
        ValueError: if the resume file belongs to another task, model or config, or was
            written with other selection settings (or with / without a selector).
        FloatingPointError: if the training loss becomes non-finite.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    state_path, metrics_path = resume_path(out), out.parent / "metrics.jsonl"
    device = next(model.parameters()).device
    optimizer = make_optimizer(model.parameters(), config)
    batch_gen = torch.Generator().manual_seed(config.seed)
    model_gen = torch.Generator(device=device).manual_seed(config.seed + _MODEL_SEED_OFFSET)
    history: list[dict[str, Any]] = []
    legs: list[dict[str, Any]] = []
    best_val, best_epoch, start, train_s, wall_s = math.inf, 0, 0, 0.0, 0.0
    best_key: list[float] | None = None  # with a selector: [score, -val_mse] of the kept one
    select_s = 0.0
    if resume:
        state = _load_state(state_path, config, task, model)
        saved = state.get("selection")
        if (saved is None) != (selector is None) or (
            saved is not None and saved["settings"] != selector.settings
        ):
            raise ValueError(
                f"train: cannot resume {state_path} with other selection settings "
                f"({None if saved is None else saved['settings']} -> "
                f"{None if selector is None else selector.settings})"
            )
        if saved is not None:
            best_key, select_s = saved["best_key"], saved["select_s"]
        model.load_state_dict(state["model_state"])
        optimizer.load_state_dict(state["optimizer_state"])
        batch_gen.set_state(state["batch_rng"])
        model_gen.set_state(state["model_rng"])
        torch.set_rng_state(state["torch_rng"])
        history = list(state["history"])
        best_val, best_epoch = state["best_val_mse"], state["best_epoch"]
        start, train_s, wall_s = state["epoch"], state["train_s"], state["wall_s"]
        legs = list(state.get("legs", []))  # resume files written before legs were kept: []
        logger.info("resuming %s at epoch %d of %d", out, start, config.epochs)
    elif state_path.exists():
        logger.warning("starting over: replacing the earlier run's resume file %s", state_path)
    legs.append({"from_epoch": start, **machine()})

    def summary(epochs_done: int) -> dict[str, Any]:
        best = next((h for h in history if h["epoch"] == best_epoch), {})
        last = history[-1] if history else {}
        return {
            "epochs": epochs_done,
            "epochs_planned": config.epochs,
            "complete": epochs_done >= config.epochs,
            "seed": config.seed,
            "best_epoch": best_epoch,
            "val_mse": best.get("val_mse"),
            "gen_mse": best.get("gen_mse"),
            "final_val_mse": last.get("val_mse"),
            "final_gen_mse": last.get("gen_mse"),
            "seconds_per_epoch": train_s / max(epochs_done, 1),
            "wall_s": wall_s,
            "train_config": config.to_dict(),
            "history_len": len(history),
            "history": history,
            "legs": legs,
            **({} if selector is None else {"selection": selection_summary(best)}),
        }

    def selection_summary(best: dict[str, Any]) -> dict[str, Any]:
        chosen = {k: v for k, v in best.get("selection", {}).items() if k != "seconds"}
        rounds = sum(1 for h in history if "selection" in h)
        return {
            "epoch": best_epoch if best_key is not None else None, **chosen, "rounds": rounds,
            "select_s": select_s, "train_s": train_s,
            "select_fraction": select_s / train_s if train_s else None,
            "settings": selector.settings,
        }  # fmt: skip

    def score(epoch_done: int) -> dict[str, Any] | None:
        nonlocal select_s, wall_s
        t_select = time.perf_counter()
        mode = model.training
        model.eval()
        try:
            with isolated_rng():
                result = selector.score(model, epoch_done)
        finally:
            model.train(mode)
        seconds = time.perf_counter() - t_select
        select_s += seconds
        wall_s += seconds
        if result is None:
            return None
        if not isinstance(result.get("score"), int | float):
            raise ValueError(f"train: the selector's score must be a number, got {result!r}")
        logger.info(
            "selection at epoch %d: score %s in %.1f s (%.1f s scoring vs %.1f s training)",
            epoch_done, result["score"], seconds, select_s, train_s,
        )  # fmt: skip
        return {**result, "seconds": seconds}

    def evaluate_and_save(epoch_done: int, loss: float, mse: float, p: float, window: list[float]):
        nonlocal best_val, best_epoch, best_key, wall_s
        t_eval = time.perf_counter()
        val_mse, gate_rate = _validate(model, val_data)
        gen_mse, _ = _validate(model, gen_data)
        wall_s += time.perf_counter() - t_eval
        chosen = None if selector is None else score(epoch_done)
        record = {
            "epoch": epoch_done, "wall_s": wall_s, "train_s": train_s, "train_loss": loss,
            "train_mse": mse, "val_mse": val_mse, "gen_mse": gen_mse,
            "gate_open_rate": gate_rate, "teacher_prob": p, "epoch_s": sum(window) / len(window),
        }  # fmt: skip
        if chosen is not None:
            record["selection"] = chosen
        history.append(record)
        if selector is None:
            improved = math.isfinite(val_mse) and val_mse < best_val
            keep = improved or best_epoch == 0  # a non-finite first score is kept, then replaced
        else:  # the highest score, then the lowest finite val MSE, then the earliest epoch
            key = None
            if chosen is not None:
                key = [float(chosen["score"]), -val_mse if math.isfinite(val_mse) else -math.inf]
            improved = key is not None and (best_key is None or key > best_key)
            best_key = key if improved else best_key
            keep = improved or best_epoch == 0
        if keep:
            best_val = val_mse if improved or selector is not None else best_val
            best_epoch = epoch_done
            save_checkpoint(out, model, task=task, summary=summary(epoch_done))
        state = {
            "format_version": _STATE_VERSION, "task": task,
            "model_config": model.config.to_dict(), "train_config": config.to_dict(),
            "epoch": epoch_done, "model_state": model.state_dict(),
            "optimizer_state": optimizer.state_dict(), "batch_rng": batch_gen.get_state(),
            "model_rng": model_gen.get_state(), "torch_rng": torch.get_rng_state(),
            "history": history, "best_val_mse": best_val, "best_epoch": best_epoch,
            "train_s": train_s, "wall_s": wall_s, "legs": legs,
        }  # fmt: skip
        if selector is not None:
            state["selection"] = {
                "settings": selector.settings, "best_key": best_key, "select_s": select_s,
            }  # fmt: skip
        write_torch(state_path, state)
        _write_metrics(metrics_path, history)
        if epoch_done in config.snapshots:
            snap = snapshot_path(out, epoch_done)
            atomic_write(snap, lambda tmp: shutil.copyfile(out, tmp))
        logger.info(
            "epoch %d/%d loss %.3g val_mse %.3g gen_mse %s gate_open %s p %.3f (%.2f s/epoch)",
            epoch_done, config.epochs, loss, val_mse, _fmt(gen_mse), _fmt(gate_rate), p,
            record["epoch_s"],
        )  # fmt: skip
        return record

    previous_threads = torch.get_num_threads()
    if config.num_threads is not None:
        torch.set_num_threads(config.num_threads)
    latest: dict[str, Any] = history[-1] if history else {}
    window: list[float] = []
    epoch = start
    try:
        for epoch in range(start, config.epochs):
            t_epoch = time.perf_counter()
            p = config.teacher_prob(epoch)
            loss, mse = _train_epoch(model, optimizer, train_data, config, p, batch_gen, model_gen)
            if not math.isfinite(loss):
                raise FloatingPointError(
                    f"train: loss became {loss} in epoch {epoch + 1}; last good checkpoint {out}"
                )
            seconds = time.perf_counter() - t_epoch
            train_s += seconds
            wall_s += seconds
            window.append(seconds)
            if (epoch + 1) % config.eval_every == 0 or epoch + 1 == config.epochs:
                latest = evaluate_and_save(epoch + 1, loss, mse, p, window)
                window = []
            if progress is not None:
                progress({
                    "epoch": epoch + 1, "epochs": config.epochs, "loss": loss,
                    "val_mse": latest.get("val_mse"), "gen_mse": latest.get("gen_mse"),
                    "gate_open_rate": latest.get("gate_open_rate"), "teacher_prob": p,
                    "epoch_s": seconds,
                })  # fmt: skip
    except KeyboardInterrupt:
        logger.warning(
            "training interrupted in epoch %d; best checkpoint %s and resume file %s are intact",
            epoch + 1, out, state_path,
        )  # fmt: skip
        raise
    finally:
        torch.set_num_threads(previous_threads)
    done = max(start, config.epochs)
    if done > start or not is_complete(out):  # rewrite the best weights with the full summary
        best_model, _ = load_checkpoint(out, task=task)
        save_checkpoint(out, best_model, task=task, summary=summary(done))
    per_epoch = train_s / max(done, 1)
    logger.info("trained %d epochs, %.2f s/epoch; best val_mse %.4g at epoch %d -> %s",
                done, per_epoch, best_val, best_epoch, out)  # fmt: skip
    selection = None
    if selector is not None:
        selection = selection_summary(next((h for h in history if h["epoch"] == best_epoch), {}))
        logger.info(
            "selected epoch %s (score %s); %.1f s scoring in %d rounds, %.1f s training (%.1f%%)",
            selection["epoch"], selection.get("score"), select_s, selection["rounds"], train_s,
            100 * (selection["select_fraction"] or 0.0),
        )  # fmt: skip
    return TrainResult(
        history=history, best_epoch=best_epoch, best_val_mse=best_val, epochs_completed=done,
        seconds_per_epoch=per_epoch, checkpoint=out, state_path=state_path,
        metrics_path=metrics_path, selection=selection,
    )  # fmt: skip


def is_complete(out: Path) -> bool:
    """Whether the checkpoint at ``out`` already carries a complete run's summary."""
    if not out.exists():
        return False
    _, meta = load_checkpoint(out)
    return bool(meta["summary"].get("complete"))


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.3g}"
