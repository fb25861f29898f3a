"""Billiard Ball datasets (supplement B.2).

50-step sequences of ``BilliardBall-v0`` shots, 12.8k train / 3.2k val / 3.2k test, written in
the layout of :mod:`environments.datasets` (``obs`` [S, 51, 2], ``actions`` [S, 50, 0]: there
are no actions) with per-step ``collision`` and ``pocketed`` flags, the ball's ``velocity``
[S, 51, 2] (m/s, hidden from the models), its ``initial_speed`` [S] and ``speed_bin`` [S].

Balance: the speed range :data:`environments.billiard.SPEED_RANGE` is cut into
:data:`SPEED_BINS` equal bins and every split holds equal counts per bin (speeds uniform within
a bin). In every bin at least :data:`POCKET_MIN_FRACTION` = 15% of the sequences end pocketed:
candidates are simulated in chunks and a non-pocketed one is accepted only while the bin still
has room for its pocket quota (above the quota the rate is the natural one, ~27% overall).
A bin whose quota needs more than :data:`MAX_CANDIDATES_PER_SEQUENCE` shots per sequence
fails with a :class:`~environments.datasets.DatasetError` (a scene whose pockets the ball
cannot drop into never fills it). Every step is independent of any action, so candidates run
through ``mujoco.rollout`` with one thread per CPU (``benchmarks/bench_billiard_data.py``
measures it against a Python loop and a Ray pool). Each split draws from its own child seed
of ``seed``; the folder appears only when complete (:func:`environments.datasets.staged_folder`).

CLI: ``gatelord generate --task billiard --out data/billiard``.

Symbols: S = sequences, T = steps, C = candidates per chunk.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from core.worlds import get_world
from environments import billiard as bb
from environments import datasets as dsets

SPLITS = dsets.SPLITS
DATASET = get_world("billiard").default_dataset  # the one dataset kind, "billiard"
DEFAULT_SIZES = get_world("billiard").dataset(DATASET).sizes
SPEED_BINS = 4
POCKET_MIN_FRACTION = 0.15
MAX_CANDIDATES_PER_SEQUENCE = 50  # a bin that needs more shots than this per sequence fails
EVENTS = get_world("billiard").dataset(DATASET).events

Progress = Callable[[int, int], None]


@dataclass(frozen=True, kw_only=True)
class BilliardDataConfig:
    """What to generate."""

    sizes: tuple[int, int, int] = DEFAULT_SIZES
    """Sequences in (train, val, test); each a multiple of ``speed_bins``."""
    seed: int = 0
    """Seed of the whole dataset; each split draws from its own child seed."""
    steps: int = bb.STEPS
    """Observation steps per sequence T."""
    speed_bins: int = SPEED_BINS
    """Equal-width bins of the initial speed, equally filled."""
    pocket_min: float = POCKET_MIN_FRACTION
    """Lowest fraction of pocketed sequences per bin."""
    chunk: int = 2048
    """Candidate shots simulated per rollout call."""
    threads: int | None = None
    """``mujoco.rollout`` threads (None: one per CPU)."""

    def __post_init__(self):
        sizes = tuple(self.sizes)
        if len(sizes) != 3 or not all(isinstance(s, int) and s >= self.speed_bins for s in sizes):
            raise ValueError(f"sizes must be three integers >= speed_bins={self.speed_bins} "
                             f"(train, val, test), got {self.sizes!r}")
        bad = [s for s in sizes if s % self.speed_bins]
        if bad:
            raise ValueError(f"sizes must be multiples of speed_bins={self.speed_bins} (equal "
                             f"counts per speed bin), got {bad}")
        object.__setattr__(self, "sizes", sizes)
        if not isinstance(self.steps, int) or self.steps < 2:
            raise ValueError(f"steps must be an integer >= 2, got {self.steps!r}")
        if not 0.0 <= self.pocket_min < 1.0:
            raise ValueError(f"pocket_min must be in [0, 1), got {self.pocket_min!r}")
        if self.chunk < 1 or self.speed_bins < 1:
            raise ValueError(f"chunk and speed_bins must be >= 1, got {self.chunk}, "
                             f"{self.speed_bins}")


def bin_edges(bins: int = SPEED_BINS) -> np.ndarray:
    """Edges [bins + 1] of the equal-width initial-speed bins (m/s)."""
    return np.linspace(*bb.SPEED_RANGE, bins + 1)


def generate_split(config: BilliardDataConfig, size: int, seed: int,
                   progress: Progress | None = None) -> dict[str, np.ndarray]:
    """Simulate candidates bin by bin until every bin is full and holds its pocket quota."""
    rng = np.random.default_rng(seed)
    edges = bin_edges(config.speed_bins)
    per_bin = size // config.speed_bins
    quota = math.ceil(config.pocket_min * per_bin)
    parts, done = [], 0
    for b in range(config.speed_bins):
        kept: list[dict[str, np.ndarray]] = []
        n_pocketed = n_other = drawn = 0
        while n_pocketed + n_other < per_bin:
            if drawn > MAX_CANDIDATES_PER_SEQUENCE * per_bin:
                raise dsets.DatasetError(
                    f"speed bin {b} ({edges[b]:.2f}-{edges[b + 1]:.2f} m/s): {n_pocketed} of "
                    f"{drawn} shots pocketed, the quota needs {quota} of {per_bin}; lower "
                    f"pocket_min (got {config.pocket_min}) or check the scene's pockets"
                )
            # about twice what is missing, so small splits do not simulate whole chunks
            c = min(config.chunk, max(64, 2 * (per_bin - n_pocketed - n_other)))
            drawn += c
            speeds = rng.uniform(edges[b], edges[b + 1], size=c)
            position, velocity = bb.sample_shots(rng, c, speeds)
            shots = bb.simulate(position, velocity, config.steps, config.threads)
            shots["initial_speed"] = speeds.astype(np.float32)
            pocketed = shots["pocketed"][:, -1]
            take = np.zeros(c, dtype=bool)
            for i in range(c):  # in draw order, so acceptance follows the draws
                if n_pocketed + n_other == per_bin:
                    break
                if pocketed[i]:
                    take[i], n_pocketed = True, n_pocketed + 1
                elif n_other < per_bin - quota:
                    take[i], n_other = True, n_other + 1
            kept.append({k: v[take] for k, v in shots.items()})
            if progress is not None:
                progress(done + n_pocketed + n_other, size)
        part = {k: np.concatenate([piece[k] for piece in kept]) for k in kept[0]}
        part["speed_bin"] = np.full(per_bin, b, dtype=np.int64)
        parts.append(part)
        done += per_bin
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    order = rng.permutation(size)  # bins interleaved, so a prefix of a split is balanced too
    arrays = {k: v[order] for k, v in arrays.items()}
    arrays["actions"] = np.zeros((size, config.steps, bb.ACT_DIM), dtype=np.float32)
    del arrays["position"]
    return arrays


def split_statistics(arrays: dict[str, np.ndarray], bins: int = SPEED_BINS) -> dict:
    """Balance and event statistics of one split (stored in ``meta.json``)."""
    pocketed = arrays["pocketed"][:, -1]
    flags = arrays["collision"]  # a contact can span two steps: count its onsets
    collisions = (flags[:, 1:] & ~flags[:, :-1]).sum(axis=1)
    return {
        "pocketed_fraction": float(pocketed.mean()),
        "speed_bin_counts": np.bincount(arrays["speed_bin"], minlength=bins).tolist(),
        "pocketed_fraction_per_bin": [float(pocketed[arrays["speed_bin"] == b].mean())
                                      for b in range(bins)],
        "collisions_histogram": np.bincount(collisions).tolist(),
        "collision_step_fraction": float(arrays["collision"][:, 1:].mean()),
    }


def generate_billiard_dataset(config: BilliardDataConfig, out: str | Path,
                              progress: Progress | None = None) -> Path:
    """Generate the three splits and write them as a dataset folder ``out`` (atomically).

    Returns:
        The dataset folder.
    """
    start = time.perf_counter()
    with dsets.staged_folder(out, "gatelord generate --task billiard") as tmp:
        stats = dsets.write_splits(
            tmp, config.sizes, config.seed,
            lambda size, seed, on: generate_split(config, size, seed, on),
            lambda arrays: split_statistics(arrays, config.speed_bins), progress,
        )  # fmt: skip
        meta = {
            "format_version": dsets.FORMAT_VERSION,
            "task": "billiard",
            "dataset": DATASET,
            "sizes": dict(zip(SPLITS, config.sizes, strict=True)),
            "steps": config.steps,
            "obs_dim": bb.OBS_DIM,
            "act_dim": bb.ACT_DIM,
            "events": list(EVENTS),
            "seed": config.seed,
            "config": asdict(config),
            "speed_bin_edges": bin_edges(config.speed_bins).tolist(),
            "physics": physics(),
            "mujoco_version": mujoco.__version__,
            "package_version": dsets.package_version(),
            "generation_seconds": round(time.perf_counter() - start, 2),
            "statistics": stats,
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
    return Path(out)


def generate_billiard(
    out: str | Path,
    *,
    dataset: str | None,
    sizes: tuple[int, int, int] | None,
    seed: int,
    progress: Progress | None = None,
    **options: Any,
) -> Path:
    """Billiard's generator in the registry: :func:`generate_billiard_dataset` as configured.

    Args:
        out: the dataset folder to write.
        dataset: None or ``"billiard"``, the one kind.
        sizes: sequences in (train, val, test); None: :data:`DEFAULT_SIZES`.
        seed: the dataset's seed.
        progress: called with (sequences done, total).
        **options: other :class:`BilliardDataConfig` fields (``steps``, ``speed_bins``,
            ``pocket_min``, ``chunk``, ``threads``).

    Raises:
        ValueError: for another dataset kind, an unknown option or a bad value.
    """
    get_world("billiard").dataset(dataset)  # names the kinds if ``dataset`` is not one
    known = {f.name for f in fields(BilliardDataConfig)} - {"sizes", "seed"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"generate billiard: unknown options {unknown}; known: {sorted(known)}")
    sizes = DEFAULT_SIZES if sizes is None else sizes
    config = BilliardDataConfig(sizes=sizes, seed=seed, **options)
    return generate_billiard_dataset(config, out, progress)


def physics() -> dict:
    """The scene's physical parameters (``meta.json``; documented in environments/billiard.py)."""
    return {
        "table_half": list(bb.TABLE_HALF), "ball_radius": bb.BALL_RADIUS,
        "ball_mass": bb.BALL_MASS, "damping": bb.DAMPING, "pocket": bb.POCKET,
        "pocket_depth": bb.POCKET_DEPTH, "cushion_solref": list(bb.CUSHION_SOLREF),
        "timestep": bb.TIMESTEP, "substeps": bb.SUBSTEPS, "speed_range": list(bb.SPEED_RANGE),
        "start_margin": bb.START_MARGIN,
    }  # fmt: skip
