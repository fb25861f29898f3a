"""Checkpoint selection for planning: plan a fixed set of validation episodes every N epochs.

A run with a :class:`PlanSelection` (``gatelord train --select-plan-every N``, a sweep cell's
``select_plan_every``) plans the same ``episodes`` episodes with iCEM and the model being
trained every ``every`` epochs and after the last epoch, and keeps the checkpoint that
succeeds in the most of them (a tie goes to the lower validation MSE), instead of the one of
lowest validation MSE: :func:`planning_selector` builds the
:class:`world_models.train.Selector` that :func:`jobs.training.train` hands to the trainer.

The episodes' env seeds are ``seed * 1000 + i`` with ``seed`` in the ``selection`` range of
:mod:`core.seeds` (10,000 - 19,999: env seeds from 10,000,000 up), disjoint from the seeds of
every reported number. The planner is the task's (its budget, horizon and episode length) unless
``population``, ``iterations`` or ``horizon`` make it cheaper. The importing of this module is
light (the planning parts are imported by :func:`planning_selector`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from core.seeds import SELECTION_SEED, check_selection

__all__ = ["DEFAULT_EPISODES", "SETTING_KEYS", "PlanSelection", "planning_selector"]

DEFAULT_EPISODES = 10
"""Selection episodes per round unless given."""

SETTING_KEYS = {
    "select_plan_every": "every",
    "select_episodes": "episodes",
    "select_seed": "seed",
    "select_population": "population",
    "select_iterations": "iterations",
    "select_horizon": "horizon",
}
"""Sweep setting (and ``gatelord train`` option, ``-`` for ``_``) -> :class:`PlanSelection`
field."""


@dataclass(frozen=True, kw_only=True)
class PlanSelection:
    """How a training run selects its checkpoint by planning.

    Attributes:
        every: plan every this many epochs (a multiple of the run's evaluation interval) and
            after the last epoch.
        episodes: episodes per round (the same ones every round).
        seed: plan seed of the episodes, in the ``selection`` range of :mod:`core.seeds`.
        population: iCEM candidates per iteration (None: the task's, 256 or Fetch's 40).
        iterations: iCEM iterations (None: 3).
        horizon: planning horizon (None: the task's).
    """

    every: int
    episodes: int = DEFAULT_EPISODES
    seed: int = SELECTION_SEED
    population: int | None = None
    iterations: int | None = None
    horizon: int | None = None

    def __post_init__(self) -> None:
        for name in ("every", "episodes", "population", "iterations", "horizon"):
            value = getattr(self, name)
            least = 2 if name == "horizon" else 1
            if value is None and name not in ("every", "episodes"):
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"PlanSelection: {name} must be an int >= {least}, got {value!r}")
        check_selection(self.seed, self.episodes)

    def to_dict(self) -> dict[str, Any]:
        """The settings as a JSON-able dict (checkpoint summaries, sweep cell hashes)."""
        return {
            "every": self.every, "episodes": self.episodes, "seed": self.seed,
            "planner": "icem", "population": self.population, "iterations": self.iterations,
            "horizon": self.horizon,
        }  # fmt: skip

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any]) -> PlanSelection | None:
        """The selection of sweep settings (:data:`SETTING_KEYS`); None without them.

        Raises:
            ValueError: for another ``select_*`` setting without ``select_plan_every``, or a
                bad value.
        """
        given = {field: settings[key] for key, field in SETTING_KEYS.items() if key in settings}
        if "every" not in given:
            if given:
                keys = sorted(k for k in SETTING_KEYS if k in settings)
                raise ValueError(f"{', '.join(keys)} set without select_plan_every")
            return None
        return cls(**given)


def planning_selector(selection: PlanSelection, world: str, train_config, model_config):
    """The :class:`world_models.train.Selector` that plans the selection's episodes.

    Args:
        selection: what to plan and how often.
        world: the planning task of the trained model (``rrc``, ``shepherd``, ``fetch``).
        train_config: the run's :class:`~world_models.train.TrainConfig` (its ``epochs`` and
            ``eval_every``).
        model_config: the trained model's :class:`~world_models.config.ModelConfig`.

    Returns:
        The selector; its score is the number of successful episodes, and each round also
        records ``successes``, ``episodes``, ``success_rate`` and ``mean_steps``. Its
        settings are :meth:`PlanSelection.to_dict` with the ``env_seeds`` (first, last) and the
        ``planner_config`` (horizon and iCEM overrides).

    Raises:
        ValueError: for a world without a planning task, an interval that is not a multiple of
            ``eval_every``, a model of other sizes than the task's, or a bad planner budget.
    """
    from core.worlds import planning_world_names
    from jobs.planning import build_optimizer, planner_overrides
    from planner import run_episodes
    from tasks import get_task
    from world_models.train import Selector

    if world not in planning_world_names():
        raise ValueError(f"selection for planning: {world!r} has no planning task; choose one "
                         f"of {', '.join(planning_world_names())}")  # fmt: skip
    if selection.every % train_config.eval_every:
        raise ValueError(
            f"selection for planning: plan every {selection.every} epochs, a multiple of the "
            f"evaluation interval ({train_config.eval_every} epochs)"
        )
    task = get_task(world)
    sizes = (model_config.obs_dim, model_config.act_dim)
    if sizes != (task.obs_dim, task.act_dim):
        raise ValueError(f"selection for planning: the model's (obs_dim, act_dim) {sizes} are not "
                         f"task {world!r}'s {(task.obs_dim, task.act_dim)}")  # fmt: skip
    seeds = check_selection(selection.seed, selection.episodes)
    horizon = task.horizon if selection.horizon is None else selection.horizon
    overrides = planner_overrides(
        "icem", selection.population, selection.iterations, None, task.planner_defaults
    )
    env = task.make_env(planning=True)
    optimizer = build_optimizer(env, "icem", horizon, selection.seed, overrides)
    epochs = train_config.epochs

    def score(model, epochs_done: int) -> dict[str, Any] | None:
        if epochs_done % selection.every and epochs_done != epochs:
            return None
        records = run_episodes(env, model, task, optimizer, seeds=seeds)
        successes = sum(bool(r.success) for r in records)
        return {
            "score": successes, "successes": successes, "episodes": len(records),
            "success_rate": successes / len(records),
            "mean_steps": sum(r.steps for r in records) / len(records),
        }  # fmt: skip

    settings = {
        **selection.to_dict(), "env_seeds": [seeds[0], seeds[-1]],
        "planner_config": {"horizon": horizon, **overrides},
    }  # fmt: skip
    return Selector(score, settings)
