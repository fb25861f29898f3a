"""The registry of worlds: one entry per world, read by every layer.

A *world* is a partially observable environment together with what the toolkit does with it:
its Gymnasium id, observation and action sizes, the dataset kinds its generator makes, the
event its gates are scored against, the world-model sizes and training presets of the paper,
and the planning task (in :mod:`tasks`) if it has one. Each of these is written here once; the
environments, datasets, trainer, evaluation, planning tasks, sweep grid and command line read
them from :func:`get_world` / :func:`world_names` instead of keeping tables of their own.

The entries are plain data (numbers, strings, dotted paths), so that importing the registry
imports nothing heavy. ``docs/adding-a-world.md`` walks through adding one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "DatasetKind",
    "World",
    "get_world",
    "planning_world_names",
    "register_world",
    "unregister_world",
    "world_names",
]


@dataclass(frozen=True, kw_only=True)
class DatasetKind:
    """One kind of dataset a world's generator makes (``gatelord generate --dataset KIND``).

    Attributes:
        sizes: sequences in (train, val, test) at the paper's size.
        steps: actions per sequence T (observations T + 1).
        events: per-step event arrays stored beside ``obs`` and ``actions``.
        description: one line for ``--help`` and the docs.
    """

    sizes: tuple[int, int, int]
    steps: int
    events: tuple[str, ...]
    description: str = ""


@dataclass(frozen=True, kw_only=True)
class World:
    """Everything the toolkit knows about one world, by name.

    Attributes:
        name: short name on the command line and in files (``rrc``).
        title: human name (``Robot Remote Control``).
        env_id: the Gymnasium id registered for it.
        entry_point: ``module:Class`` of the Gymnasium env.
        max_episode_steps: the registered time limit.
        obs_dim: observation size.
        act_dim: action size (0: a world without actions).
        datasets: dataset kind -> :class:`DatasetKind`; the first is the default.
        generator: ``module:function`` that writes a dataset folder, called by
            :func:`jobs.generation.generate` as ``generator(out, *, dataset, sizes, seed,
            progress=None, **options) -> Path`` (``options``: the world's own settings).
        event: the hidden event the gates are scored against (an event array of the data).
        event_window: (lead, window) of the gate table: a gate opening up to ``lead`` inputs
            before or ``window`` inputs after an event onset counts as a hit.
        model: :class:`~world_models.config.ModelConfig` fields of the paper's sizes.
        model_by_dataset: dataset kind -> fields that differ on it.
        training: :class:`~world_models.train.TrainConfig` defaults (lr, gate_lambda, p_min,
            balance_key).
        training_by_model: model type -> fields that differ for it.
        training_by_dataset: dataset kind -> fields that differ on it.
        schedules: schedule name (``paper``, ``short``, ...) -> epochs and evaluation interval.
        schedules_by_dataset: schedule -> dataset kind -> fields that differ on it.
        teacher_lr: model type (``"*"`` for any) -> learning rate under teacher forcing; empty:
            the scheduled-sampling rate.
        planning: whether :mod:`tasks` has a planning task of this name.
    """

    name: str
    title: str
    env_id: str
    entry_point: str
    max_episode_steps: int
    obs_dim: int
    act_dim: int
    datasets: dict[str, DatasetKind]
    generator: str
    event: str
    event_window: tuple[int, int] = (0, 0)
    model: dict[str, Any]
    model_by_dataset: dict[str, dict[str, Any]] = field(default_factory=dict)
    training: dict[str, Any]
    training_by_model: dict[str, dict[str, Any]] = field(default_factory=dict)
    training_by_dataset: dict[str, dict[str, Any]] = field(default_factory=dict)
    schedules: dict[str, dict[str, Any]]
    schedules_by_dataset: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)
    teacher_lr: dict[str, float] = field(default_factory=dict)
    planning: bool = False

    def __post_init__(self):
        if not self.datasets:
            raise ValueError(f"world {self.name!r}: needs at least one dataset kind")
        for key in ("obs_dim", "act_dim"):
            if self.model.get(key, getattr(self, key)) != getattr(self, key):
                raise ValueError(f"world {self.name!r}: model {key} differs from the world's")

    @property
    def default_dataset(self) -> str:
        """The first dataset kind."""
        return next(iter(self.datasets))

    def dataset(self, kind: str | None) -> DatasetKind:
        """The dataset kind ``kind`` (None: the default).

        Raises:
            ValueError: naming the world's kinds, for an unknown ``kind``.
        """
        kind = self.default_dataset if kind is None else kind
        if kind not in self.datasets:
            raise ValueError(
                f"world {self.name!r}: unknown dataset kind {kind!r}; "
                f"expected one of {', '.join(self.datasets)}"
            )
        return self.datasets[kind]

    @property
    def events(self) -> tuple[str, ...]:
        """Every event array any of its dataset kinds stores, in order of first appearance."""
        seen: dict[str, None] = {}
        for kind in self.datasets.values():
            seen.update(dict.fromkeys(kind.events))
        return tuple(seen)


_WORLDS: dict[str, World] = {}


def register_world(world: World, *, replace: bool = False) -> World:
    """Adds ``world`` to the registry (``replace`` allows a new entry under a known name)."""
    if world.name in _WORLDS and not replace:
        raise ValueError(f"register_world: a world named {world.name!r} exists already")
    _WORLDS[world.name] = world
    return world


def unregister_world(name: str) -> None:
    """Removes a world (tests that register a toy world clean up with this)."""
    _WORLDS.pop(name, None)


def get_world(name: str) -> World:
    """The world called ``name``.

    Raises:
        ValueError: naming the known worlds, for an unknown ``name``.
    """
    try:
        return _WORLDS[name]
    except KeyError:
        raise ValueError(
            f"unknown world {name!r}; expected one of {', '.join(_WORLDS)}"
        ) from None


def world_names() -> tuple[str, ...]:
    """Every registered world, in registration order."""
    return tuple(_WORLDS)


def planning_world_names() -> tuple[str, ...]:
    """The worlds with a planning task."""
    return tuple(name for name, world in _WORLDS.items() if world.planning)


# --- the worlds of the paper ---------------------------------------------------------------
# Sizes: supplement B.2-B.5. Training: B.1 and Table 1. Schedules: "paper" as the supplement
# (RRC 5k epochs; Shepherd 10k); "short" fits a 2-core machine (docs/world-models.md).

register_world(World(
    name="rrc",
    title="Robot Remote Control",
    env_id="RobotRemoteControl-v0",
    entry_point="environments.robot_remote_control:RobotRemoteControlEnv",
    max_episode_steps=50,
    obs_dim=4,
    act_dim=2,
    datasets={
        "time": DatasetKind(sizes=(6400, 6400, 6400), steps=50, events=("controlled",),
                            description="D_time: random directions, magnitude growing with t"),
        "random": DatasetKind(sizes=(6400, 6400, 6400), steps=50, events=("controlled",),
                              description="D_random: i.i.d. uniform actions"),
    },
    generator="environments.datasets:generate_rrc",
    event="controlled",
    model=dict(latent_dim=8, init_layers=(16,), init_steps=1, pre_layers=(32, 16, 8)),
    training=dict(lr=0.005, gate_lambda=1e-3, p_min=0.02, balance_key="controlled"),
    training_by_model={"crnn": dict(lr=0.001)},  # D.6
    schedules={
        "paper": dict(epochs=5000, eval_every=50),
        "short": dict(epochs=300, eval_every=5),
        "gap": dict(epochs=3000, eval_every=50),
    },
    planning=True,
))

register_world(World(
    name="shepherd",
    title="Shepherd",
    env_id="Shepherd-v0",
    entry_point="environments.shepherd:ShepherdEnv",
    max_episode_steps=100,
    obs_dim=7,
    act_dim=3,
    datasets={
        "released": DatasetKind(
            sizes=(12800, 6400, 12800), steps=100,
            events=("gate_open", "cage_carried", "caught", "visible"),
            description="the authors' generator: four parts, cage carried at the start"),
        "random": DatasetKind(
            sizes=(12800, 6400, 12800), steps=100,
            events=("gate_open", "cage_carried", "caught", "visible"),
            description="i.i.d. random actions"),
    },
    generator="environments.datasets:generate_shepherd",
    event="gate_open",
    # f_init as the three hidden layers 64 -> 32 -> 16 (B.4), then the output layer to the latent
    model=dict(latent_dim=8, init_layers=(64, 32, 16), init_steps=2, pre_layers=(64, 32, 16)),
    training=dict(lr=0.001, gate_lambda=1e-4, p_min=0.05, balance_key=None),
    schedules={
        "paper": dict(epochs=10000, eval_every=50),
        "short": dict(epochs=80, eval_every=4),
        # reaches p_min = 0.05 at epoch 400 whatever the length (docs/results-shepherd.md)
        "plan": dict(epochs=2500, eval_every=10, ss_decay=0.05 ** (1.0 / 400)),
    },
    planning=True,
))

register_world(World(
    name="fetch",
    title="Fetch Pick&Place",
    env_id="FetchPickAndPlacePO-v0",
    entry_point="environments.fetch:FetchPickAndPlacePOEnv",
    max_episode_steps=50,
    obs_dim=11,
    act_dim=4,
    datasets={
        "diverse": DatasetKind(
            sizes=(12800, 6400, 6400), steps=50,
            events=("grasped", "object_moved", "finger_contact", "grasped_geometric"),
            description="D.8: 50-step episodes of the data policy, lightly to heavily perturbed"),
        "grasp": DatasetKind(
            sizes=(3200, 640, 640), steps=25,
            events=("grasped", "object_moved", "finger_contact", "grasped_geometric"),
            description="D.7: 25-step windows, first grasp at t = 5"),
        "grasp-later": DatasetKind(
            sizes=(640, 3200, 640), steps=25,
            events=("grasped", "object_moved", "finger_contact", "grasped_geometric"),
            description="D.7 generalisation set: first grasp at t in [6, 10]"),
    },
    generator="jobs.generation:generate_fetch",
    event="grasped",
    event_window=(2, 2),  # the fingers close over several steps
    model=dict(latent_dim=16, init_layers=(32,), init_steps=1, pre_layers=(64, 32, 16)),
    model_by_dataset={"diverse": dict(num_layers=3)},  # B.5: 3-layer cells on D.8
    training=dict(lr=0.005, gate_lambda=1e-4, p_min=0.05, balance_key=None),
    training_by_dataset={"diverse": dict(lr=0.001)},  # Table 1, full data
    schedules={
        "paper": dict(epochs=5000, eval_every=50),
        "short": dict(epochs=1000, eval_every=20),
    },
    schedules_by_dataset={"short": {"diverse": dict(epochs=300, eval_every=10)}},
    planning=True,
))

register_world(World(
    name="billiard",
    title="Billiard Ball",
    env_id="BilliardBall-v0",
    entry_point="environments.billiard:BilliardBallEnv",
    max_episode_steps=50,
    obs_dim=2,
    act_dim=0,
    datasets={
        "billiard": DatasetKind(sizes=(12800, 3200, 3200), steps=50,
                                events=("collision", "pocketed"),
                                description="B.2: one shot per sequence, no actions"),
    },
    generator="environments.billiard_data:generate_billiard",
    event="collision",
    event_window=(0, 1),  # a model may change its latent at the bounce or one input later
    model=dict(latent_dim=8, init_layers=(64, 32, 16), init_steps=2, pre_layers=(64, 32, 16),
               num_layers=3),
    training=dict(lr=0.0005, gate_lambda=1e-3, p_min=0.0, balance_key=None),
    schedules={
        "paper": dict(epochs=5000, eval_every=50),
        "short": dict(epochs=300, eval_every=10),
    },
    teacher_lr={"*": 0.001, "elman": 0.00005},  # Table 1, teacher forcing
))
