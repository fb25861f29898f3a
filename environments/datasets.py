"""Dataset generation and the dataset file layout (docs/datasets.md).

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

import contextlib
import json
import logging
import math
import os
import shutil
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.files import publish_folder, settings_hash
from core.locks import FolderLock
from core.noise import powerlaw_series
from core.worlds import get_world, world_names
from environments import robot_remote_control as rrc
from environments import shepherd as shp
from environments._geometry import clip_box_torch

logger = logging.getLogger(__name__)

SPLITS = ("train", "val", "test")
FORMAT_VERSION = 1
# The worlds this module generates, and their dataset kinds ("policies" here), sizes, steps and
# events, as the registry (core.worlds) gives them. This module loads the datasets of every
# registered world (Fetch: fetch_data.py, Billiard: billiard_data.py generate theirs).
TASKS = ("rrc", "shepherd")
POLICIES = {task: tuple(get_world(task).datasets) for task in TASKS}
DEFAULT_POLICY = {task: get_world(task).default_dataset for task in TASKS}
DEFAULT_SIZES = {task: get_world(task).dataset(None).sizes for task in TASKS}
DEFAULT_STEPS = {task: get_world(task).dataset(None).steps for task in TASKS}
EVENTS = {task: get_world(task).events for task in TASKS}
OBS_DIMS = {task: (get_world(task).obs_dim, get_world(task).act_dim) for task in TASKS}
# Shepherd policy "released" (the default; the authors' released generator): four
# equal parts, every sequence starting with the cage carried.
SHEPHERD_PARTS = ("closed-left", "open-left", "open-right", "caught-right")
SHEPHERD_CAGE_OFFSET = 0.05  # the cage starts within +/- this of the agent (per axis)
SHEPHERD_GRASP_FLIP_PROB = 0.1  # per step: the sign f_t of a[2] = 0.5 u + 0.5 f_t flips
SHEPHERD_BIAS_ON_PROB = 0.02  # per step, right-start parts: the up / the left bias switches on
SHEPHERD_OPEN_WINDOW = (0.3, 0.7)  # "open" parts: gate closed at 0.3 T, open at 0.7 T
# Start distributions of the released code (before clipping to the field): left x = -5 + 8 u,
# right x = 1 + 2 u, both y = -2 + 2 u.
SHEPHERD_START_X = {"left": (-5.0, 3.0), "right": (1.0, 3.0)}
SHEPHERD_START_Y = (-2.0, 0.0)
# Beyond the released generator (``action_beta > 0``): this fraction of every part's sequences
# takes its actions from colored noise, as iCEM samples them, with this std before clipping.
SHEPHERD_COLORED_FRACTION = 0.5
SHEPHERD_COLORED_STD = 0.8  # x colorednoise's series (marginal std ~1.2 at beta 3): ~30% at +-1
# Shepherd policy "random" (the first version of this module; kept to reproduce old datasets):
# i.i.d. actions, the cage not carried at the start, categories lever 75% / caught 25%.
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
    policy: str | None = None
    """RRC: ``"time"`` (D_time, action size grows with t, the default) or ``"random"``
    (D_random). Shepherd: ``"released"`` (the default: four parts as the authors' released
    generator, cage carried at the start, grasps in phases) or ``"random"`` (this module's first,
    i.i.d. version)."""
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
    action_beta: float = 0.0
    """Shepherd ``released`` only. 0 (default): the released generator's i.i.d. actions. > 0:
    ``SHEPHERD_COLORED_FRACTION`` of every part's sequences draw all three action dims from
    colored noise with power spectrum 1 / f**action_beta over time (iCEM uses beta = 3), std
    ``SHEPHERD_COLORED_STD``, clipped to [-1, 1] - smooth, persistent, often saturated moves,
    the cage dropped at once or carried for long stretches, as in a plan - with the parts'
    biases and acceptance rules unchanged."""
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {self.task!r}")
        if self.policy is None:
            object.__setattr__(self, "policy", DEFAULT_POLICY[self.task])
        if self.policy not in POLICIES[self.task]:
            raise ValueError(
                f"policy for task {self.task!r} must be one of {POLICIES[self.task]}, "
                f"got {self.policy!r}"
            )
        kind = get_world(self.task).dataset(self.policy)
        sizes = kind.sizes if self.sizes is None else tuple(self.sizes)
        if len(sizes) != 3 or not all(isinstance(s, int) and s >= 2 for s in sizes):
            raise ValueError(
                f"sizes must be three integers >= 2 (train, val, test), got {self.sizes!r}"
            )
        object.__setattr__(self, "sizes", sizes)
        steps = kind.steps if self.steps is None else self.steps
        if not isinstance(steps, int) or steps < 2:
            raise ValueError(f"steps must be an integer >= 2, got {self.steps!r}")
        object.__setattr__(self, "steps", steps)
        if self.chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {self.chunk}")
        if not (math.isfinite(self.action_beta) and self.action_beta >= 0):
            raise ValueError(f"action_beta must be a finite number >= 0, got {self.action_beta!r}")
        if self.action_beta > 0 and (self.task, self.policy) != ("shepherd", "released"):
            raise ValueError(
                f"action_beta applies to the Shepherd 'released' policy only, got task "
                f"{self.task!r}, policy {self.policy!r}"
            )


def spec_hash(config: GenerateConfig) -> str:
    """Hash of everything that defines the data distribution (not sizes or seed)."""
    module = rrc if config.task == "rrc" else shp
    constants = {k: v for k, v in vars(module).items() if k.isupper()}
    spec = dict(task=config.task, policy=config.policy, steps=config.steps,
                constant_speed=config.constant_speed, constants=constants,
                action_beta=config.action_beta,
                colored=[SHEPHERD_COLORED_FRACTION, SHEPHERD_COLORED_STD],
                shepherd=[SHEPHERD_BIASED_FRACTION, SHEPHERD_BIAS_PROB,
                          SHEPHERD_LEVER_FRACTION, SHEPHERD_CAUGHT_FRACTION],
                released=[SHEPHERD_PARTS, SHEPHERD_CAGE_OFFSET, SHEPHERD_GRASP_FLIP_PROB,
                          SHEPHERD_BIAS_ON_PROB, SHEPHERD_OPEN_WINDOW, SHEPHERD_START_X,
                          SHEPHERD_START_Y])  # fmt: skip
    return settings_hash(spec, compact=False)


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
    actions = rrc_actions(config.policy, c, config.steps, g)
    return _run_rrc(rrc.RRCSimulator().sample_initial(c, g), actions)


def _run_rrc(state: rrc.RRCState, actions: torch.Tensor) -> dict[str, torch.Tensor]:
    """Step ``[C]`` RRC worlds through ``actions [C, T, 2]`` (the data's thresholds)."""
    sim = rrc.RRCSimulator()
    obs, controlled = [sim.observe(state)], [state.controlled]
    for t in range(actions.shape[1]):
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


def _simulate_shepherd(
    config: GenerateConfig,
    c: int,
    g: torch.Generator,
    *,
    state: shp.ShepherdState | None = None,
    policy: Callable[[torch.Tensor], torch.Tensor] | None = None,
):
    """Simulate C sequences; without ``state`` / ``policy`` the first version's i.i.d. data."""
    if policy is None:
        actions = shepherd_actions(c, config.steps, g)
        state = sample_shepherd_initial(c, g, config.constant_speed)
        policy = _fixed_policy(actions)
    return _run_shepherd(state, policy, config.steps)


def _fixed_policy(actions: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
    """A policy that plays ``actions [C, T, A]`` step by step, whatever the state."""
    fixed = iter(actions.unbind(1))
    return lambda _gate_open: next(fixed)


def _run_shepherd(
    state: shp.ShepherdState, policy: Callable[[torch.Tensor], torch.Tensor], steps: int
) -> dict[str, torch.Tensor]:
    """Step ``[C]`` Shepherd worlds ``steps`` times under ``policy(gate_open) -> [C, 3]``."""
    sim = shp.ShepherdSimulator()  # the data's thresholds, also for planning-start states

    def record(s):
        return s.gate_open, s.carried, s.caught, sim.visible(s)

    obs, events, taken = [sim.observe(state)], [record(state)], []
    for _ in range(steps):
        taken.append(policy(state.gate_open))
        state = sim.step(state, taken[-1])
        obs.append(sim.observe(state))
        events.append(record(state))
    out = {"obs": torch.stack(obs, 1), "actions": torch.stack(taken, 1)}
    for i, name in enumerate(EVENTS["shepherd"]):
        out[name] = torch.stack([e[i] for e in events], 1)
    return out


def replay(task: str, start: Any, actions: torch.Tensor) -> dict[str, torch.Tensor]:
    """Ground-truth sequences of action sequences ``[C, T, A]`` from one start state.

    ``start`` is a batch-1 simulator state (``env.unwrapped.get_state()``, e.g. a planning
    start: Shepherd's agent at the right holding the cage). The worlds step with the data's
    thresholds - not the planning env's enlarged radii - so the sequences come from the world
    the datasets describe and can be trained on beside them (``jobs.refine``).

    Returns:
        ``obs [C, T+1, obs_dim]``, ``actions [C, T, A]`` and the task's event flags
        ``[C, T+1]`` (:data:`EVENTS`), as :func:`generate_split` makes them (as tensors).

    Raises:
        ValueError: for a task without a torch simulator here or actions of the wrong shape.
    """
    if task not in TASKS:
        raise ValueError(f"replay: task must be one of {TASKS}, got {task!r}")
    act_dim = OBS_DIMS[task][1]
    if actions.ndim != 3 or actions.shape[-1] != act_dim:
        raise ValueError(f"replay: actions must be [C, T, {act_dim}], got {tuple(actions.shape)}")
    c = actions.shape[0]
    state = type(start)(*(x.expand(c, *x.shape[1:]).clone() for x in start))
    if task == "rrc":
        return _run_rrc(state, actions)
    return _run_shepherd(state, _fixed_policy(actions), actions.shape[1])


def sample_shepherd_released_initial(
    c: int, side: str, g: torch.Generator, constant_speed: bool = False
) -> shp.ShepherdState:
    """Start states of the released generator: agent left or right, holding the cage.

    The agent is drawn as in the released code (x = -5 + 8 u on the ``"left"``, 1 + 2 u on the
    ``"right"``; y = -2 + 2 u) and clipped to the field (the released code clipped only after
    the first step); the cage lies within +/- ``SHEPHERD_CAGE_OFFSET`` of it, clipped, carried.
    Sheep, wall and speed as in :func:`sample_shepherd_initial`.
    """
    (x0, x1), (y0, y1) = SHEPHERD_START_X[side], SHEPHERD_START_Y
    u = torch.rand(c, 2, generator=g)
    agent = torch.stack([x0 + (x1 - x0) * u[:, 0], y0 + (y1 - y0) * u[:, 1]], -1)
    agent = clip_box_torch(agent, shp.FIELD)
    offset = (torch.rand(c, 2, generator=g) * 2.0 - 1.0) * SHEPHERD_CAGE_OFFSET
    cage = clip_box_torch(agent + offset, shp.FIELD)
    rest = sample_shepherd_initial(c, g, constant_speed)
    return rest._replace(agent=agent, cage=cage, carried=torch.ones(c, dtype=torch.bool))


class ReleasedPolicy:
    """The released generator's random actions for C sequences, one step at a time.

    ``a[0:2] ~ U[-1, 1]``; the grasp ``a[2] = 0.5 u + 0.5 f_t`` with u ~ U[-1, 1] and a sign f_t
    (from +1) that flips with probability ``SHEPHERD_GRASP_FLIP_PROB`` before each step, so the
    cage is carried and dropped in phases of ~10 steps. With ``biased`` (the right-start
    parts) an up and a left bias each switch on at their own random step (probability
    ``SHEPHERD_BIAS_ON_PROB`` per step; the switching step itself is not biased) and then act
    until the gate is open: ``a_y <- 0.5 a_y + 0.5``, ``a_x <- 0.5 a_x - 0.5``.
    """

    def __init__(
        self, c: int, biased: bool, g: torch.Generator, *, beta: float = 0.0, steps: int = 0
    ):
        self.c, self.biased, self.g = c, biased, g
        self.sign = torch.ones(c)
        self.up = torch.zeros(c, dtype=torch.bool)
        self.left = torch.zeros(c, dtype=torch.bool)
        self.t = 0
        self.colored = self.noise = None
        if beta > 0:  # GenerateConfig.action_beta: part of the sequences from colored noise
            self.colored = torch.rand(c, generator=g) < SHEPHERD_COLORED_FRACTION
            self.noise = _colored_actions(beta, c, steps, g)  # [C, T, 3]

    def __call__(self, gate_open: torch.Tensor) -> torch.Tensor:
        """Actions ``[C, 3]`` for the next step, given the gate as it is now."""
        c, g = self.c, self.g
        a = torch.rand(c, 3, generator=g) * 2.0 - 1.0
        flip = torch.rand(c, generator=g) < SHEPHERD_GRASP_FLIP_PROB
        self.sign = torch.where(flip, -self.sign, self.sign)
        a[:, 2] = 0.5 * a[:, 2] + 0.5 * self.sign
        if self.colored is not None:
            a = torch.where(self.colored[:, None], self.noise[:, self.t], a)
        self.t += 1
        if self.biased:
            switch = torch.rand(c, 2, generator=g) < SHEPHERD_BIAS_ON_PROB
            push_up, push_left = self.up & ~gate_open, self.left & ~gate_open
            a[:, 1] = torch.where(push_up, 0.5 * a[:, 1] + 0.5, a[:, 1])
            a[:, 0] = torch.where(push_left, 0.5 * a[:, 0] - 0.5, a[:, 0])
            self.up, self.left = self.up | switch[:, 0], self.left | switch[:, 1]
        return a


def _colored_actions(beta: float, c: int, steps: int, g: torch.Generator) -> torch.Tensor:
    """``[C, T, 3]`` colored noise (1 / f**beta over time), std SHEPHERD_COLORED_STD, clipped."""
    rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,), generator=g)))
    noise = powerlaw_series(beta, (c, 3, steps), rng)
    noise = torch.from_numpy(np.ascontiguousarray(noise.transpose(0, 2, 1))).float()
    return (SHEPHERD_COLORED_STD * noise).clamp(-1.0, 1.0)


