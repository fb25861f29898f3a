"""Fetch Pick&Place datasets (supplement B.5, D.7, D.8).

Every sequence comes from a 50-step episode of ``FetchPickAndPlacePO-v0`` driven by a *data
policy* (:mod:`environments.fetch_sources`: a callable ``policy(state [B, 25] float64, goal
[B, 3]) -> actions [B, 4]``, an object with ``.act``, a checkpoint path, or a source spec such
as the guided expert, ``jobs.fetch_expert.ExpertSource``, passed in by the caller). Per
episode with seed s: ``env.reset(seed=s)``, then 50 steps of ``clip(policy(state_t, goal) +
sigma * n_t, -1, 1)`` cast to float32, where
``n [50, 4]`` is colored noise (power 1 / f**3 over time, unit variance, ``colorednoise``) and
sigma is drawn per episode from :data:`NOISE_SCALES` - no noise gives the policy's clean
reach-grasp-lift, large noise pushes, slides and flicks. Noise, sigma and the source come from
``np.random.default_rng([s, 1])``, the env's object and goal from ``s`` (the expert reseeds
from ``[s, 3]``), so an episode is fixed by its seed, and its float32 actions replay it exactly
through ``env.step``. Expert episodes cost ~40 s against ~0.07 s for a policy episode, hence
the small default shares of :data:`EXPERT_SHARE` (CLI ``--expert-share``).

Datasets (:data:`DATASETS`): ``diverse`` - the 50-step episodes unfiltered (D.8), 12.8k / 6.4k /
6.4k; ``grasp`` - 25-step windows cut from the episodes so that the first grasp lands at window
step 5 with the object unmoved before it (D.7), 3.2k / 640 / 640; ``grasp-later`` - the same with
the first grasp at a window step k in [6, 10] (uniform over the feasible k), 640 / 3.2k / 640,
its ``val`` split being the 3.2k generalisation set. Each (dataset, split) draws its episode seeds
from its own range (:func:`episode_seed`), so no episode lands in two splits or two datasets.

Per-step flags, aligned with the observations (``flag[:, t]`` is about o_t):

- ``finger_contact``: both finger geoms touch the object (MuJoCo contacts);
- ``grasped`` (contact criterion, the default): inside a run of ``finger_contact`` whose object
  rises at least :data:`LIFT_HEIGHT` = 1 cm above its resting height (z of o_0) within
  :data:`LIFT_STEPS` = 5 steps of the run's first step while the contacts hold; the grasp starts
  at the run's first step (the lift only confirms it). With ``grasp_criterion="geometric"`` it is
  the supplement's test instead;
- ``grasped_geometric``: the supplement's test on o_t: |rel x|, |rel y| < 0.0005 and
  |rel z| < 0.15 (rel = object - gripper, metres);
- ``object_moved``: the object has been more than :data:`MOVE_TOLERANCE` = 2 mm from its start
  position at some o_t' with t' <= t.

Generation is split by episodes into shards of :data:`SHARD_EPISODES` episodes, stored and
resumed by :mod:`environments.shards` in ``OUT/shards`` (atomic files, a manifest with settings
hash and sha256; a rerun reuses valid shards and regenerates missing, partial, corrupt or stale
ones); the split files and ``meta.json`` (written last) appear only when every quota is filled.
The grasp datasets generate shards until the quotas are filled and fail early when the measured
yield says ``max_episodes`` cannot fill them. Shards run in-process (``backend="local"``) or as
Ray tasks on a local or joined cluster. :func:`export_minari` (:mod:`environments.fetch_minari`)
exports a finished folder as Minari datasets.

Files (the layout of :mod:`environments.datasets`, read by its ``load_dataset``): per split
``obs`` float32 [S, T+1, 11], ``actions`` float32 [S, T, 4], ``state`` float32 [S, T+1, 25],
the :data:`EVENTS` bool [S, T+1], ``goal`` [S, 3], ``seed`` [S] (env seed of the episode),
``window_start`` [S] (0 for ``diverse``), ``first_grasp`` [S] (episode step, -1: none),
``source`` [S] (index into ``meta["sources"]``), ``noise_scale`` [S], and for the grasp sets
``episode_actions`` float32 [S, 50, 4], so :func:`replay` re-simulates any sequence with
``env.step``. ``meta.json`` adds thresholds, noise, seed ranges, versions, generation time and
per-split statistics (episode categories, first-grasp histogram, geometric vs contact pass
rate, source shares, yield), built by :mod:`environments.fetch_stats`. CLI: ``gatelord generate
--task fetch --dataset grasp --out DIR``.

Symbols: E = episodes, S = sequences, T = steps per sequence (50 or 25), B = batch.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.files import settings_hash, write_json, write_npz
from core.locks import FolderLock
from core.noise import powerlaw_series
from core.worlds import get_world
from environments import datasets as dsets
from environments.fetch import ACT_DIM, OBS_DIM, STATE_DIM
from environments.fetch_minari import export_minari
from environments.fetch_sources import (
    EXPERT_SHARE,
    FetchDataError,
    Policy,
    PolicySource,
    resolve_policy,
    source_fingerprints,
    source_from_path,
    worker_cached,
)
from environments.fetch_stats import EpisodeTally, build_meta, first_true, split_statistics
from environments.shards import (
    LocalExecutor,
    RayExecutor,
    ShardStore,
    SplitQuota,
    fill_quotas,
)

logger = logging.getLogger(__name__)

SPLITS = dsets.SPLITS
# The dataset kinds, sizes and steps of the registry (core.worlds). The order of DATASETS fixes
# the episode seed ranges (episode_seed): a new kind goes at the end.
DATASETS = tuple(get_world("fetch").datasets)
DEFAULT_SIZES = {name: kind.sizes for name, kind in get_world("fetch").datasets.items()}
EPISODE_STEPS = get_world("fetch").dataset("diverse").steps  # diverse: whole episodes
WINDOW_STEPS = get_world("fetch").dataset("grasp").steps  # actions per window of the grasp sets
GRASP_STEP = {"grasp": (5, 5), "grasp-later": (6, 10)}  # window step of the first grasp (incl.)
NOISE_BETA = 3.0
# Per-episode noise scales (std of the colored noise added to the policy's action), drawn
# uniformly. diverse: clean policy episodes (lifts) up to heavily perturbed ones (pushes, slides,
# flicks); grasp datasets: small scales, which keep most grasps clean but vary their timing.
NOISE_SCALES = {
    "diverse": (0.0, 0.1, 0.25, 0.5, 1.0),
    "grasp": (0.0, 0.05, 0.1, 0.2),
    "grasp-later": (0.0, 0.05, 0.1, 0.2),
}
LIFT_HEIGHT = 0.01  # m above the resting height (object z at o_0) that confirms a grasp
LIFT_STEPS = 5  # the lift must come within this many steps of the contact onset
MOVE_TOLERANCE = 0.002  # m from the start position before the object counts as moved
GEOMETRIC_XY = 0.0005  # m, supplement B.5: |rel x|, |rel y| below this ...
GEOMETRIC_Z = 0.15  # m ... and |rel z| below this
_THRESHOLDS = {  # in meta.json and (their values) the spec hash
    "lift_height_m": LIFT_HEIGHT,
    "lift_steps": LIFT_STEPS,
    "move_tolerance_m": MOVE_TOLERANCE,
    "geometric_xy_m": GEOMETRIC_XY,
    "geometric_z_m": GEOMETRIC_Z,
}
GRASP_CRITERIA = ("contact", "geometric")
EVENTS = get_world("fetch").events
SHARD_EPISODES = 200
SEED_BLOCK = 10_000_000  # episode seeds per (seed, dataset, split) range
MAX_EPISODES_FACTOR = 20  # default cap on episodes per split: this many per wanted sequence
FORMAT_VERSION = 1
SHARD_FORMAT = 1
_NOISE_STREAM, _WINDOW_STREAM = 1, 2  # second seed word of an episode's rngs (3: the expert's)
Progress = Callable[[dict], None]


@dataclass(frozen=True, kw_only=True)
class FetchDataConfig:
    """What to generate."""

    dataset: str
    """``"diverse"``, ``"grasp"`` or ``"grasp-later"``."""
    sources: tuple[PolicySource, ...]
    """The data policies (at least one)."""
    sizes: tuple[int, int, int] | None = None
    """Sequences in (train, val, test); None takes :data:`DEFAULT_SIZES`."""
    seed: int = 0
    """Dataset seed (>= 0); selects the episode seed ranges."""
    grasp_criterion: str = "contact"
    """``"contact"`` (finger contacts + lift) or ``"geometric"`` (supplement B.5)."""
    noise_scales: tuple[float, ...] | None = None
    """Per-episode noise scales; None takes :data:`NOISE_SCALES` of the dataset."""
    shard_episodes: int = SHARD_EPISODES
    """Episodes per shard."""
    max_episodes: int | None = None
    """Cap on episodes per split (None: ``MAX_EPISODES_FACTOR`` x the split's size)."""
    fast_step: bool = True
    """Step with :class:`FastFetchStep` (tested equal to ``env.step``) instead of ``env.step``."""

    def __post_init__(self):
        if self.dataset not in DATASETS:
            raise FetchDataError(f"dataset must be one of {DATASETS}, got {self.dataset!r}")
        if not self.sources:
            raise FetchDataError("sources: give at least one PolicySource")
        names = [s.name for s in self.sources]
        if len(set(names)) != len(names) or not all(s.weight > 0 for s in self.sources):
            raise FetchDataError(f"sources need unique names and weights > 0, got {self.sources}")
        sizes = DEFAULT_SIZES[self.dataset] if self.sizes is None else tuple(self.sizes)
        if len(sizes) != 3 or not all(isinstance(s, int) and s >= 1 for s in sizes):
            raise FetchDataError(f"sizes must be three integers >= 1, got {self.sizes!r}")
        object.__setattr__(self, "sizes", sizes)
        if not isinstance(self.seed, int) or self.seed < 0:
            raise FetchDataError(f"seed must be an integer >= 0, got {self.seed!r}")
        if self.grasp_criterion not in GRASP_CRITERIA:
            raise FetchDataError(
                f"grasp_criterion must be one of {GRASP_CRITERIA}, got {self.grasp_criterion!r}"
            )
        scales = NOISE_SCALES[self.dataset] if self.noise_scales is None else self.noise_scales
        scales = tuple(float(s) for s in scales)
        if not scales or not all(math.isfinite(s) and s >= 0 for s in scales):
            raise FetchDataError(f"noise_scales must be finite numbers >= 0, got {scales}")
        object.__setattr__(self, "noise_scales", scales)
        if self.shard_episodes < 1:
            raise FetchDataError(f"shard_episodes must be >= 1, got {self.shard_episodes}")
        for split, size in zip(SPLITS, sizes, strict=True):
            cap = self.episode_cap(split)
            if cap > SEED_BLOCK:
                raise FetchDataError(f"max_episodes must be <= {SEED_BLOCK}, got {cap}")
            if size > cap:
                raise FetchDataError(
                    f"{self.dataset}/{split}: {size} sequences need at least {size} episodes "
                    f"(one sequence per episode), but max_episodes is {cap}"
                )

    @property
    def windowed(self) -> bool:
        """Whether sequences are 25-step grasp windows (not whole episodes)."""
        return self.dataset != "diverse"

    def episode_cap(self, split: str) -> int:
        """Most episodes that ``split`` may simulate."""
        size = self.sizes[SPLITS.index(split)]
        if not self.windowed:
            return size
        return MAX_EPISODES_FACTOR * size if self.max_episodes is None else self.max_episodes


def episode_seed(seed: int, dataset: str, split: str, i: int) -> int:
    """The env seed of episode ``i`` of (``dataset``, ``split``) of dataset seed ``seed``.

    ``SEED_BLOCK * (9 seed + 3 d + s) + i`` with d, s the indices of the dataset in
    :data:`DATASETS` and of the split in ``SPLITS``: disjoint ranges of 10^7 seeds.
    """
    slot = 3 * DATASETS.index(dataset) + SPLITS.index(split)
    return SEED_BLOCK * (9 * seed + slot) + i


# --- flags ---------------------------------------------------------------------------------
def object_moved(obs: np.ndarray, tolerance: float = MOVE_TOLERANCE) -> np.ndarray:
    """``[E, T+1]`` bool: the object has been more than ``tolerance`` m from its start by o_t."""
    obj = obs[..., 3:6]
    far = np.linalg.norm(obj - obj[:, :1], axis=-1) > tolerance
    return np.logical_or.accumulate(far, axis=1)


def geometric_grasps(obs: np.ndarray) -> np.ndarray:
    """``[E, T+1]`` bool: the supplement's grasp test on o_t (see the module docstring)."""
    rel = obs[..., 6:9]
    return (
        (np.abs(rel[..., 0]) < GEOMETRIC_XY)
        & (np.abs(rel[..., 1]) < GEOMETRIC_XY)
        & (np.abs(rel[..., 2]) < GEOMETRIC_Z)
    )


def contact_grasps(
    obs: np.ndarray,
    contact: np.ndarray,
    lift_height: float = LIFT_HEIGHT,
    lift_steps: int = LIFT_STEPS,
) -> np.ndarray:
    """``[E, T+1]`` bool: both fingers touch the object in a run that lifts it.

    Args:
        obs: ``[E, T+1, 11]`` observations.
        contact: ``[E, T+1]`` both finger geoms touch the object.
        lift_height: metres above the object's z at o_0 that confirm the grasp.
        lift_steps: the lift must come at most this many steps after the run's first step.
    """
    z = obs[..., 5]
    lifted = z - z[:, :1] >= lift_height
    out = np.zeros_like(contact, dtype=bool)
    steps = contact.shape[1]
    for e, t in zip(*np.nonzero(contact & ~np.pad(contact, ((0, 0), (1, 0)))[:, :-1]), strict=True):
        end = t
        while end + 1 < steps and contact[e, end + 1]:
            end += 1
        if lifted[e, t : min(end, t + lift_steps) + 1].any():
            out[e, t : end + 1] = True
    return out


def episode_flags(
    obs: np.ndarray, contacts: np.ndarray, criterion: str = "contact"
) -> dict[str, np.ndarray]:
    """The per-step flags :data:`EVENTS` of episodes, each ``[E, T+1]`` bool.

    Args:
        obs: ``[E, T+1, 11]`` observations.
        contacts: ``[E, T+1, 2]`` right and left finger touch the object.
        criterion: which test ``grasped`` follows (:data:`GRASP_CRITERIA`).
    """
    both = contacts.all(axis=-1)
    geometric = geometric_grasps(obs)
    grasped = contact_grasps(obs, both) if criterion == "contact" else geometric
    return {
        "grasped": grasped,
        "object_moved": object_moved(obs),
        "finger_contact": both,
        "grasped_geometric": geometric,
    }


def window_starts(
    grasped: np.ndarray, moved: np.ndarray, seeds: np.ndarray, dataset: str
) -> np.ndarray:
    """``[E]`` start of each episode's window (-1: the episode yields none).

    A window of ``WINDOW_STEPS`` steps must hold the episode's first grasp at a window step k
    in ``GRASP_STEP[dataset]``, the object unmoved before the grasp; k is drawn uniformly from
    the feasible ones with ``np.random.default_rng([seed, 2])``.
    """
    lo, hi = GRASP_STEP[dataset]
    steps = grasped.shape[1] - 1
    first = first_true(grasped)
    out = np.full(len(first), -1, dtype=np.int64)
    for e, t in enumerate(first):
        if t < lo or moved[e, t - 1]:
            continue
        ks = [k for k in range(lo, hi + 1) if 0 <= t - k <= steps - WINDOW_STEPS]
        if ks:
            k = ks[np.random.default_rng([int(seeds[e]), _WINDOW_STREAM]).integers(len(ks))]
            out[e] = t - k
    return out


# --- episodes ------------------------------------------------------------------------------
class FastFetchStep:
    """``env.step`` without the reward, goal and info bookkeeping; the same numbers.

    Steps as the env does (:func:`environments.fetch.step`: ``_set_action``, 20 substeps) and
    computes the 25-dim state as its ``_get_obs``
    (:func:`environments.fetch.full_state`); ``tests/environments/test_fetch_data.py`` checks it
    bit for bit against ``env.step`` for float32 actions.
    """

    def __init__(self, env):
        self.env = env.unwrapped
        self.model, self.data, self.ids = self.env.mj_model, self.env.mj_data, self.env.ids

    def step(self, action: np.ndarray, state_out: np.ndarray) -> tuple[bool, bool]:
        """Apply ``action [4]`` (float32); write the state into ``state_out [25]``.

        Returns:
            (right, left) finger contacts with the object.
        """
        return step_and_record(self.model, self.data, self.ids, action, state_out)


def step_and_record(
    model, data, ids, action: np.ndarray, state_out: np.ndarray
) -> tuple[bool, bool]:
    """One ``env.step`` of the MuJoCo ``data`` (:func:`environments.fetch.step`).

    Writes the 25-dim state after it into ``state_out``; returns the (right, left) finger
    contacts with the object.
    """
    from environments import fetch

    fetch.step(model, data, ids, action)
    fetch.full_state(model, data, ids, state_out)
    return fetch.finger_contacts(data, ids)


def colored_noise(rng: np.random.Generator, steps: int = EPISODE_STEPS) -> np.ndarray:
    """``[T, 4]`` unit-variance colored noise, power 1 / f**NOISE_BETA along time."""
    return np.ascontiguousarray(powerlaw_series(NOISE_BETA, (ACT_DIM, steps), rng).T)


@dataclass(frozen=True)
class ShardSpec:
    """One shard of episodes: seeds ``first_seed .. first_seed + count - 1``."""

    split: str
    index: int
    first_seed: int
    count: int
    sources: tuple[PolicySource, ...]
    noise_scales: tuple[float, ...]
    fast_step: bool = True

    @property
    def name(self) -> str:
        """File stem of the shard."""
        return f"{self.split}-{self.index:05d}"


def _worker_env():
    """This process's env and its fast step (made once per process)."""

    def make():
        from environments.fetch import FetchPickAndPlacePOEnv

        env = FetchPickAndPlacePOEnv()
        return env, FastFetchStep(env)

    return worker_cached("env", make)


def run_episode(env, fast: FastFetchStep | None, policy: Policy, seed: int, noise: np.ndarray):
    """One episode: ``(state [T+1, 25], actions [T, 4] float32, goal [3], contacts [T+1, 2])``.

    Args:
        env: a ``FetchPickAndPlacePOEnv``.
        fast: its :class:`FastFetchStep`, or None to use ``env.step``.
        policy: the data policy. If it has ``begin_episode(env, seed)``, that is called right
            after ``env.reset(seed=seed)``, before the first action (per-episode state, e.g.
            ``jobs.fetch_expert.ExpertActor``).
        seed: env seed.
        noise: ``[T, 4]`` noise added to the policy's actions (already scaled).
    """
    steps = len(noise)
    state = np.empty((steps + 1, STATE_DIM))
    contacts = np.empty((steps + 1, 2), dtype=bool)
    actions = np.empty((steps, ACT_DIM), dtype=np.float32)
    _, info = env.reset(seed=seed)
    begin = getattr(policy, "begin_episode", None)
    if begin is not None:
        begin(env, seed)
    state[0], goal, contacts[0] = info["state"], info["goal"], info["contacts"]
    for t in range(steps):
        out = np.asarray(policy(state[t][None], goal[None]), dtype=np.float64)
        if out.shape != (1, ACT_DIM) or not np.isfinite(out).all():
            raise FetchDataError(
                f"the data policy must return finite actions [B=1, {ACT_DIM}], got "
                f"{out.shape} {out.ravel()[:8].tolist()}"
            )
        actions[t] = np.clip(out[0] + noise[t], -1.0, 1.0)
        if fast is not None:
            contacts[t + 1] = fast.step(actions[t], state[t + 1])
        else:
            _, _, _, _, info = env.step(actions[t])
            state[t + 1], contacts[t + 1] = info["state"], info["contacts"]
    return state, actions, goal, contacts


def generate_shard(spec: ShardSpec) -> dict[str, np.ndarray]:
    """Simulate the episodes of one shard (in this process, with its cached env).

    Returns:
        ``state [E, 51, 25]`` float64, ``actions [E, 50, 4]`` float32, ``goal [E, 3]``,
        ``contacts [E, 51, 2]`` bool, ``seed [E]``, ``source [E]`` (index into
        ``spec.sources``), ``noise_scale [E]`` and ``seconds`` (compute time).
    """
    start = time.perf_counter()
    env, fast = _worker_env()
    policies = [resolve_policy(s.policy, env) for s in spec.sources]
    weights = np.array([s.weight for s in spec.sources], dtype=np.float64)
    weights /= weights.sum()
    out = {
        "state": np.empty((spec.count, EPISODE_STEPS + 1, STATE_DIM)),
        "actions": np.empty((spec.count, EPISODE_STEPS, ACT_DIM), dtype=np.float32),
        "goal": np.empty((spec.count, 3)),
        "contacts": np.empty((spec.count, EPISODE_STEPS + 1, 2), dtype=bool),
        "seed": np.arange(spec.first_seed, spec.first_seed + spec.count, dtype=np.int64),
        "source": np.empty(spec.count, dtype=np.int16),
        "noise_scale": np.empty(spec.count, dtype=np.float32),
    }
    for i, seed in enumerate(out["seed"].tolist()):
        rng = np.random.default_rng([seed, _NOISE_STREAM])
        k = int(rng.choice(len(policies), p=weights))
        sigma = float(spec.noise_scales[rng.integers(len(spec.noise_scales))])
        noise = sigma * colored_noise(rng)
        episode = run_episode(env, fast if spec.fast_step else None, policies[k], seed, noise)
        for name, value in zip(("state", "actions", "goal", "contacts"), episode, strict=True):
            out[name][i] = value
        out["source"][i], out["noise_scale"][i] = k, sigma
    out["seconds"] = np.array(time.perf_counter() - start)
    return out


# --- the driver ----------------------------------------------------------------------------
def _versions() -> dict[str, str]:
    from importlib.metadata import version

    out = {}
    for pkg in ("mujoco", "gymnasium_robotics", "gymnasium", "numpy", "colorednoise"):
        try:
            out[pkg] = version(pkg.replace("_", "-"))
        except Exception:  # noqa: BLE001 - a package without metadata
            out[pkg] = "unknown"
    return out


def _shard_settings(config: FetchDataConfig) -> tuple[str, dict]:
    """Hash of what determines a shard's content besides its seeds."""
    spec = {
        "shard_format": SHARD_FORMAT,
        "steps": EPISODE_STEPS,
        "noise_beta": NOISE_BETA,
        "noise_scales": list(config.noise_scales),
        "sources": source_fingerprints(config.sources),
        "versions": _versions(),
    }
    return settings_hash(spec, compact=False), spec


@dataclass(frozen=True)
class FetchDataResult:
    """What :func:`generate_fetch_dataset` did."""

    path: Path
    shards_generated: int
    shards_reused: int
    episodes: dict[str, int]
    seconds: float
    up_to_date: bool = False


def _spec(config: FetchDataConfig, split: str, index: int) -> ShardSpec:
    e = config.shard_episodes
    count = e if config.windowed else min(e, config.sizes[SPLITS.index(split)] - index * e)
    return ShardSpec(
        split=split,
        index=index,
        first_seed=episode_seed(config.seed, config.dataset, split, index * e),
        count=count,
        sources=config.sources,
        noise_scales=config.noise_scales,
        fast_step=config.fast_step,
    )


def _windows(config: FetchDataConfig, arrays: dict[str, np.ndarray]) -> np.ndarray:
    """``[E]`` window start per episode (diverse: 0 for every episode)."""
    if not config.windowed:
        return np.zeros(len(arrays["seed"]), dtype=np.int64)
    obs = arrays["state"][..., :OBS_DIM]
    flags = episode_flags(obs, arrays["contacts"], config.grasp_criterion)
    return window_starts(flags["grasped"], flags["object_moved"], arrays["seed"], config.dataset)


def _check_yield(config: FetchDataConfig, st: SplitQuota) -> None:
    """Fail early when the measured yield says the cap cannot fill the quota."""
    eps, wins = st.measured()
    need = st.quota - wins
    if need <= 0 or eps < min(2 * config.shard_episodes, st.cap):
        return
    rate_hi = (wins + 3) / eps  # optimistic (0 of n: the rule of three's 95% bound)
    expected = eps + need / rate_hi
    if expected > st.cap or (eps >= st.cap and need > 0):
        about = math.ceil(st.quota * eps / max(wins, 1))
        raise FetchDataError(
            f"{config.dataset}/{st.name}: {wins} windows from {eps} episodes "
            f"(yield {wins / eps:.3f}); {st.quota} need about {about}"
            f" episodes, more than max_episodes {st.cap}. Raise max_episodes, use smaller noise "
            f"scales or another policy (criterion {config.grasp_criterion!r})"
        )


def generate_fetch_dataset(
    config: FetchDataConfig,
    out: str | Path,
    *,
    backend: str = "local",
    workers: int = 1,
    address: str | None = None,
    progress: Progress | None = None,
    keep_shards: bool = False,
    minari: bool = False,
) -> FetchDataResult:
    """Generate (or resume) a Fetch dataset folder ``out``.

    Args:
        config: what to generate.
        out: the dataset folder; its ``shards`` subfolder holds the work in progress.
        backend: ``"local"`` (in-process) or ``"ray"``.
        workers: Ray CPUs of a local cluster.
        address: join this Ray cluster instead of starting one.
        progress: called after every shard with ``sequences``, ``wanted``, ``episodes``,
            ``quota`` ({split: [have, wanted]}) and ``shard``.
        keep_shards: keep ``out/shards`` after the dataset is complete.
        minari: also export every split with :func:`export_minari`.

    Returns:
        A :class:`FetchDataResult`.

    Raises:
        FetchDataError: bad output folder, a quota that ``max_episodes`` cannot fill, or a
            broken policy.
        FolderLocked: another process is writing ``out`` (the lock is the sibling
            ``.NAME.lock``, held for the whole run).
    """
    if backend not in ("local", "ray"):
        raise FetchDataError(f"backend must be 'local' or 'ray', got {backend!r}")
    if workers < 1:
        raise FetchDataError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    _check_folder(out)
    with FolderLock(out, "gatelord generate --task fetch", sibling=True):
        return _generate_locked(config, out, backend, workers, address, progress, keep_shards,
                                minari)  # fmt: skip


def _generate_locked(config, out, backend, workers, address, progress, keep_shards, minari):
    """:func:`generate_fetch_dataset` once ``out`` is checked and locked."""
    for tmp in out.glob(".*.tmp-*"):
        tmp.unlink()
    settings, settings_spec = _shard_settings(config)
    spec_hash = _dataset_hash(config, settings)
    start = time.perf_counter()
    if _up_to_date(out, spec_hash):
        logger.info("%s is complete and up to date (spec %s)", out, spec_hash)
        if minari:
            export_minari(out)
        return FetchDataResult(out, 0, 0, {}, 0.0, up_to_date=True)
    (out / "meta.json").unlink(missing_ok=True)  # from here on the folder is not complete
    store = ShardStore(out / "shards", settings)
    states = {
        split: SplitQuota(split, size, config.episode_cap(split))
        for split, size in zip(SPLITS, config.sizes, strict=True)
    }
    if backend == "ray":
        executor = RayExecutor(generate_shard, workers, address)
    else:
        executor = LocalExecutor(generate_shard)
    try:
        _run_shards(config, store, states, executor, progress)
    finally:
        executor.close()
    gen_seconds = time.perf_counter() - start
    stats, episodes = {}, {}
    for split, st in states.items():
        arrays, stats[split] = _assemble(config, store, st)
        write_npz(out / f"{split}.npz", arrays)
        episodes[split] = stats[split]["episodes_simulated"]
    meta = build_meta(
        config,
        stats,
        format_version=FORMAT_VERSION,
        steps=WINDOW_STEPS if config.windowed else EPISODE_STEPS,
        episode_steps=EPISODE_STEPS,
        events=EVENTS,
        seed_ranges={
            split: [episode_seed(config.seed, config.dataset, split, i) for i in (0, st.cap - 1)]
            for split, st in states.items()
        },
        grasp_step=GRASP_STEP[config.dataset] if config.windowed else None,
        thresholds=_THRESHOLDS,
        noise_beta=NOISE_BETA,
        spec_hash=spec_hash,
        settings=settings,
        settings_spec=settings_spec,
        seconds=gen_seconds,
    )
    write_json(out / "meta.json", meta)
    dsets.load_dataset(out)  # the files read back through the project's loader
    if not keep_shards:
        shutil.rmtree(out / "shards", ignore_errors=True)
    if minari:
        export_minari(out)
    seconds = time.perf_counter() - start
    logger.info("wrote %s in %.1f s (%d shards simulated, %d reused)", out, seconds,
                store.generated, store.reused)  # fmt: skip
    return FetchDataResult(out, store.generated, store.reused, episodes, seconds)


def _run_shards(config, store: ShardStore, states: dict[str, SplitQuota], executor, progress):
    def on_shard(spec: ShardSpec) -> None:
        if progress is not None:
            have = {s: [min(x.prefix()[2], x.quota), x.quota] for s, x in states.items()}
            progress({
                "sequences": sum(h for h, _ in have.values()),
                "wanted": sum(config.sizes),
                "episodes": sum(x.measured()[0] for x in states.values()),
                "quota": have,
                "shard": spec.name,
            })  # fmt: skip

    fill_quotas(
        states,
        store,
        executor,
        lambda split, index: _spec(config, split, index),
        lambda arrays: _windows(config, arrays),
        shard_episodes=config.shard_episodes,
        filtered=config.windowed,
        on_shard=on_shard,
        check=lambda st: _check_yield(config, st),
    )
    for st in states.values():
        if not st.filled():
            eps, wins = st.measured()
            raise FetchDataError(
                f"{config.dataset}/{st.name}: only {wins} of {st.quota} windows from {eps} "
                f"episodes (the max_episodes cap is {st.cap}); raise max_episodes"
            )


def _assemble(config: FetchDataConfig, store: ShardStore, st: SplitQuota):
    """The split's arrays (first ``quota`` sequences in shard order) and statistics."""
    shards, _, _ = st.prefix()
    parts, tally = [], EpisodeTally()
    need = st.quota
    for k in range(shards):
        arrays = store.load(_spec(config, st.name, k))
        obs = arrays["state"][..., :OBS_DIM]
        flags = episode_flags(obs, arrays["contacts"], config.grasp_criterion)
        contact = contact_grasps(obs, flags["finger_contact"])  # whatever the criterion
        tally.add(obs, flags, contact, arrays["contacts"], arrays["source"])
        starts = st.done[k]
        keep = np.nonzero(starts >= 0)[0][:need]
        need -= len(keep)
        parts.append(_sequences(config, arrays, flags, keep, starts[keep]))
        if need == 0:
            break
    data = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
    return data, split_statistics(config, st, data, tally)


def _sequences(config, arrays, flags, keep: np.ndarray, starts: np.ndarray) -> dict:
    length = WINDOW_STEPS if config.windowed else EPISODE_STEPS
    obs_idx = starts[:, None] + np.arange(length + 1)  # [S, T+1]
    act_idx = starts[:, None] + np.arange(length)  # [S, T]
    rows = keep[:, None]
    out = {
        "obs": arrays["state"][rows, obs_idx, :OBS_DIM].astype(np.float32),
        "actions": arrays["actions"][rows, act_idx],
        "state": arrays["state"][rows, obs_idx].astype(np.float32),
        **{name: flags[name][rows, obs_idx] for name in EVENTS},
        "goal": arrays["goal"][keep],
        "seed": arrays["seed"][keep],
        "window_start": starts.astype(np.int64),
        "first_grasp": first_true(flags["grasped"][keep]),
        "source": arrays["source"][keep],
        "noise_scale": arrays["noise_scale"][keep],
    }
    if config.windowed:
        out["episode_actions"] = arrays["actions"][keep]
    return out


def _dataset_hash(config: FetchDataConfig, settings: str) -> str:
    spec = {
        "format": FORMAT_VERSION,
        "dataset": config.dataset,
        "shards": settings,
        "sizes": config.sizes,
        "seed": config.seed,
        "criterion": config.grasp_criterion,
        "shard_episodes": config.shard_episodes,
        "thresholds": list(_THRESHOLDS.values()),
        "window": [WINDOW_STEPS, GRASP_STEP.get(config.dataset)],
    }
    return settings_hash(spec, compact=False)


def _check_folder(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise FetchDataError(f"output {out} exists and is not a folder")
    known = {"meta.json", "shards", "minari", *(f"{s}.npz" for s in SPLITS)}
    if out.is_dir() and any(p.name not in known and ".tmp-" not in p.name for p in out.iterdir()):
        raise FetchDataError(f"output folder {out} holds files that are not a Fetch dataset")
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK | os.X_OK):
        raise FetchDataError(f"output folder {out} is not writable")


def _up_to_date(out: Path, spec_hash: str) -> bool:
    try:
        meta = dsets.load_meta(out)
        if meta.get("spec_hash") != spec_hash:
            return False
        dsets.load_dataset(out)
        return True
    except (dsets.DatasetError, KeyError):
        return False


# --- replay and export ---------------------------------------------------------------------
def replay(arrays: dict[str, np.ndarray], i: int, env=None) -> np.ndarray:
    """Re-simulate sequence ``i`` of a loaded split with ``env.step``; its obs ``[T+1, 11]``.

    Resets to the stored episode seed, steps the episode's actions up to the window start and
    on through the window; float32 of the result equals ``arrays["obs"][i]``.
    """
    from environments.fetch import FetchPickAndPlacePOEnv

    env = FetchPickAndPlacePOEnv() if env is None else env
    actions = arrays.get("episode_actions", arrays["actions"])[i]
    start, steps = int(arrays["window_start"][i]), arrays["actions"].shape[1]
    obs, _ = env.reset(seed=int(arrays["seed"][i]))
    out = [obs]
    for t in range(start + steps):
        obs = env.step(actions[t])[0]
        out.append(obs)
    return np.stack(out[start:])


PLANNER_SOURCE = -1
"""``source`` of the sequences :func:`replay_plans` makes (no index into ``meta["sources"]``)."""


def replay_plans(
    env, start, actions: np.ndarray, *, seed: int = -1, criterion: str = "contact"
) -> dict[str, np.ndarray]:
    """Ground-truth sequences of C action sequences ``[C, T, 4]`` from one start state.

    The Fetch form of :func:`environments.datasets.replay` (``jobs.refine`` turns a planner's
    intentions into training data with it): each sequence starts from ``start``
    (``env.get_state()``, an ``MjData`` of ``env``'s model, left unchanged) and steps the
    actions, clipped to [-1, 1] and cast to float32 as the generator does, with
    :func:`environments.fetch.step`.

    Args:
        env: a ``FetchPickAndPlacePOEnv`` (its MuJoCo model and ids; its own data is not used).
        start: the start state.
        actions: ``[C, T, 4]``.
        seed: the env seed of the episode ``start`` comes from (stored as ``seed``).
        criterion: the ``grasped`` test (:data:`GRASP_CRITERIA`), the dataset's.

    Returns:
        The split arrays of the module docstring for whole episodes: ``obs``, ``actions``,
        ``state``, the :data:`EVENTS`, ``goal`` (``env.goal``), ``seed``, ``window_start`` (0),
        ``first_grasp``, ``source`` (:data:`PLANNER_SOURCE`) and ``noise_scale`` (0).
    """
    import mujoco

    from environments import fetch

    actions = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0).astype(np.float32)
    if actions.ndim != 3 or actions.shape[-1] != ACT_DIM:
        raise ValueError(f"replay_plans: actions must be [C, T, {ACT_DIM}], got {actions.shape}")
    if criterion not in GRASP_CRITERIA:
        raise ValueError(f"replay_plans: criterion must be one of {GRASP_CRITERIA}, "
                         f"got {criterion!r}")  # fmt: skip
    env = env.unwrapped
    model, ids = env.mj_model, env.ids
    c, steps = actions.shape[:2]
    state = np.empty((c, steps + 1, STATE_DIM))
    contacts = np.empty((c, steps + 1, 2), dtype=bool)
    data = mujoco.MjData(model)
    for i in range(c):
        mujoco.mj_copyData(data, model, start)
        fetch.full_state(model, data, ids, state[i, 0])
        contacts[i, 0] = fetch.finger_contacts(data, ids)
        for t in range(steps):
            contacts[i, t + 1] = step_and_record(model, data, ids, actions[i, t], state[i, t + 1])
    obs = state[..., :OBS_DIM]
    flags = episode_flags(obs, contacts, criterion)
    return {
        "obs": obs.astype(np.float32),
        "actions": actions,
        "state": state.astype(np.float32),
        **flags,
        "goal": np.repeat(np.asarray(env.goal, dtype=np.float64)[None], c, axis=0),
        "seed": np.full(c, seed, dtype=np.int64),
        "window_start": np.zeros(c, dtype=np.int64),
        "first_grasp": first_true(flags["grasped"]),
        "source": np.full(c, PLANNER_SOURCE, dtype=np.int16),
        "noise_scale": np.zeros(c, dtype=np.float32),
    }


__all__: Sequence[str] = (
    "DATASETS",
    "EXPERT_SHARE",
    "FetchDataConfig",
    "FetchDataError",
    "FetchDataResult",
    "PLANNER_SOURCE",
    "PolicySource",
    "contact_grasps",
    "episode_flags",
    "episode_seed",
    "export_minari",
    "generate_fetch_dataset",
    "generate_shard",
    "geometric_grasps",
    "object_moved",
    "replay",
    "replay_plans",
    "run_episode",
    "source_from_path",
    "window_starts",
)
