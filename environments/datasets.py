"""Dataset generation and the dataset file layout (DESIGN.md 3.3 and 5).

A dataset is a folder with ``train.npz``, ``val.npz``, ``test.npz`` and ``meta.json``. Each split
holds ``obs`` float32 [S, T+1, obs_dim], ``actions`` float32 [S, T, act_dim] and per-step bool
event arrays [S, T+1] aligned with ``obs`` (RRC: ``controlled``; Shepherd: ``gate_open``,
``cage_carried``, ``caught``, ``visible``). This module alone writes and reads that layout, so
generator and loader cannot drift apart.

Generation runs the batched torch simulators on whole chunks of sequences and keeps sequences
until the balance quotas are met. Files are written to a hidden sibling folder and moved into
place only when complete, so an interrupted run never leaves a dataset that looks finished.

Symbols: S = sequences, T = steps per sequence, C = candidates per chunk.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from environments import robot_remote_control as rrc
from environments import shepherd as shp

logger = logging.getLogger(__name__)

SPLITS = ("train", "val", "test")
FORMAT_VERSION = 1
TASKS = ("rrc", "shepherd")
POLICIES = {"rrc": ("time", "random"), "shepherd": ("random",)}
DEFAULT_SIZES = {"rrc": (6400, 6400, 6400), "shepherd": (12800, 6400, 12800)}
DEFAULT_STEPS = {"rrc": 50, "shepherd": 100}
EVENTS = {"rrc": ("controlled",), "shepherd": ("gate_open", "cage_carried", "caught", "visible")}
OBS_DIMS = {"rrc": (rrc.OBS_DIM, rrc.ACT_DIM), "shepherd": (shp.OBS_DIM, shp.ACT_DIM)}
SHEPHERD_BIASED_FRACTION = 0.75  # sequences whose moves favour up and left (towards the lever)
SHEPHERD_BIAS_PROB = 0.5  # per step of a biased sequence: chance of an up-left move
SHEPHERD_LEVER_FRACTION = 0.75
SHEPHERD_CAUGHT_FRACTION = 0.25

Progress = Callable[[int, int], None]  # (sequences accepted so far, sequences wanted)


class DatasetError(ValueError):
    """A dataset folder or file is missing, incomplete or malformed."""


@dataclass(frozen=True, kw_only=True)
class GenerateConfig:
    """What to generate."""

    task: str
    """``"rrc"`` or ``"shepherd"``."""
    policy: str = "random"
    """RRC: ``"time"`` (D_time, action size grows with t) or ``"random"`` (D_random)."""
    sizes: tuple[int, int, int] | None = None
    """Sequences in (train, val, test); None takes the paper's sizes."""
    seed: int = 0
    """Seed of the whole dataset; each split draws from its own child seed."""
    steps: int | None = None
    """Actions per sequence T (None: 50 for RRC, 100 for Shepherd)."""
    chunk: int = 16384
    """Candidate sequences simulated per batch."""
    constant_speed: bool = False
    """Shepherd: use the released code's constant sheep speed 0.025."""
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {self.task!r}")
        if self.policy not in POLICIES[self.task]:
            raise ValueError(
                f"policy for task {self.task!r} must be one of {POLICIES[self.task]}, "
                f"got {self.policy!r}"
            )
        sizes = DEFAULT_SIZES[self.task] if self.sizes is None else tuple(self.sizes)
        if len(sizes) != 3 or not all(isinstance(s, int) and s >= 2 for s in sizes):
            raise ValueError(
                f"sizes must be three integers >= 2 (train, val, test), got {self.sizes!r}"
            )
        object.__setattr__(self, "sizes", sizes)
        steps = DEFAULT_STEPS[self.task] if self.steps is None else self.steps
        if not isinstance(steps, int) or steps < 2:
            raise ValueError(f"steps must be an integer >= 2, got {self.steps!r}")
        object.__setattr__(self, "steps", steps)
        if self.chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {self.chunk}")


def spec_hash(config: GenerateConfig) -> str:
    """Hash of everything that defines the data distribution (not sizes or seed)."""
    module = rrc if config.task == "rrc" else shp
    constants = {k: v for k, v in vars(module).items() if k.isupper()}
    spec = dict(task=config.task, policy=config.policy, steps=config.steps,
                constant_speed=config.constant_speed, constants=constants,
                shepherd=[SHEPHERD_BIASED_FRACTION, SHEPHERD_BIAS_PROB,
                          SHEPHERD_LEVER_FRACTION, SHEPHERD_CAUGHT_FRACTION])  # fmt: skip
    return hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:16]