def shepherd_part_accepted(part: str, chunk: dict[str, torch.Tensor]) -> torch.Tensor:
    """``[C]`` bool: which simulated sequences belong to the released generator's ``part``.

    closed-left: the gate never opens; open-left / open-right: closed at step 0.3 T, open at
    0.7 T (30 and 70 of 100; open-right also: sheep not caught); caught-right: caught by T.
    """
    gate, caught = chunk["gate_open"], chunk["caught"]
    steps = gate.shape[1] - 1
    t_closed, t_open = (round(f * steps) for f in SHEPHERD_OPEN_WINDOW)
    in_window = ~gate[:, t_closed] & gate[:, t_open]
    return {
        "closed-left": ~gate[:, -1],
        "open-left": in_window,
        "open-right": in_window & ~caught[:, -1],
        "caught-right": caught[:, -1],
    }[part]


def _simulate_shepherd_part(config: GenerateConfig, part: str, c: int, g: torch.Generator):
    """C sequences of the released generator's ``part`` (before the acceptance test)."""
    side = part.split("-")[1]
    state = sample_shepherd_released_initial(c, side, g, config.constant_speed)
    policy = ReleasedPolicy(
        c, biased=side == "right", g=g, beta=config.action_beta, steps=config.steps
    )
    return _simulate_shepherd(config, c, g, state=state, policy=policy)


