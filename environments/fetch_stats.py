"""What a Fetch dataset's ``meta.json`` says about it (:mod:`environments.fetch_data`).

Per split (:func:`split_statistics`, over the simulated episodes an :class:`EpisodeTally`
gathers shard by shard and over the split's sequences): episode categories
(:func:`episode_categories`: grasp and lift, push or slide, untouched, other), first-grasp
histograms (:func:`histogram` of :func:`first_true`), the geometric criterion's pass rate on
the contact criterion's grasps, source and noise-scale shares, yield and compute time; and
:func:`build_meta`, the whole ``meta.json``: the dataset's settings, thresholds, seed ranges,
versions and timings beside those statistics. It imports nothing from
:mod:`environments.fetch_data` (which imports it and re-exports :func:`first_true`): the
generator passes in the flags of the episodes and the dataset's constants.

Symbols: E = episodes, S = sequences, T = steps per episode or sequence.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from environments import datasets as dsets
from environments.fetch import ACT_DIM, OBS_DIM, STATE_DIM
from environments.shards import SplitQuota


def first_true(flags: np.ndarray) -> np.ndarray:
    """``[E]`` index of the first true step per row, -1 where there is none."""
    return np.where(flags.any(axis=1), flags.argmax(axis=1), -1)


def histogram(first: np.ndarray) -> dict[str, int]:
    """Counts of first-grasp steps (``"none"``: episodes without a grasp)."""
    values, counts = np.unique(first, return_counts=True)
    return {("none" if v < 0 else str(v)): int(c) for v, c in zip(values, counts, strict=True)}


def episode_categories(
    contact_grasp: np.ndarray, object_moved: np.ndarray, contacts: np.ndarray
) -> dict[str, float]:
    """Fractions of episodes: grasp and lift / push or slide / untouched / other.

    Args:
        contact_grasp: ``[E, T+1]`` the contact criterion's grasp (whatever ``grasped`` follows).
        object_moved: ``[E, T+1]`` the ``object_moved`` flag.
        contacts: ``[E, T+1, 2]`` right and left finger touch the object.
    """
    grasp = contact_grasp.any(axis=1)
    moved = object_moved[:, -1]
    touched = contacts.any(axis=(1, 2))
    cats = {
        "grasp_lift": grasp,
        "push_slide": moved & ~grasp,
        "untouched": ~moved & ~touched & ~grasp,
    }
    cats["other"] = ~(cats["grasp_lift"] | cats["push_slide"] | cats["untouched"])
    n = max(len(moved), 1)
    return {k: float(v.sum() / n) for k, v in cats.items()}


class EpisodeTally:
    """A split's simulated episodes, gathered shard by shard for :func:`split_statistics`."""

    def __init__(self) -> None:
        self.parts: list[dict[str, np.ndarray]] = []

    def add(
        self,
        obs: np.ndarray,
        flags: dict[str, np.ndarray],
        contact_grasp: np.ndarray,
        contacts: np.ndarray,
        source: np.ndarray,
    ) -> None:
        """Count the episodes of one shard.

        Args:
            obs: ``[E, T+1, 11]`` observations.
            flags: the shard's ``fetch_data.episode_flags``, each ``[E, T+1]`` bool.
            contact_grasp: ``[E, T+1]`` the contact criterion's grasp (``contact_grasps``).
            contacts: ``[E, T+1, 2]`` right and left finger touch the object.
            source: ``[E]`` index of each episode's source.
        """
        self.parts.append(
            {**flags, "obs": obs, "contact": contact_grasp, "contacts": contacts, "source": source}
        )

    def __getitem__(self, name: str) -> np.ndarray:
        """``name`` of every counted episode, concatenated over the shards."""
        return np.concatenate([p[name] for p in self.parts])