# --- policies ---------------------------------------------------------------------------
def rrc_actions(policy: str, c: int, steps: int, g: torch.Generator) -> torch.Tensor:
    """RRC action sequences ``[C, T, 2]``.

    ``time``: a random direction with magnitude ``linspace(0.0001, 1, T)[t]`` (D_time);
    ``random``: i.i.d. uniform in [-1, 1]^2 (D_random).
    """
    if policy == "random":
        return torch.rand(c, steps, 2, generator=g) * 2.0 - 1.0
    angle = torch.rand(c, steps, generator=g) * (2.0 * math.pi)
    magnitude = torch.linspace(0.0001, 1.0, steps)  # [T]
    return torch.stack([angle.cos(), angle.sin()], dim=-1) * magnitude[None, :, None]


def shepherd_actions(c: int, steps: int, g: torch.Generator) -> torch.Tensor:
    """Shepherd action sequences ``[C, T, 3]``.

    Uniform random; in 75% of the sequences each step is, with probability 0.5, an up-left move
    drawn from [-1, 0] x [0, 1] instead (so that the lever gets hit).
    """
    a = torch.rand(c, steps, 3, generator=g) * 2.0 - 1.0
    biased_seq = torch.rand(c, 1, generator=g) < SHEPHERD_BIASED_FRACTION
    biased_step = biased_seq & (torch.rand(c, steps, generator=g) < SHEPHERD_BIAS_PROB)
    up_left = torch.stack([-a[..., 0].abs(), a[..., 1].abs()], dim=-1)
    a[..., :2] = torch.where(biased_step[..., None], up_left, a[..., :2])
    return a


# --- simulation ---------------------------------------------------------------------------
def _simulate_rrc(config: GenerateConfig, c: int, g: torch.Generator) -> dict[str, torch.Tensor]:
    sim = rrc.RRCSimulator()
    actions = rrc_actions(config.policy, c, config.steps, g)
    state = sim.sample_initial(c, g)
    obs, controlled = [sim.observe(state)], [state.controlled]
    for t in range(config.steps):
        state = sim.step(state, actions[:, t])
        obs.append(sim.observe(state))
        controlled.append(state.controlled)
    return {"obs": torch.stack(obs, 1), "actions": actions,
            "controlled": torch.stack(controlled, 1)}  # fmt: skip


def sample_shepherd_initial(
    c: int, g: torch.Generator, constant_speed: bool = False
) -> shp.ShepherdState:
    """Random Shepherd start states (the distribution of :meth:`ShepherdEnv.reset`)."""
    (fx0, fx1), (fy0, fy1) = shp.FIELD
    lo, hi = torch.tensor([fx0, fy0]), torch.tensor([fx1, fy1])
    agent = lo + torch.rand(c, 2, generator=g) * (hi - lo)
    cage = lo + torch.rand(c, 2, generator=g) * (hi - lo)
    sheep_x = shp.SHEEP_X[0] + torch.rand(c, generator=g) * (shp.SHEEP_X[1] - shp.SHEEP_X[0])
    sheep = torch.stack([sheep_x, torch.full((c,), shp.SHEEP_START_Y)], dim=-1)
    wall = shp.WALL_HEIGHT[0] + torch.rand(c, generator=g) * (
        shp.WALL_HEIGHT[1] - shp.WALL_HEIGHT[0]
    )
    if constant_speed:
        speed = torch.full((c,), shp.CONSTANT_SHEEP_SPEED)
    else:
        lo_v, hi_v = shp.SHEEP_SPEED
        speed = lo_v + torch.rand(c, generator=g) * (hi_v - lo_v)
    false = torch.zeros(c, dtype=torch.bool)
    return shp.ShepherdState(agent, cage, sheep, speed, wall, false, false, false)