def _category(task: str, chunk: dict[str, torch.Tensor]) -> torch.Tensor:
    """Balance category per sequence ``[C]``.

    RRC: 1 = controlled at some point, else 0. Shepherd: 2 = caught, 1 = lever activated but
    not caught, 0 = lever not activated.
    """
    if task == "rrc":
        return chunk["controlled"][:, -1].long()
    return chunk["gate_open"][:, -1].long() + chunk["caught"][:, -1].long()


def _quotas(config: GenerateConfig, size: int) -> list[int]:
    task = config.task
    if task == "shepherd" and config.policy == "released":
        n = len(SHEPHERD_PARTS)
        return [size // n + (k < size % n) for k in range(n)]
    if task == "rrc":
        return [size - size // 2, size // 2]
    caught = round(SHEPHERD_CAUGHT_FRACTION * size)
    lever = round(SHEPHERD_LEVER_FRACTION * size)
    return [size - lever, lever - caught, caught]


def _draw_chunk(
    config: GenerateConfig, have: list[int], quotas: list[int], g: torch.Generator
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Simulate one chunk and give each sequence its category (-1: belongs to none).

    The released Shepherd generator simulates the first part whose quota is still open; the
    other policies simulate one distribution and sort it into categories.
    """
    if config.task == "shepherd" and config.policy == "released":
        k = next(k for k, (h, q) in enumerate(zip(have, quotas, strict=True)) if h < q)
        chunk = _simulate_shepherd_part(config, SHEPHERD_PARTS[k], config.chunk, g)
        accepted = shepherd_part_accepted(SHEPHERD_PARTS[k], chunk)
        return chunk, torch.where(accepted, k, -1)
    simulate = _simulate_rrc if config.task == "rrc" else _simulate_shepherd
    chunk = simulate(config, config.chunk, g)
    return chunk, _category(config.task, chunk)


def generate_split(
    config: GenerateConfig, size: int, seed: int, progress: Progress | None = None
) -> dict[str, np.ndarray]:
    """Generate one balanced split of ``size`` sequences.

    Returns:
        Arrays ``obs`` [S, T+1, obs_dim], ``actions`` [S, T, act_dim] and the bool event arrays
        [S, T+1], in random order.
    """
    g = torch.Generator().manual_seed(seed)
    quotas = _quotas(config, size)
    kept: list[list[dict[str, torch.Tensor]]] = [[] for _ in quotas]
    have = [0] * len(quotas)
    candidates = 0
    while any(h < q for h, q in zip(have, quotas, strict=True)):
        chunk, category = _draw_chunk(config, have, quotas, g)
        candidates += config.chunk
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
    carried = arrays["cage_carried"]
    return {
        "lever_fraction": float(arrays["gate_open"][:, -1].mean()),
        "caught_fraction": float(arrays["caught"][:, -1].mean()),
        "occluded_fraction": float((~arrays["visible"]).any(axis=1).mean()),
        "carried_at_start_fraction": float(carried[:, 0].mean()),
        "carried_any_fraction": float(carried.any(axis=1).mean()),
        "carried_step_fraction": float(carried.mean()),
    }


def check_output(out: Path) -> None:
    """Refuse an output that is a file, a non-empty folder without a dataset, or not writable."""
    if out.exists() and not out.is_dir():
        raise DatasetError(f"output {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / "meta.json").exists():
        raise DatasetError(f"output folder {out} is not empty and holds no dataset; refusing")
    parent = out.parent
    while not parent.exists():
        parent = parent.parent
    if not os.access(parent, os.W_OK | os.X_OK):
        raise DatasetError(f"output folder {out} is not writable (no write access to {parent})")


@contextlib.contextmanager
def staged_folder(out: str | Path, purpose: str = "dataset generation") -> Iterator[Path]:
    """Write a dataset folder atomically, one writer at a time.

    Locks ``out`` (:class:`~core.locks.FolderLock`, the sibling ``.NAME.lock``), yields a
    hidden sibling to fill, then moves it to ``out`` (replacing an existing dataset there) only
    if the block finishes; on any error or interrupt the partial folder is removed and ``out``
    is left as it was. Partial folders that killed runs left are removed first.

    Args:
        out: the dataset folder.
        purpose: what the lock says is writing the folder (shown to a refused writer).

    Raises:
        DatasetError: ``out`` is a file, a non-empty folder without a dataset, or not writable.
        FolderLocked: another process is writing ``out``.
    """
    out = Path(out)
    check_output(out)
    with FolderLock(out, purpose, sibling=True):
        for old in out.parent.glob(f".{out.name}.partial-*"):  # killed runs' (we hold the lock)
            shutil.rmtree(old, ignore_errors=True)
        tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
        tmp.mkdir()
        try:
            yield tmp
            publish_folder(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


def write_splits(
    folder: Path,
    sizes: tuple[int, int, int],
    seed: int,
    generate: Callable[[int, int, Progress], dict[str, np.ndarray]],
    statistics: Callable[[dict[str, np.ndarray]], dict],
    progress: Progress | None = None,
) -> dict[str, dict]:
    """Generate and write ``train/val/test.npz`` into ``folder``.

    Each split draws from its own child seed of ``seed``.

    Args:
        folder: where the split files go (e.g. the folder of :func:`staged_folder`).
        sizes: sequences per split.
        seed: the dataset's seed.
        generate: ``(size, split_seed, progress) -> arrays`` of one split.
        statistics: ``arrays -> dict`` stored per split in ``meta.json``.
        progress: called with (sequences done over all splits, total).

    Returns:
        {split: statistics}.
    """
    seeds = np.random.SeedSequence(seed).generate_state(len(SPLITS)).tolist()
    total, done, stats = sum(sizes), 0, {}
    for split, size, split_seed in zip(SPLITS, sizes, seeds, strict=True):

        def split_progress(n, _size, _done=done):
            if progress is not None:
                progress(_done + n, total)

        arrays = generate(size, split_seed, split_progress)
        np.savez(folder / f"{split}.npz", **arrays)
        stats[split] = statistics(arrays)
        done += size
    return stats


def generate_dataset(
    config: GenerateConfig, out: str | Path, progress: Progress | None = None
) -> Path:
    """Generate the three splits and write them as a dataset folder ``out``.

    Checks the output location before any work; writes into a hidden ``.partial`` sibling and
    renames it to ``out`` only when every file is complete (:func:`staged_folder`). An existing
    dataset at ``out`` is replaced.

    Returns:
        The dataset folder.
    """
    with staged_folder(out, f"gatelord generate --task {config.task}") as tmp:
        stats = write_splits(
            tmp, config.sizes, config.seed,
            lambda size, seed, on: generate_split(config, size, seed, on),
            lambda arrays: split_statistics(config.task, arrays), progress,
        )  # fmt: skip
        obs_dim, act_dim = OBS_DIMS[config.task]
        meta = {
            "format_version": FORMAT_VERSION,
            "task": config.task,
            "policy": config.policy,
            "sizes": dict(zip(SPLITS, config.sizes, strict=True)),
            "steps": config.steps,
            "obs_dim": obs_dim,
            "act_dim": act_dim,
            "events": list(get_world(config.task).dataset(config.policy).events),
            "seed": config.seed,
            "config": asdict(config),
            "spec_hash": spec_hash(config),
            "package_version": package_version(),
            "statistics": stats,
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
    return Path(out)


def generate_world(
    task: str,
    out: str | Path,
    *,
    dataset: str | None,
    sizes: tuple[int, int, int] | None,
    seed: int,
    progress: Progress | None = None,
    **options: Any,
) -> Path:
    """The registry's generator for ``task`` (``"rrc"`` or ``"shepherd"``): a dataset folder.

    Builds :class:`GenerateConfig` with ``policy=dataset`` and runs :func:`generate_dataset`.

    Args:
        task: the world.
        out: the dataset folder to write.
        dataset: the dataset kind (the config's ``policy``); None: the world's default.
        sizes: sequences in (train, val, test); None: the kind's paper sizes.
        seed: the dataset's seed.
        progress: called with (sequences done, total).
        **options: other :class:`GenerateConfig` fields (``steps``, ``chunk``,
            ``constant_speed``, ``action_beta``).

    Raises:
        ValueError: for an unknown option or a bad value.
    """
    known = {f.name for f in fields(GenerateConfig)} - {"task", "policy", "sizes", "seed"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"generate {task}: unknown options {unknown}; known: {sorted(known)}")
    config = GenerateConfig(task=task, policy=dataset, sizes=sizes, seed=seed, **options)
    return generate_dataset(config, out, progress)


def generate_rrc(out: str | Path, **kwargs: Any) -> Path:
    """Robot Remote Control's generator in the registry: :func:`generate_world` for ``rrc``."""
    return generate_world("rrc", out, **kwargs)


def generate_shepherd(out: str | Path, **kwargs: Any) -> Path:
    """Shepherd's generator in the registry: :func:`generate_world` for ``shepherd``."""
    return generate_world("shepherd", out, **kwargs)


def package_version() -> str:
    """The installed gatelord version ("unknown" in a source tree)."""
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
    if meta["task"] not in world_names():
        raise DatasetError(
            f"{path}: field 'task' must be one of {world_names()}, got {meta['task']!r}"
        )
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
    if meta["task"] == "fetch":
        _validate_fetch(arrays, meta, s, t1, fail)


def _validate_fetch(arrays: dict[str, np.ndarray], meta: dict, s: int, t1: int, fail) -> None:
    """Per-sequence arrays of Fetch datasets (environments/fetch_data.py) for exact replay."""
    for name in ("seed", "window_start"):
        if name not in arrays:
            fail(name, "is missing")
        if arrays[name].shape != (s,) or arrays[name].dtype.kind not in "iu":
            fail(name, f"must be integer [S={s}], got {arrays[name].dtype} {arrays[name].shape}")
    if "goal" not in arrays:
        fail("goal", "is missing")
    if arrays["goal"].shape != (s, 3) or not np.isfinite(arrays["goal"]).all():
        fail("goal", f"must be finite [S={s}, 3], got {arrays['goal'].shape}")
    episode_steps = meta.get("episode_steps", t1 - 1)
    if (arrays["window_start"] < 0).any() or (
        arrays["window_start"] + t1 - 1 > episode_steps
    ).any():
        fail("window_start", f"must lie in [0, {episode_steps - t1 + 1}]")
    state_dim = meta.get("state_dim")
    if "state" in arrays:
        st = arrays["state"]
        if st.dtype != np.float32 or st.shape != (s, t1, state_dim) or not np.isfinite(st).all():
            fail("state", f"must be finite float32 [S={s}, T+1={t1}, {state_dim}], got "
                 f"{st.dtype} {st.shape}")  # fmt: skip
    if "episode_actions" in arrays:
        ea = arrays["episode_actions"]
        if ea.shape != (s, episode_steps, meta["act_dim"]) or ea.dtype != np.float32:
            fail("episode_actions", f"must be float32 [S={s}, {episode_steps}, "
                 f"{meta['act_dim']}], got {ea.dtype} {ea.shape}")  # fmt: skip


def load_dataset(
    folder: str | Path, splits=SPLITS
) -> tuple[dict, dict[str, dict[str, np.ndarray]]]:
    """Load ``meta.json`` and the given splits of a dataset folder.

    Returns:
        (meta, {split: arrays}).
    """
    meta = load_meta(folder)
    return meta, {split: load_split(folder, split, meta) for split in splits}
