"""The env-seed ranges of planning episodes: which ones reported numbers use, which selection uses.

Every job that plans episodes (``gatelord plan``, ``diagnose``, ``refine``'s collection, a
sweep cell's plan stage, checkpoint selection for planning) plans episode ``i`` of the plan
seed ``S`` with the env seed ``S * EPISODES_PER_SEED + i`` (:func:`env_seeds`). While a plan
seed plans at most :data:`EPISODES_PER_SEED` episodes, plan seeds never share an episode, so
a range of plan seeds is a range of episodes. :data:`SEED_RANGES` names every range in use:

======================  ===============  ====================  ==================================
range                   plan seeds       env seeds             used for
======================  ===============  ====================  ==================================
``sweep``               0 - 99           0 - 99,999            sweep cells' plan stage (plan seed
                                                               = the cell's training seed) and
                                                               diagnoses of those episodes
``fresh``               100 - 999        100,000 - 999,999     fresh evaluations (``--seed 100``,
                                                               ``101``, ``400``; new reports
                                                               ``500 - 599``)
``refine``              1,000 - 9,999    1,000,000 -           ``gatelord refine``'s collection
                                         9,999,999             episodes (training data)
``selection``           10,000 - 19,999  10,000,000 -          checkpoint selection for planning
                                         19,999,999            (``gatelord train
                                                               --select-plan-every``)
======================  ===============  ====================  ==================================

Only ``sweep`` and ``fresh`` hold reported numbers; ``refine``'s episodes become training data
and ``selection``'s choose checkpoints, so neither may overlap them: :func:`check_selection`
refuses a selection whose episodes leave the selection range. The module is plain data and
imports nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "EPISODES_PER_SEED",
    "SEED_RANGES",
    "SELECTION_SEED",
    "SeedRange",
    "check_selection",
    "env_seeds",
    "range_of",
    "seed_range",
]

EPISODES_PER_SEED = 1000
"""Episodes one plan seed can plan without reaching the next plan seed's env seeds."""


@dataclass(frozen=True)
class SeedRange:
    """A named range of plan seeds, ``first`` to ``last`` inclusive.

    Attributes:
        name: short name (``sweep``, ``fresh``, ``refine``, ``selection``).
        first: its first plan seed.
        last: its last plan seed.
        reported: whether numbers in the docs and results come from its episodes.
        use: what plans with it.
    """

    name: str
    first: int
    last: int
    reported: bool
    use: str

    @property
    def env_seeds(self) -> range:
        """Every env seed of the range's episodes (up to :data:`EPISODES_PER_SEED` per seed)."""
        return range(self.first * EPISODES_PER_SEED, (self.last + 1) * EPISODES_PER_SEED)

    def __contains__(self, plan_seed: object) -> bool:
        return isinstance(plan_seed, int) and self.first <= plan_seed <= self.last


SEED_RANGES: tuple[SeedRange, ...] = (
    SeedRange(
        "sweep", 0, 99, True,
        "sweep cells' plan stage (plan seed = the cell's training seed) and diagnoses of them",
    ),
    SeedRange(
        "fresh", 100, 999, True,
        "fresh evaluations: gatelord plan --seed 100, 101, 400; new reports 500-599",
    ),
    SeedRange("refine", 1000, 9999, False, "gatelord refine's collection episodes (plan seeds "
              "1001, 1002, ...: --seed 1000 + round)"),
    SeedRange("selection", 10_000, 19_999, False, "checkpoint selection for planning (gatelord "
              "train --select-plan-every)"),
)  # fmt: skip
"""Every range of plan seeds in use, in order; their env seeds are pairwise disjoint."""

SELECTION_SEED = 10_000
"""The default plan seed of selection episodes: env seeds 10,000,000 + i."""


def seed_range(name: str) -> SeedRange:
    """The range called ``name``; an unknown name lists the ranges."""
    for entry in SEED_RANGES:
        if entry.name == name:
            return entry
    raise ValueError(f"unknown seed range {name!r}; choose one of "
                     f"{', '.join(r.name for r in SEED_RANGES)}")  # fmt: skip


def range_of(plan_seed: int) -> SeedRange | None:
    """The range that holds ``plan_seed``, None outside every range."""
    return next((entry for entry in SEED_RANGES if plan_seed in entry), None)


def env_seeds(plan_seed: int, episodes: int) -> list[int]:
    """The env seeds of ``episodes`` episodes of ``plan_seed``: ``plan_seed * 1000 + i``.

    Raises:
        ValueError: for fewer than 1 or more than :data:`EPISODES_PER_SEED` episodes (more
            would plan the next plan seed's episodes).
    """
    if not 1 <= episodes <= EPISODES_PER_SEED:
        raise ValueError(f"episodes must be 1 to {EPISODES_PER_SEED} per plan seed, got {episodes}")
    return [plan_seed * EPISODES_PER_SEED + i for i in range(episodes)]


def check_selection(plan_seed: int, episodes: int) -> list[int]:
    """The env seeds of a selection's episodes, checked to lie in the ``selection`` range only.

    Returns:
        The env seeds (:func:`env_seeds`).

    Raises:
        ValueError: if the plan seed is not in the selection range, the episode count is out of
            bounds, or any episode's env seed lies in another range (one that reported numbers
            or training data use).
    """
    selection = seed_range("selection")
    if isinstance(plan_seed, bool) or not isinstance(plan_seed, int) or plan_seed not in selection:
        raise ValueError(
            f"the selection's plan seed must be in {selection.first}-{selection.last} (env seeds "
            f"{selection.env_seeds.start}-{selection.env_seeds.stop - 1}, disjoint from every "
            f"seed used for reported numbers), got {plan_seed!r}"
        )
    seeds = env_seeds(plan_seed, episodes)
    for other in SEED_RANGES:
        span = other.env_seeds
        if other is not selection and span.start <= seeds[-1] and seeds[0] < span.stop:
            raise ValueError(
                f"the selection's env seeds {seeds[0]}-{seeds[-1]} overlap the {other.name!r} "
                f"range ({other.use})"
            )
    return seeds