def _simulate_shepherd(config: GenerateConfig, c: int, g: torch.Generator):
    sim = shp.ShepherdSimulator()
    actions = shepherd_actions(c, config.steps, g)
    state = sample_shepherd_initial(c, g, config.constant_speed)

    def record(s):
        return s.gate_open, s.carried, s.caught, sim.visible(s)

    obs, events = [sim.observe(state)], [record(state)]
    for t in range(config.steps):
        state = sim.step(state, actions[:, t])
        obs.append(sim.observe(state))
        events.append(record(state))
    out = {"obs": torch.stack(obs, 1), "actions": actions}
    for i, name in enumerate(EVENTS["shepherd"]):
        out[name] = torch.stack([e[i] for e in events], 1)
    return out


def _category(task: str, chunk: dict[str, torch.Tensor]) -> torch.Tensor:
    """Balance category per sequence ``[C]``.

    RRC: 1 = controlled at some point, else 0. Shepherd: 2 = caught, 1 = lever activated but
    not caught, 0 = lever not activated.
    """
    if task == "rrc":
        return chunk["controlled"][:, -1].long()
    return chunk["gate_open"][:, -1].long() + chunk["caught"][:, -1].long()


def _quotas(task: str, size: int) -> list[int]:
    if task == "rrc":
        return [size - size // 2, size // 2]
    caught = round(SHEPHERD_CAUGHT_FRACTION * size)
    lever = round(SHEPHERD_LEVER_FRACTION * size)
    return [size - lever, lever - caught, caught]


def generate_split(
    config: GenerateConfig, size: int, seed: int, progress: Progress | None = None
) -> dict[str, np.ndarray]:
    """Generate one balanced split of ``size`` sequences.

    Returns:
        Arrays ``obs`` [S, T+1, obs_dim], ``actions`` [S, T, act_dim] and the bool event arrays
        [S, T+1], in random order.
    """
    g = torch.Generator().manual_seed(seed)
    simulate = _simulate_rrc if config.task == "rrc" else _simulate_shepherd
    quotas = _quotas(config.task, size)
    kept: list[list[dict[str, torch.Tensor]]] = [[] for _ in quotas]
    have = [0] * len(quotas)
    candidates = 0
    while any(h < q for h, q in zip(have, quotas, strict=True)):
        chunk = simulate(config, config.chunk, g)
        candidates += config.chunk
        category = _category(config.task, chunk)
        for k, quota in enumerate(quotas):
            idx = torch.nonzero(category == k).flatten()[: quota - have[k]]
            if len(idx):
                kept[k].append({name: v[idx] for name, v in chunk.items()})
                have[k] += len(idx)
        if progress is not None:
            progress(sum(have), size)
        if candidates > 2000 * size + 10 * config.chunk:
            raise RuntimeError(f"generate_split: could not fill the balance quotas {quotas}")
    parts = [p for group in kept for p in group]
    data = {name: torch.cat([p[name] for p in parts]) for name in parts[0]}
    order = torch.randperm(size, generator=g)
    logger.info("generated %d sequences from %d candidates", size, candidates)
    return {name: v[order].numpy() for name, v in data.items()}


def split_statistics(task: str, arrays: dict[str, np.ndarray]) -> dict[str, float]:
    """Balance and event statistics of one split (stored in ``meta.json``)."""
    if task == "rrc":
        return {"controlled_fraction": float(arrays["controlled"][:, -1].mean())}
    return {
        "lever_fraction": float(arrays["gate_open"][:, -1].mean()),
        "caught_fraction": float(arrays["caught"][:, -1].mean()),
        "occluded_fraction": float((~arrays["visible"]).any(axis=1).mean()),
    }


def _check_output(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise DatasetError(f"output {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / "meta.json").exists():
        raise DatasetError(f"output folder {out} is not empty and holds no dataset; refusing")
    parent = out.parent
    while not parent.exists():
        parent = parent.parent
    if not os.access(parent, os.W_OK | os.X_OK):
        raise DatasetError(f"output folder {out} is not writable (no write access to {parent})")


def generate_dataset(
    config: GenerateConfig, out: str | Path, progress: Progress | None = None
) -> Path:
    """Generate the three splits and write them as a dataset folder ``out``.

    Checks the output location before any work; writes into a hidden ``.partial`` sibling and
    renames it to ``out`` only when every file is complete. An existing dataset at ``out`` is
    replaced.

    Returns:
        The dataset folder.
    """
    out = Path(out)
    _check_output(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        seeds = np.random.SeedSequence(config.seed).generate_state(len(SPLITS)).tolist()
        total, done = sum(config.sizes), 0
        stats = {}
        for split, size, seed in zip(SPLITS, config.sizes, seeds, strict=True):

            def split_progress(n, _size, _done=done):
                if progress is not None:
                    progress(_done + n, total)

            arrays = generate_split(config, size, seed, split_progress)
            np.savez(tmp / f"{split}.npz", **arrays)
            stats[split] = split_statistics(config.task, arrays)
            done += size
        obs_dim, act_dim = OBS_DIMS[config.task]
        meta = {
            "format_version": FORMAT_VERSION,
            "task": config.task,
            "policy": config.policy,
            "sizes": dict(zip(SPLITS, config.sizes, strict=True)),
            "steps": config.steps,
            "obs_dim": obs_dim,
            "act_dim": act_dim,
            "events": list(EVENTS[config.task]),
            "seed": config.seed,
            "config": asdict(config),
            "spec_hash": spec_hash(config),
            "package_version": _package_version(),
            "statistics": stats,
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _package_version() -> str:
    try:
        from importlib.metadata import version

        return version("gatelord")
    except Exception:  # noqa: BLE001 - running from a source tree without installation
        return "unknown"


# --- loading ------------------------------------------------------------------------------
def load_meta(folder: str | Path) -> dict:
    """Read and check ``meta.json`` of a dataset folder."""
    folder = Path(folder)
    path = folder / "meta.json"
    if not path.is_file():
        raise DatasetError(
            f"{folder} is not a complete dataset: {path.name} is missing "
            "(was generation interrupted? run `gatelord generate` again)"
        )
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path}: not valid JSON ({err})") from None
    for key in ("task", "obs_dim", "act_dim", "events", "steps"):
        if key not in meta:
            raise DatasetError(f"{path}: field {key!r} is missing")
    if meta["task"] not in TASKS:
        raise DatasetError(f"{path}: field 'task' must be one of {TASKS}, got {meta['task']!r}")
    return meta


def load_split(folder: str | Path, split: str, meta: dict | None = None) -> dict[str, np.ndarray]:
    """Load and validate one split; errors name the file and the field.

    Returns:
        ``obs`` [S, T+1, obs_dim], ``actions`` [S, T, act_dim] and event arrays [S, T+1].
    """
    folder = Path(folder)
    meta = load_meta(folder) if meta is None else meta
    path = folder / f"{split}.npz"
    if not path.is_file():
        raise DatasetError(f"{path}: split file is missing")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except Exception as err:  # noqa: BLE001 - any unreadable file is the same user error
        raise DatasetError(f"{path}: not a readable .npz file ({err})") from None
    _validate(path, arrays, meta)
    return arrays


def _validate(path: Path, arrays: dict[str, np.ndarray], meta: dict) -> None:
    def fail(name: str, what: str):
        raise DatasetError(f"{path}: field {name!r} {what}")

    for name in ("obs", "actions", *meta["events"]):
        if name not in arrays:
            fail(name, "is missing")
    obs, act = arrays["obs"], arrays["actions"]
    for name, arr, dim in (("obs", obs, meta["obs_dim"]), ("actions", act, meta["act_dim"])):
        if arr.dtype != np.float32:
            fail(name, f"must be float32, got {arr.dtype}")
        if arr.ndim != 3 or arr.shape[-1] != dim:
            fail(name, f"must be [S, T, {dim}] for task {meta['task']!r}, got {arr.shape}")
        if not np.isfinite(arr).all():
            fail(name, "contains NaN or inf")
    s, t1 = obs.shape[:2]
    if act.shape[:2] != (s, t1 - 1):
        fail("actions", f"must be [S={s}, T={t1 - 1}, A] to match obs {obs.shape}, got {act.shape}")
    for name in meta["events"]:
        ev = arrays[name]
        if ev.dtype != np.bool_ or ev.shape != (s, t1):
            fail(name, f"must be bool [S={s}, T+1={t1}], got {ev.dtype} {ev.shape}")


def load_dataset(
    folder: str | Path, splits=SPLITS
) -> tuple[dict, dict[str, dict[str, np.ndarray]]]:
    """Load ``meta.json`` and the given splits of a dataset folder.

    Returns:
        (meta, {split: arrays}).
    """
    meta = load_meta(folder)
    return meta, {split: load_split(folder, split, meta) for split in splits}
