"""The generation job: a world, a dataset kind, sizes and a seed -> a dataset folder.

:func:`generate` is what ``gatelord generate`` runs. It looks the world up in the registry
(:func:`core.worlds.get_world`) and calls the generator its entry names (``module:function``)
as ``generator(out, *, dataset, sizes, seed, progress=None, **options)``; ``options`` are the
world's own settings (RRC/Shepherd ``steps``, ``constant_speed``, ``action_beta``; Billiard
``steps``, ``threads``; Fetch: the keyword arguments of :func:`generate_fetch`). A generator
returns the dataset folder, or a dict with the folder as ``path`` and more entries for the
results (Fetch: what was simulated and reused). ``progress`` is called as
``progress(done, total, **info)`` with sequences done and wanted (Fetch adds ``episodes`` and
``quota``).

:func:`generate_fetch` is Fetch's generator: the distilled data policy (a checkpoint, built
first if asked), colored noise of a per-episode scale, sharded and resumable, optionally on Ray.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_FETCH_POLICY",
    "GenerateJob",
    "generate",
    "generate_fetch",
]

DEFAULT_FETCH_POLICY = Path("checkpoints/fetch-policy.pt")
"""The Fetch data policy checkpoint (relative to the working directory)."""

Progress = Callable[..., None]


@dataclass(frozen=True, kw_only=True)
class GenerateJob:
    """What to generate.

    Attributes:
        world: the world (``rrc``, ``shepherd``, ``fetch``, ``billiard``, or a registered one).
        out: the dataset folder to write (replaced; Fetch: resumed).
        dataset: the dataset kind (None: the world's first, e.g. RRC ``time``).
        sizes: sequences in (train, val, test) (None: the kind's paper sizes).
        seed: the dataset's seed.
        options: the world's own generator settings (module docstring).
    """

    world: str
    out: str | Path
    dataset: str | None = None
    sizes: tuple[int, int, int] | None = None
    seed: int = 0
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """``world/dataset`` (just the world where it has one dataset kind), e.g. ``rrc/time``."""
        from core.worlds import get_world

        world = get_world(self.world)
        if len(world.datasets) == 1:
            return world.name
        return f"{world.name}/{self.dataset or world.default_dataset}"


def generate(job: GenerateJob, progress: Progress | None = None) -> dict[str, Any]:
    """Writes the job's dataset folder with the world's generator.

    Args:
        job: what to generate.
        progress: called as ``progress(done, total, **info)`` (module docstring).

    Returns:
        ``{world, dataset, label, path, sizes, seed, statistics, summary, seconds, ...}``:
        ``label`` is ``world/dataset`` (just the world where it has one kind), ``sizes`` the
        (train, val, test) sizes written, ``statistics`` those of ``meta.json`` and ``summary``
        the generator's short form of them (the statistics themselves unless it gives one);
        Fetch adds ``state`` (shards simulated and reused, or "up to date") and ``minari``
        (the Minari export folder, or None).

    Raises:
        ValueError: an unknown world, dataset kind or option, or bad sizes.
    """
    from core.worlds import get_world
    from environments.datasets import SPLITS, load_meta

    world = get_world(job.world)
    kind = world.dataset(job.dataset)  # names the kinds for an unknown one
    dataset, label = job.dataset or world.default_dataset, job.label
    logger.info("generating %s sizes=%s into %s", label, job.sizes or kind.sizes, job.out)
    start = time.perf_counter()
    made = world.load_generator()(
        job.out, dataset=job.dataset, sizes=job.sizes, seed=job.seed, progress=progress,
        **job.options,
    )  # fmt: skip
    extra = dict(made) if isinstance(made, dict) else {"path": made}
    path = Path(extra.pop("path"))
    meta = load_meta(path)
    seconds = time.perf_counter() - start
    statistics = meta.get("statistics", {})  # optional for a world's own generator
    logger.info("wrote %s in %.1f s; statistics %s", path, seconds, statistics)
    return {
        "world": world.name,
        "dataset": dataset,
        "label": label,
        "path": path,
        "sizes": tuple(int(meta["sizes"][split]) for split in SPLITS),
        "seed": job.seed,
        "statistics": statistics,
        "summary": extra.pop("summary", statistics),
        "seconds": seconds,
        **extra,
    }


# --- Fetch --------------------------------------------------------------------------------
def fetch_policy_path(
    policy: str | Path | None, *, rebuild: bool = False, seed: int = 0
) -> Path:
    """The data policy checkpoint: ``policy``, else the default; built first if ``rebuild``.

    Raises:
        ValueError: the checkpoint does not exist (and is not to be built).
    """
    path = Path(policy) if policy is not None else DEFAULT_FETCH_POLICY
    if rebuild:
        from jobs.fetch_policy import FetchPolicyConfig, build_fetch_policy

        logger.info("building the data policy %s", path)
        build_fetch_policy(FetchPolicyConfig(out=path, seed=seed, progress=sys.stderr.isatty()))
    elif not path.is_file():
        if policy is not None:
            raise ValueError(f"--policy {path} does not exist")
        raise ValueError(
            f"no data policy at {path}: pass --policy PATH, or --rebuild-policy to build it "
            "(distilled from the APEX-style expert, `gatelord fetch-policy`; takes hours)"
        )
    return path


def generate_fetch(
    out: str | Path,
    *,
    dataset: str | None,
    sizes: tuple[int, int, int] | None,
    seed: int,
    progress: Progress | None = None,
    policy: str | Path | None = None,
    rebuild_policy: bool = False,
    expert_share: float | None = None,
    grasp_criterion: str | None = None,
    noise_scales: tuple[float, ...] | None = None,
    shard_episodes: int | None = None,
    max_episodes: int | None = None,
    backend: str | None = None,
    workers: int | None = None,
    address: str | None = None,
    keep_shards: bool = False,
    minari: bool = False,
) -> dict[str, Any]:
    """Fetch's generator: sharded, resumable generation with the data policy.

    Args:
        out: the dataset folder; a rerun resumes it (``out/shards`` holds the work).
        dataset: ``diverse`` (None), ``grasp`` or ``grasp-later``.
        sizes: sequences in (train, val, test) (None: the dataset's).
        seed: the dataset's seed.
        progress: ``progress(sequences, wanted, episodes=..., quota=...)`` after every shard.
        policy: the data policy checkpoint (None: :data:`DEFAULT_FETCH_POLICY`).
        rebuild_policy: build the policy there first (slow).
        expert_share: share of the episodes from the guided expert (None: the dataset's).
        grasp_criterion: ``contact`` (None) or ``geometric``.
        noise_scales: per-episode noise scales (None: the dataset's).
        shard_episodes: episodes per shard (None: 200).
        max_episodes: grasp datasets: episodes per split at most.
        backend: ``local`` or ``ray`` (None: ray with several workers or an address).
        workers: Ray CPUs of a local cluster (None: 1).
        address: join this Ray cluster.
        keep_shards: keep ``out/shards`` after completion.
        minari: also export every split as a Minari dataset under ``out/minari``.

    Returns:
        ``{path, summary, state, minari}`` for :func:`generate`'s results.

    Raises:
        ValueError: bad settings, a missing policy, or a quota the episode cap cannot fill.
    """
    from environments import fetch_data as fd
    from environments.datasets import load_meta
    from jobs.fetch_expert import policy_sources

    dataset = dataset or "diverse"
    workers = workers or 1
    backend = backend or ("ray" if workers > 1 or address else "local")
    if backend == "local" and (workers > 1 or address):
        raise ValueError("--workers > 1 and --address need --backend ray")
    share = fd.EXPERT_SHARE.get(dataset, 0.0) if expert_share is None else expert_share
    config = fd.FetchDataConfig(
        dataset=dataset,
        sources=policy_sources(
            fetch_policy_path(policy, rebuild=rebuild_policy, seed=seed), expert_share=share
        ),
        sizes=sizes, seed=seed, grasp_criterion=grasp_criterion or "contact",
        noise_scales=noise_scales, shard_episodes=shard_episodes or fd.SHARD_EPISODES,
        max_episodes=max_episodes,
    )  # fmt: skip
    logger.info("generating fetch/%s sizes=%s into %s (%s backend, %d worker(s))",
                dataset, config.sizes, out, backend, workers)  # fmt: skip

    def on_shard(p: dict[str, Any]) -> None:
        if progress is not None:
            progress(p["sequences"], p["wanted"], episodes=p["episodes"], quota=p["quota"])

    result = fd.generate_fetch_dataset(
        config, out, backend=backend, workers=workers, address=address, progress=on_shard,
        keep_shards=keep_shards, minari=minari,
    )  # fmt: skip
    meta = load_meta(result.path)
    summary = {
        split: {k: s[k] for k in ("sequences", "episodes_simulated", "yield")}
        | s["simulated_episodes"]
        for split, s in meta["statistics"].items()
    }
    state = f"{result.shards_generated} shards simulated, {result.shards_reused} reused"
    return {
        "path": result.path,
        "summary": summary,
        "state": "up to date" if result.up_to_date else state,
        "minari": result.path / "minari" if minari else None,
    }