def split_statistics(config, quota: SplitQuota, data: dict, tally: EpisodeTally) -> dict:
    """The statistics of one split in ``meta.json``.

    Args:
        config: the ``fetch_data.FetchDataConfig``.
        quota: the split's progress (episodes and sequences measured, compute time).
        data: the split's arrays, as written.
        tally: every episode of the shards that the split's sequences come from.
    """
    contact = tally["contact"]
    with_grasp = contact.any(axis=1)
    geometric = tally["grasped_geometric"]
    geo_during = (contact & geometric).any(axis=1)
    held = tally["obs"][..., 6:8][contact]
    names = [s.name for s in config.sources]
    sources = tally["source"]
    episodes, sequences = quota.measured()
    return {
        "sequences": len(data["seed"]),
        "episodes_simulated": episodes,
        "episodes_considered": len(sources),
        "yield": float(sequences / max(episodes, 1)),
        "simulated_episodes": episode_categories(contact, tally["object_moved"], tally["contacts"]),
        "first_grasp_histogram": histogram(first_true(tally["grasped"])),
        "grasp_criterion": config.grasp_criterion,
        "geometric_vs_contact": {
            "contact_grasp_episodes": int(with_grasp.sum()),
            "geometric_pass_episodes": int(geo_during.sum()),
            "pass_rate": float(geo_during.sum() / max(with_grasp.sum(), 1)),
            "geometric_any_episodes": int(geometric.any(axis=1).sum()),
            "median_abs_rel_xy_m_while_grasped": (
                float(np.median(np.abs(held))) if held.size else None
            ),
        },
        "source_share_simulated": {
            name: float((sources == i).mean()) for i, name in enumerate(names)
        },
        "source_share": {name: float((data["source"] == i).mean()) for i, name in enumerate(names)},
        "noise_scale_share": {
            str(s): float(np.isclose(data["noise_scale"], s).mean()) for s in config.noise_scales
        },
        "sequences_with_grasp": float(data["grasped"].any(axis=1).mean()),
        "first_grasp_in_window_histogram": histogram(first_true(data["grasped"])),
        "compute_seconds": quota.seconds,
    }


def build_meta(
    config,
    stats: dict[str, dict],
    *,
    format_version: int,
    steps: int,
    episode_steps: int,
    events: Sequence[str],
    seed_ranges: dict[str, list[int]],
    grasp_step: Sequence[int] | None,
    thresholds: dict[str, float],
    noise_beta: float,
    spec_hash: str,
    settings: str,
    settings_spec: dict,
    seconds: float,
) -> dict:
    """The ``meta.json`` of a finished dataset.

    Args:
        config: the ``fetch_data.FetchDataConfig``.
        stats: :func:`split_statistics` per split.
        format_version: of the dataset files.
        steps: actions per sequence.
        episode_steps: actions per episode.
        events: names of the per-step flags.
        seed_ranges: per split, the first and last episode seed it may use.
        grasp_step: window steps (first, last) of the first grasp; None for whole episodes.
        thresholds: the flags' thresholds, by their names in ``meta.json``.
        noise_beta: the colored noise's power exponent.
        spec_hash: hash of the dataset's settings.
        settings: hash of the shards' settings.
        settings_spec: what ``settings`` hashes (its ``sources`` and ``versions`` are recorded).
        seconds: wall time of the run that completed the dataset.
    """
    simulated = sum(s["episodes_simulated"] for s in stats.values())
    compute = sum(s["compute_seconds"] for s in stats.values())
    return {
        "format_version": format_version,
        "task": "fetch",
        "dataset": config.dataset,
        "policy": "+".join(s.name for s in config.sources),
        "sources": settings_spec["sources"],
        "sizes": dict(zip(dsets.SPLITS, config.sizes, strict=True)),
        "steps": steps,
        "episode_steps": episode_steps,
        "obs_dim": OBS_DIM,
        "act_dim": ACT_DIM,
        "state_dim": STATE_DIM,
        "events": list(events),
        "seed": config.seed,
        "episode_seed_ranges": seed_ranges,
        "grasp_criterion": config.grasp_criterion,
        "grasp_step": None if grasp_step is None else list(grasp_step),
        "thresholds": dict(thresholds),
        "noise": {"beta": noise_beta, "scales": list(config.noise_scales)},
        "shard_episodes": config.shard_episodes,
        "shard_settings": settings,
        "spec_hash": spec_hash,
        "versions": settings_spec["versions"],
        "package_version": dsets.package_version(),
        "generation_seconds": seconds,
        "episodes_simulated": simulated,
        "compute_seconds": compute,  # summed over shards (also those of earlier runs)
        "episodes_per_second_per_core": simulated / compute if compute > 0 else None,
        "statistics": stats,
    }


__all__: Sequence[str] = (
    "EpisodeTally",
    "build_meta",
    "episode_categories",
    "first_true",
    "histogram",
    "split_statistics",
)
