"""Planning with learned or ground-truth models: iCEM, CEM, random baselines and the MPC loop.

The optimizers see only a cost function ``[N, H, act_dim] -> [N]`` and action bounds; the MPC
loop (:func:`run_episode`) composes a model's ``rollout`` with a task's ``cost`` into that
function. Nothing here imports ``world_models``, ``environments`` or ``tasks``.
"""

from planner.base import CostFn, Optimizer, PlanResult
from planner.baselines import (
    CEM,
    CEMConfig,
    RandomActions,
    RandomActionsConfig,
    RandomShooting,
    RandomShootingConfig,
)
from planner.icem import ICEM, ICEMConfig
from planner.mpc import (
    ENSEMBLE_COSTS,
    DynamicsModel,
    EpisodeRecord,
    PlanningTask,
    PredictedRollout,
    Prediction,
    StepRecord,
    member_cost,
    run_episode,
    run_episodes,
    summarize,
    wilson_interval,
)
from planner.noise import colored_noise
from planner.optimizers import OPTIMIZERS, make_optimizer

__all__ = [
    "CEM",
    "CEMConfig",
    "CostFn",
    "DynamicsModel",
    "ENSEMBLE_COSTS",
    "EpisodeRecord",
    "ICEM",
    "ICEMConfig",
    "OPTIMIZERS",
    "Optimizer",
    "PlanResult",
    "PlanningTask",
    "PredictedRollout",
    "Prediction",
    "RandomActions",
    "RandomActionsConfig",
    "RandomShooting",
    "RandomShootingConfig",
    "StepRecord",
    "colored_noise",
    "make_optimizer",
    "member_cost",
    "run_episode",
    "run_episodes",
    "summarize",
    "wilson_interval",
]
