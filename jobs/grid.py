"""The sweep grid: tasks x model types x seeds x named variants, and its cells.

A :class:`SweepSpec` comes from the command line, from a TOML file (:func:`load_sweep_file`;
the format is documented in :mod:`jobs.sweep`) or from both (:meth:`SweepSpec.merged`: the
command line wins). :func:`expand_grid` checks it - unknown setting keys are named with their
place in the file, unknown tasks or model types list the choices, every variant's model and
training configs are built once so that a bad value fails before any cell runs, datasets must
exist and belong to their task - and returns the :class:`Cell` list.

A cell's settings are resolved to the exact configs it trains with
(:class:`~world_models.config.ModelConfig` and :class:`~world_models.train.TrainConfig` as
dicts, the datasets' identities from their ``meta.json``, the evaluation and planning options).
Each stage (train, evaluate, plan) has a hash of what determines its output, chained on the
stages before it; :mod:`jobs.cell` uses them to skip finished cells and to redo exactly the
stages whose settings changed.

A grid that names environments (``envs``) instead of tasks is one of reinforcement-learning
cells, :class:`jobs.rl_sweep.RLCell`, which run through the same machinery.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

from core.files import settings_hash
from core.seeds import seed_range
from core.worlds import get_world, planning_world_names, world_names

__all__ = [
    "DEFAULT_VARIANT",
    "Cell",
    "SweepError",
    "SweepSpec",
    "expand_grid",
    "load_sweep_file",
    "parse_path_map",
    "parse_seeds",
    "parse_setting",
    "setting_keys",
    "settings_hash",
]

DEFAULT_VARIANT = "base"
"""Name of the one variant of a grid that defines none."""
_VARIANT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}$")

# Settings that are not ModelConfig / TrainConfig fields: (type, check, help).
_CELL_KEYS: dict[str, tuple[type | tuple[type, ...], str]] = {
    "data": ((str, dict), "dataset folder for training (train/val) and evaluation (test)"),
    "gen_data": ((str, dict), "generalisation dataset (val: gen MSE in training, test: scored)"),
    "train_size": (int, "train on the first N training sequences"),
    "val_size": (int, "validate on the first N sequences"),
    "eval_size": (int, "evaluate on the first N test sequences"),
    "plan_episodes": (int, "planning episodes per cell (0: no planning)"),
    "plan_seed": (int, "base seed of the planning episodes (default: the cell's seed)"),
    "planner": (str, "optimizer: icem (default), cem, random_shooting"),
    "population": (int, "planner population N"),
    "horizon": (int, "planning horizon"),
    "iterations": (int, "planner iterations"),
    "elites": (int, "planner elites"),
    "select_plan_every": (int, "keep the checkpoint that plans best, planning every N epochs"),
    "select_episodes": (int, "selection for planning: episodes per round (default 10)"),
    "select_seed": (int, "selection for planning: plan seed, 10000-19999 (default 10000)"),
    "select_population": (int, "selection for planning: iCEM population"),
    "select_iterations": (int, "selection for planning: iCEM iterations"),
    "select_horizon": (int, "selection for planning: planning horizon"),
}
_POSITIVE = {"train_size", "val_size", "eval_size", "population", "horizon", "iterations", "elites",
             "select_plan_every", "select_episodes", "select_population", "select_iterations",
             "select_horizon"}  # fmt: skip
# Command-line style names of `gatelord train` options -> (ModelConfig field, inverted).
_ALIASES = {
    "no_init": ("use_init", True),
    "no_output_gate": ("output_gate", True),
    "gate_noise": ("gate_noise_std", False),
}
_MODEL_FIXED = ("model_type", "obs_dim", "act_dim")
_TRAIN_FIXED = ("seed", "num_threads")
_GRID_KEYS = ("tasks", "envs", "models", "seeds", "out")
_RUN_KEYS = ("backend", "workers", "address", "retries", "reuse")
_TOP_KEYS = ("grid", "data", "gen_data", "settings", "variants", "run")
_VARIANT_GRID_KEYS = ("tasks", "models")


class SweepError(ValueError):
    """A sweep grid or a sweep folder is not usable; the message says where and why."""


@cache
def _config_fields() -> tuple[dict[str, str], dict[str, str]]:
    """(ModelConfig field -> type string, TrainConfig field -> type string), settable ones."""
    from world_models.config import ModelConfig
    from world_models.train import TrainConfig

    model = {f.name: str(f.type) for f in dataclasses.fields(ModelConfig)}
    train = {f.name: str(f.type) for f in dataclasses.fields(TrainConfig)}
    for name in _MODEL_FIXED:
        model.pop(name)
    for name in _TRAIN_FIXED:
        train.pop(name)
    return model, train


def setting_keys() -> dict[str, str]:
    """Every key a ``[settings]`` or ``[variants.NAME]`` table (or ``--set``) accepts -> help."""
    model, train = _config_fields()
    keys = {k: f"ModelConfig.{k} ({t})" for k, t in model.items()}
    keys |= {k: f"TrainConfig.{k} ({t})" for k, t in train.items()}
    keys["schedule"] = "training schedule: short (default), paper, gap (RRC), plan (Shepherd)"
    keys["regime"] = "training regime: scheduled (scheduled sampling, default) or teacher"
    keys |= {k: text for k, (_, text) in _CELL_KEYS.items()}
    keys |= {k: f"alias: {k} = true sets {c} = false" for k, (c, inv) in _ALIASES.items() if inv}
    keys["gate_noise"] = "alias of gate_noise_std"
    return dict(sorted(keys.items()))


def _unknown(kind: str, bad: Iterable[str], known: Iterable[str], where: str) -> SweepError:
    known = sorted(known)
    hints = []
    for key in bad:
        close = difflib.get_close_matches(key, known, n=1)
        hints.append(f"{key!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    return SweepError(f"{where}: unknown {kind} {', '.join(hints)}; known: {', '.join(known)}")


def _choices(kind: str, values: Iterable[str], choices: Iterable[str], where: str) -> tuple:
    values, choices = tuple(values), tuple(choices)
    bad = [v for v in values if v not in choices]
    if bad:
        raise SweepError(
            f"{where}: unknown {kind} {', '.join(map(repr, bad))}; choose from {', '.join(choices)}"
        )
    if not values:
        raise SweepError(f"{where}: no {kind} given; choose from {', '.join(choices)}")
    if len(set(values)) != len(values):
        raise SweepError(f"{where}: {kind} listed twice in {list(values)}")
    return values


def _coerce(key: str, value: Any, type_text: str, where: str) -> Any:
    """A TOML/CLI value as the config field's type (lists -> tuples, ints -> floats)."""
    if type_text == "bool":
        if not isinstance(value, bool):
            raise SweepError(f"{where}: {key} must be true or false, got {value!r}")
        return value
    if type_text.startswith("tuple") and isinstance(value, list):
        return tuple(value)
    if type_text == "float" and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def normalize_settings(raw: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Checks setting keys and values; returns them under their canonical names.

    ``-`` in keys reads as ``_`` (``gate-lambda`` = ``gate_lambda``); the aliases ``no_init``,
    ``no_output_gate`` and ``gate_noise`` become ``use_init``, ``output_gate`` and
    ``gate_noise_std``. Values of config fields are only coerced here (lists to tuples, ints to
    floats); the configs check them when :func:`expand_grid` builds them.

    Raises:
        SweepError: naming ``where`` and the key, for an unknown key or a wrongly typed value.
    """
    model, train = _config_fields()
    types = {**model, **train, "schedule": "str", "regime": "str"}
    out: dict[str, Any] = {}
    bad = []
    for key, value in raw.items():
        name = key.replace("-", "_")
        if name in _ALIASES:
            target, invert = _ALIASES[name]
            if invert and not isinstance(value, bool):
                raise SweepError(f"{where}: {key} must be true or false, got {value!r}")
            name, value = target, (not value if invert else value)
        if name in _CELL_KEYS:
            kind, _ = _CELL_KEYS[name]
            if not isinstance(value, kind) or isinstance(value, bool):
                raise SweepError(f"{where}: {key} has the wrong type ({value!r})")
            if name in _POSITIVE and value < 1 or name == "plan_episodes" and value < 0:
                raise SweepError(f"{where}: {key} must be >= {int(name in _POSITIVE)}, got {value}")
        elif name in types:
            value = _coerce(key, value, types[name], where)
        else:
            bad.append(key)
            continue
        if name in out:
            raise SweepError(f"{where}: {name} is set twice (through {key!r})")
        out[name] = value
    if bad:
        raise _unknown("setting", bad, setting_keys(), where)
    return out


def parse_seeds(value: Any, where: str = "--seeds") -> tuple[int, ...]:
    """Seeds from ``"0,1,5"``, ``"0-19"`` (inclusive), a mix (``"0-2,7"``), an int or a list."""
    if isinstance(value, int) and not isinstance(value, bool):
        return (value,)
    if isinstance(value, list) and all(
        isinstance(v, int) and not isinstance(v, bool) for v in value
    ):
        seeds = tuple(value)
    elif isinstance(value, str):
        seeds = []
        for part in value.replace(" ", "").split(","):
            match = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
            if not match:
                raise SweepError(f"{where}: expected seeds like 0,1,2 or 0-19, got {value!r}")
            lo, hi = int(match[1]), int(match[2] or match[1])
            if hi < lo:
                raise SweepError(f"{where}: empty seed range {part!r}")
            seeds.extend(range(lo, hi + 1))
        seeds = tuple(seeds)
    else:
        raise SweepError(f"{where}: expected a list of ints or a string like 0-19, got {value!r}")
    if not seeds:
        raise SweepError(f"{where}: no seeds")
    if len(set(seeds)) != len(seeds):
        raise SweepError(f"{where}: seeds listed twice in {list(seeds)}")
    return seeds


def parse_path_map(values: Iterable[str], where: str) -> dict[str, str]:
    """``--data`` values: ``DIR`` (every task) or ``TASK=DIR`` (one task), repeatable."""
    out: dict[str, str] = {}
    for text in values:
        task, sep, folder = text.partition("=")
        if sep and task in world_names():
            out[task] = folder
        elif sep and re.fullmatch(r"[a-z]+", task):
            raise SweepError(
                f"{where} {text!r}: unknown task {task!r}; choose from {world_names()}"
            )
        else:
            out["*"] = text
    return out


def parse_setting(text: str) -> tuple[str, Any]:
    """``--set KEY=VALUE``: the value is read as TOML (``0.01``, ``true``, ``[1, 2]``) or text."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise SweepError(f"--set expects KEY=VALUE, got {text!r}")
    try:
        return key.strip(), tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return key.strip(), value


def _path_map(value: Any, where: str) -> dict[str, str]:
    """A ``data``/``gen_data`` value: one folder for every task, or a table task -> folder."""
    if isinstance(value, str):
        return {"*": value}
    if isinstance(value, dict):
        bad = [t for t in value if t not in world_names()]
        if bad:
            raise SweepError(
                f"{where}: unknown task {bad[0]!r}; choose from {', '.join(world_names())}"
            )
        if not all(isinstance(v, str) for v in value.values()):
            raise SweepError(f"{where}: folders must be strings, got {value!r}")
        return dict(value)
    raise SweepError(f"{where}: expected a folder or a table TASK = folder, got {value!r}")


@dataclass(frozen=True)
class SweepSpec:
    """A grid before expansion; ``None`` fields are unset (filled by :meth:`merged`).

    ``data`` / ``gen_data`` map a task (or ``"*"``: every task) to a dataset folder.
    ``settings`` hold every cell's settings; ``overrides`` too, but they also beat the
    variants' (the command line's ``--epochs``, ``--schedule``, ``--plan-episodes``,
    ``--set``). ``variants`` map a name to its settings, which may include ``tasks`` and
    ``models`` lists restricting the variant to part of the grid. ``envs`` (instead of
    ``tasks``) makes it a grid of RL cells (:mod:`jobs.rl_sweep`).
    """

    tasks: tuple[str, ...] | None = None
    models: tuple[str, ...] | None = None
    seeds: tuple[int, ...] | None = None
    data: dict[str, str] = field(default_factory=dict)
    gen_data: dict[str, str] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    variants: dict[str, dict[str, Any]] = field(default_factory=dict)
    overrides: dict[str, Any] = field(default_factory=dict)
    out: str | None = None
    run: dict[str, Any] = field(default_factory=dict)
    source: str = "command line"
    envs: tuple[str, ...] | None = None

    def merged(self, cli: SweepSpec) -> SweepSpec:
        """This spec (a file) with the set fields of ``cli`` (the command line) on top."""
        return SweepSpec(
            tasks=cli.tasks or self.tasks,
            models=cli.models or self.models,
            seeds=cli.seeds or self.seeds,
            data={**self.data, **cli.data} if "*" not in cli.data else dict(cli.data),
            gen_data=(
                {**self.gen_data, **cli.gen_data} if "*" not in cli.gen_data else dict(cli.gen_data)
            ),
            settings={**self.settings, **cli.settings},
            variants=cli.variants or self.variants,
            overrides={**self.overrides, **cli.overrides},
            out=cli.out or self.out,
            run={**self.run, **{k: v for k, v in cli.run.items() if v is not None}},
            source=self.source if not cli.source else f"{self.source} + {cli.source}",
            envs=cli.envs or self.envs,
        )


def _table(doc: dict, key: str, where: str) -> dict:
    value = doc.get(key, {})
    if not isinstance(value, dict):
        raise SweepError(f"{where}: [{key}] must be a table, got {value!r}")
    return value


def load_sweep_file(path: str | Path) -> SweepSpec:
    """Reads a sweep TOML file (format: :mod:`jobs.sweep`); errors name the file and the key."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SweepError(f"--config {path}: no such file") from None
    except tomllib.TOMLDecodeError as err:
        raise SweepError(f"{path}: not valid TOML ({err})") from None
    bad = [k for k in doc if k not in _TOP_KEYS]
    if bad:
        raise _unknown("key", bad, _TOP_KEYS, f"{path}")
    grid = _table(doc, "grid", str(path))
    bad = [k for k in grid if k not in _GRID_KEYS]
    if bad:
        raise _unknown("key", bad, _GRID_KEYS, f"{path} [grid]")
    run = _table(doc, "run", str(path))
    bad = [k for k in run if k not in _RUN_KEYS]
    if bad:
        raise _unknown("key", bad, _RUN_KEYS, f"{path} [run]")
    reuse = run.get("reuse")
    if reuse is not None and not (
        isinstance(reuse, list) and all(isinstance(v, str) for v in reuse)
    ):
        raise SweepError(f"{path} [run] reuse: expected a list of sweep folders, got {reuse!r}")
    tasks, models, envs = grid.get("tasks"), grid.get("models"), grid.get("envs")
    for name, value in (("tasks", tasks), ("models", models), ("envs", envs)):
        if value is not None and not (
            isinstance(value, list) and all(isinstance(v, str) for v in value)
        ):
            raise SweepError(f"{path} [grid] {name}: expected a list of names, got {value!r}")
    out = grid.get("out")
    if out is not None and not isinstance(out, str):
        raise SweepError(f"{path} [grid] out: expected a folder, got {out!r}")
    normalize, restrict = normalize_settings, _VARIANT_GRID_KEYS
    if envs is not None:  # a grid of RL cells
        from jobs.rl_sweep import VARIANT_GRID_KEYS, normalize_rl_settings

        normalize, restrict = normalize_rl_settings, VARIANT_GRID_KEYS
    variants = {}
    for name, table in _table(doc, "variants", str(path)).items():
        where = f"{path} [variants.{name}]"
        if not isinstance(table, dict):
            raise SweepError(f"{where}: must be a table, got {table!r}")
        variants[name] = _variant(name, table, where, normalize, restrict)
    return SweepSpec(
        tasks=tuple(tasks) if tasks is not None else None,
        models=tuple(models) if models is not None else None,
        seeds=parse_seeds(grid["seeds"], f"{path} [grid] seeds") if "seeds" in grid else None,
        data=_path_map(doc["data"], f"{path} data") if "data" in doc else {},
        gen_data=_path_map(doc["gen_data"], f"{path} gen_data") if "gen_data" in doc else {},
        settings=normalize(_table(doc, "settings", str(path)), f"{path} [settings]"),
        variants=variants,
        out=out,
        run=dict(run),
        source=str(path),
        envs=tuple(envs) if envs is not None else None,
    )


def _variant(name: str, table: Mapping[str, Any], where: str, normalize=normalize_settings,
             restrict_keys: tuple[str, ...] = _VARIANT_GRID_KEYS) -> dict[str, Any]:
    if not _VARIANT_NAME.fullmatch(name):
        raise SweepError(
            f"{where}: a variant name must be letters, digits and _.+- (it names folders)"
        )
    restrict = {k: table[k] for k in restrict_keys if k in table}
    for key, value in restrict.items():
        if not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
            raise SweepError(f"{where} {key}: expected a list of names, got {value!r}")
    settings = normalize({k: v for k, v in table.items() if k not in restrict_keys}, where)
    return {**settings, **{k: tuple(v) for k, v in restrict.items()}}


def _dataset_identity(folder: str, task: str, where: str) -> dict[str, Any]:
    """What identifies a dataset: its generation settings from ``meta.json`` (not the path)."""
    from environments.datasets import DatasetError, load_meta

    try:
        meta = load_meta(folder)
    except DatasetError as err:
        raise SweepError(
            f"{where}: {err} (make it with `gatelord generate --task {task} --out {folder}`)"
        ) from None
    if meta["task"] != task:
        raise SweepError(f"{where}: dataset {folder} is for task {meta['task']!r}, not {task!r}")
    keys = ("task", "policy", "sizes", "steps", "seed", "config", "spec_hash")
    identity = {k: meta.get(k) for k in keys}
    # Fetch sets (environments.fetch_data) name their kind and record what they came from
    extra = ("dataset", "sources", "episode_seed_ranges", "grasp_criterion", "grasp_step")
    identity.update({k: meta[k] for k in extra if k in meta})
    return identity


@dataclass(frozen=True, eq=False)
class Cell:
    """One run of the grid: task x model type x variant x seed, with its resolved settings.

    ``data`` / ``gen_data`` are absolute dataset folders; ``settings`` the canonical settings
    (shared, then the variant's, then the command line's overrides); ``data_id`` / ``gen_id``
    the datasets' identities (their generation settings, so a moved dataset is the same one).
    """

    task: str
    model: str
    variant: str
    seed: int
    data: str
    gen_data: str | None
    settings: dict[str, Any]
    data_id: dict[str, Any]
    gen_id: dict[str, Any] | None

    @property
    def name(self) -> str:
        """Folder name: ``TASK-MODEL-VARIANT-sSEED``."""
        return f"{self.task}-{self.model}-{self.variant}-s{self.seed}"

    @property
    def label(self) -> str:
        """Row name in tables: the model type, ``MODEL-VARIANT`` for a named variant."""
        return self.model if self.variant == DEFAULT_VARIANT else f"{self.model}-{self.variant}"

    @property
    def dataset(self) -> str | None:
        """The training data's dataset name (Fetch: "grasp", "diverse", ...), None if unnamed."""
        return self.data_id.get("dataset")

    @property
    def plan_episodes(self) -> int:
        """Planning episodes (0: the cell does not plan)."""
        return int(self.settings.get("plan_episodes", 0))

    def model_config(self):
        """The :class:`~world_models.config.ModelConfig` this cell trains."""
        from world_models.config import default_model_config

        model_keys, _ = _config_fields()
        overrides = {k: v for k, v in self.settings.items() if k in model_keys}
        return default_model_config(self.task, self.model, self.dataset, **overrides)

    def train_config(self):
        """The :class:`~world_models.train.TrainConfig` of this cell (one torch thread)."""
        from world_models.train import default_train_config

        _, train_keys = _config_fields()
        overrides = {k: v for k, v in self.settings.items() if k in train_keys and k != "schedule"}
        schedule = self.settings.get("schedule", "short")
        regime = self.settings.get("regime", "scheduled")
        return default_train_config(
            self.task, self.model, schedule, self.dataset, regime, seed=self.seed,
            num_threads=1, **overrides
        )

    def plan_options(self) -> dict[str, Any] | None:
        """Keyword arguments of :func:`jobs.planning.plan_task`, None without planning."""
        if not self.plan_episodes:
            return None
        s = self.settings
        return {
            "planner": s.get("planner", "icem"),
            "episodes": self.plan_episodes,
            "seed": s.get("plan_seed", self.seed),
            "population": s.get("population"),
            "horizon": s.get("horizon"),
            "iterations": s.get("iterations"),
            "elites": s.get("elites"),
            "label": self.label,
        }

    def selection(self):
        """The cell's :class:`~jobs.selection.PlanSelection` (None: it does not select)."""
        from jobs.selection import PlanSelection

        return PlanSelection.from_settings(self.settings)

    def stage_settings(self) -> dict[str, dict[str, Any] | None]:
        """What determines each stage's output (the JSON-able record in ``cell.json``).

        The training's includes ``selection`` only for a cell that selects for planning, so
        the hashes of every other cell are those of cells made before the option existed.
        """
        train_config = self.train_config().to_dict()
        train_config.pop("num_threads")
        train = {
            "task": self.task,
            "model_type": self.model,
            "seed": self.seed,
            "data": self.data_id,
            "gen_data": self.gen_id,
            "train_size": self.settings.get("train_size"),
            "val_size": self.settings.get("val_size"),
            "model_config": self.model_config().to_dict(),
            "train_config": train_config,
        }
        selection = self.selection()
        if selection is not None:
            train["selection"] = selection.to_dict()
        evaluate = {
            "gen_data": self.gen_id,
            "eval_size": self.settings.get("eval_size"),
            "event": get_world(self.task).event,
        }
        return {"train": train, "evaluate": evaluate, "plan": self.plan_options()}

    def hashes(self) -> dict[str, str | None]:
        """Hash per stage (chained on the training's) and of the whole cell."""
        stages = self.stage_settings()
        train = settings_hash(stages["train"])
        out = {
            "train": train,
            "evaluate": settings_hash([train, stages["evaluate"]]),
            "plan": None if stages["plan"] is None else settings_hash([train, stages["plan"]]),
        }
        out["cell"] = settings_hash(out)
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-able description (``sweep.json``, ``cell.json``)."""
        return {
            "name": self.name,
            "task": self.task,
            "model": self.model,
            "variant": self.variant,
            "seed": self.seed,
            "label": self.label,
            "data": self.data,
            "gen_data": self.gen_data,
            "settings": {
                k: list(v) if isinstance(v, tuple) else v for k, v in self.settings.items()
            },
        }


def _folder_for(task: str, paths: list[dict[str, str]]) -> str | None:
    """The first of the maps (highest priority first) that names a folder for ``task``."""
    for mapping in paths:
        for key in (task, "*"):
            if key in mapping:
                return mapping[key]
    return None


def expand_grid(spec: SweepSpec) -> list[Cell]:
    """All cells of the grid, seed by seed (so the first seeds finish first), checked.

    A grid with ``envs`` is one of RL cells (:func:`jobs.rl_sweep.expand_rl_grid`).

    Raises:
        SweepError: for a missing or unknown task, model type, seed list or dataset, a variant
            restricted to tasks / models outside the grid, or settings a config refuses
            (naming the variant and the error); for a grid with both tasks and envs.
    """
    where = spec.source
    if spec.envs:
        if spec.tasks:
            raise SweepError(f"{where}: a grid has world-model tasks or RL envs, not both (tasks "
                             f"{list(spec.tasks)}, envs {list(spec.envs)})")  # fmt: skip
        from jobs.rl_sweep import expand_rl_grid

        return expand_rl_grid(spec)
    from world_models.config import MODEL_TYPES

    tasks = _choices("task", spec.tasks or (), world_names(), f"{where}: tasks")
    models = _choices("model type", spec.models or (), MODEL_TYPES, f"{where}: models")
    if not spec.seeds:
        raise SweepError(f"{where}: no seeds (--seeds 0,1,2 or [grid] seeds = [0, 1, 2])")
    variants = spec.variants or {DEFAULT_VARIANT: {}}
    identities: dict[tuple[str, str], dict[str, Any]] = {}

    def identity(folder: str, task: str, where: str) -> dict[str, Any]:
        if (folder, task) not in identities:
            identities[folder, task] = _dataset_identity(folder, task, where)
        return identities[folder, task]

    overrides = normalize_settings(spec.overrides, f"{where}: overrides")
    shared = normalize_settings(spec.settings, f"{where}: settings")
    plans: list[tuple[str, str, str, dict[str, Any], str, str | None]] = []
    for name, variant in variants.items():
        vwhere = f"{where} variant {name!r}"
        # a variant's tasks / models lists restrict it to that part of the grid
        v_tasks = _choices("task", variant.get("tasks", tasks), world_names(), f"{vwhere}: tasks")
        v_models = variant.get("models", models)
        v_models = _choices("model type", v_models, MODEL_TYPES, f"{vwhere}: models")
        settings = {**shared, **variant, **overrides}
        for key in _VARIANT_GRID_KEYS:
            settings.pop(key, None)
        data_maps = [_path_map(settings.pop("data"), vwhere)] if "data" in settings else []
        gen_maps = [_path_map(settings.pop("gen_data"), vwhere)] if "gen_data" in settings else []
        for task in (t for t in tasks if t in v_tasks):
            data = _folder_for(task, [*data_maps, spec.data])
            if not data:
                raise SweepError(
                    f"{vwhere}: no dataset for task {task!r}: pass --data DIR (or TASK=DIR), or "
                    f"set data in the TOML file"
                )
            gen = _folder_for(task, [*gen_maps, spec.gen_data]) or None
            for model in (m for m in models if m in v_models):
                plans.append((task, model, name, settings, data, gen))
    cells = []
    for seed in spec.seeds:
        for task, model, name, settings, data, gen in plans:
            vwhere = f"{where} variant {name!r} ({task}/{model})"
            data_abs = str(Path(data).expanduser().resolve())
            gen_abs = None if gen is None else str(Path(gen).expanduser().resolve())
            cell = Cell(
                task=task,
                model=model,
                variant=name,
                seed=seed,
                data=data_abs,
                gen_data=gen_abs,
                settings=dict(sorted(settings.items())),
                data_id=identity(data_abs, task, f"{vwhere} data"),
                gen_id=None if gen_abs is None else identity(gen_abs, task, f"{vwhere} gen_data"),
            )
            if seed == spec.seeds[0]:
                _check_cell(cell, vwhere)
            cells.append(cell)
    return cells


def _check_cell(cell: Cell, where: str) -> None:
    """Builds the cell's configs once so that a bad value fails before anything runs."""
    try:
        cell.model_config()
        train_config = cell.train_config()
        selection = cell.selection()
        if selection is not None and selection.every % train_config.eval_every:
            raise ValueError(f"select_plan_every ({selection.every}) must be a multiple of "
                             f"eval_every ({train_config.eval_every})")  # fmt: skip
    except ValueError as err:
        raise SweepError(f"{where}: {err}") from None
    if selection is not None and cell.task not in planning_world_names():
        raise SweepError(f"{where}: select_plan_every: {cell.task!r} has no planning task")
    options = cell.plan_options()
    if options is not None and options["seed"] in seed_range("selection"):
        span = seed_range("selection")
        raise SweepError(f"{where}: plan_seed {options['seed']} is in the selection range "
                         f"{span.first}-{span.last}, whose episodes choose checkpoints; report "
                         f"on others (docs/planning.md, 'Seed ranges')")  # fmt: skip
    if options is not None:
        from planner import OPTIMIZERS

        if options["planner"] not in OPTIMIZERS:
            choices = ", ".join(sorted(OPTIMIZERS))
            raise SweepError(
                f"{where}: unknown planner {options['planner']!r}; choose from {choices}"
            )
