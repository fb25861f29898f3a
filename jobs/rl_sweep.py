"""RL cells of ``gatelord sweep``: environments x cell types x seeds x named variants.

A sweep grid whose ``[grid]`` names ``envs`` (gymnasium ids of MiniGrid environments) instead of
``tasks`` is made of :class:`RLCell` s: each trains the PPO agent of :mod:`rl` with one
recurrent cell (``models``: ``gatelord``, ``lstm``, ``gru``) on one environment and scores the
final policy, into ``OUT/ENV-MODEL-VARIANT-sSEED/``, through the same machinery as the
world-model cells (:mod:`jobs.cell`: partial folder, stage hashes, ``cell.json``;
:mod:`jobs.sweep`: the local and Ray backends, one Ray task per cell). The stages:

* ``train``: :func:`jobs.rl.train_rl` into ``policy.pt`` and ``log.json``; a killed cell resumes
  from the partial folder's ``policy.pt`` (written every ``checkpoint_every`` updates). With
  ``zero_shot_every`` N > 0 and a ``zero_shot`` environment, the current policy is also
  evaluated there every N updates during training (``zero_shot_episodes`` episodes; the rows
  of ``log.json``, :class:`jobs.rl.RLTrainJob`), which is then part of the training's hash.
* ``evaluate``: :func:`jobs.rl.evaluate_rl` of ``policy.pt``, ``eval_episodes`` episodes on the
  training environment and on every ``zero_shot`` environment (zero-shot transfer), into
  ``eval.json``; none with ``eval_episodes = 0``.

Setting keys (``[settings]``, ``[variants.NAME]``, ``--set``; :func:`rl_setting_keys`): the
fields of :class:`rl.ppo.PPOConfig` but ``env_id``, ``cell`` and ``seed`` (``frames``, ``lr``,
``num_envs``, ``max_steps``, ...), ``zero_shot``, ``zero_shot_every``, ``zero_shot_episodes``,
``eval_episodes``, ``eval_seed`` and ``checkpoint_every``. Any value may be a table
``ENV_ID = value``: the value for that environment only (environments it does not name keep the
default), e.g. a frames budget per environment. A variant's ``envs`` and ``models`` lists
restrict it to part of the grid.
"""

from __future__ import annotations

import dataclasses
import gzip
import hashlib
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, ClassVar

from core.files import publish_folder, settings_hash, write_json
from jobs.grid import DEFAULT_VARIANT, SweepError, _choices, _unknown

__all__ = [
    "STAGE_FILES",
    "RLCell",
    "archive_cell",
    "keep_partial",
    "expand_rl_grid",
    "normalize_rl_settings",
    "partial_frames",
    "read_log",
    "restore_partials",
    "rl_setting_keys",
    "summary",
]

STAGE_FILES = {"train": ("policy.pt", "log.json"), "evaluate": ("eval.json",)}
"""The files each stage of an RL cell makes (and ``cell.json`` records with their SHA-256)."""
_PPO_FIXED = ("env_id", "cell", "seed")
_EXTRA_KEYS: dict[str, str] = {
    "zero_shot": "environment id(s) the final policy is also evaluated on (zero-shot transfer)",
    "zero_shot_every": "updates between zero-shot evaluations of the current policy during "
    "training, on the one zero_shot environment, into log.json (default 0: none)",
    "zero_shot_episodes": "episodes per zero-shot evaluation during training (default 20)",
    "eval_episodes": "evaluation episodes per environment (default 100; 0: no evaluation)",
    "eval_seed": "episode k of an evaluation is seeded eval_seed + k (default 1000000)",
    "checkpoint_every": "updates between checkpoints, what a killed cell resumes from "
    "(default 10; not part of the settings hash)",
}
_EVAL_EPISODES, _EVAL_SEED, _CHECKPOINT_EVERY = 100, 1_000_000, 10
_ZERO_SHOT_EPISODES = 20  # jobs.rl.RLTrainJob.zero_shot_episodes
_ENV_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,99}$")
VARIANT_GRID_KEYS = ("envs", "models")
"""Keys of a ``[variants.NAME]`` table of an RL grid that restrict it to part of the grid."""


@cache
def _ppo_fields() -> dict[str, str]:
    """PPOConfig field -> type string, the settable ones."""
    from rl.ppo import PPOConfig

    return {f.name: str(f.type) for f in dataclasses.fields(PPOConfig) if f.name not in _PPO_FIXED}


def rl_setting_keys() -> dict[str, str]:
    """Every key the settings of an RL grid accept -> help."""
    keys = {k: f"PPOConfig.{k} ({t})" for k, t in _ppo_fields().items()}
    return dict(sorted({**keys, **_EXTRA_KEYS}.items()))


def _value(key: str, value: Any, where: str) -> Any:
    """One setting value checked against its key's type (ints -> floats, whole floats -> ints)."""
    kind = _ppo_fields().get(key)
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if key == "zero_shot":
        values = [value] if isinstance(value, str) else value
        if not isinstance(values, list | tuple) or not all(isinstance(v, str) for v in values):
            raise SweepError(f"{where}: zero_shot must be an environment id or a list of them, "
                             f"got {value!r}")  # fmt: skip
        return tuple(values)
    if kind == "bool":
        if not isinstance(value, bool):
            raise SweepError(f"{where}: {key} must be true or false, got {value!r}")
        return value
    if kind == "float":
        if not number:
            raise SweepError(f"{where}: {key} must be a number, got {value!r}")
        return float(value)
    # the int fields (frames, num_envs, ...; max_steps: int | None) and the extra int keys
    if not number or value != int(value):
        raise SweepError(f"{where}: {key} must be a whole number, got {value!r}")
    value = int(value)
    least = (0 if key in ("eval_episodes", "zero_shot_every") else None if key == "eval_seed"
             else 1)  # fmt: skip
    if least is not None and value < least:
        raise SweepError(f"{where}: {key} must be >= {least}, got {value}")
    return value


def normalize_rl_settings(raw: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Checks the setting keys and values of an RL grid; returns them under canonical names.

    ``-`` in keys reads as ``_``. A table value (``{ENV_ID: value}``) holds one value per
    environment, each checked like a plain value.

    Raises:
        SweepError: naming ``where`` and the key, for an unknown key or a wrongly typed value.
    """
    known = rl_setting_keys()
    out: dict[str, Any] = {}
    bad = []
    for key, value in raw.items():
        name = key.replace("-", "_")
        if name not in known:
            bad.append(key)
            continue
        if name in out:
            raise SweepError(f"{where}: {name} is set twice (through {key!r})")
        if isinstance(value, dict):
            out[name] = {env: _value(name, v, f"{where} {key}.{env}") for env, v in value.items()}
        else:
            out[name] = _value(name, value, where)
    if bad:
        raise _unknown("setting", bad, known, where)
    return out


@dataclass(frozen=True, eq=False)
class RLCell:
    """One RL run of the grid: environment x cell type x variant x seed, its settings resolved.

    ``settings`` are the canonical settings of this environment (shared, then the variant's,
    then the command line's overrides; per-environment tables already picked).
    """

    env: str
    model: str
    variant: str
    seed: int
    settings: dict[str, Any]
    kind: ClassVar[str] = "rl"
    """What :mod:`jobs.cell` runs for this cell (world-model cells have no ``kind``)."""

    @property
    def task(self) -> str:
        """The environment id (the row's first column in the tables)."""
        return self.env

    @property
    def name(self) -> str:
        """Folder name: ``ENV-MODEL-VARIANT-sSEED``."""
        return f"{self.env}-{self.model}-{self.variant}-s{self.seed}"

    @property
    def label(self) -> str:
        """Row name in tables: the cell type, ``MODEL-VARIANT`` for a named variant."""
        return self.model if self.variant == DEFAULT_VARIANT else f"{self.model}-{self.variant}"

    @property
    def checkpoint_every(self) -> int:
        """Updates between checkpoints."""
        return int(self.settings.get("checkpoint_every", _CHECKPOINT_EVERY))

    def ppo_config(self):
        """The :class:`rl.ppo.PPOConfig` this cell trains with."""
        from rl.ppo import PPOConfig

        fields = _ppo_fields()
        values = {k: v for k, v in self.settings.items() if k in fields}
        return PPOConfig(env_id=self.env, cell=self.model, seed=self.seed, **values)

    def zero_shot_curve(self) -> dict[str, Any] | None:
        """The :class:`jobs.rl.RLTrainJob` fields of the zero-shot evaluations during training.

        ``None`` unless ``zero_shot_every`` > 0 and a ``zero_shot`` environment is set.

        Raises:
            ValueError: ``zero_shot_every`` with several ``zero_shot`` environments.
        """
        every = int(self.settings.get("zero_shot_every", 0))
        envs = tuple(self.settings.get("zero_shot", ()))
        if not every or not envs:
            return None
        if len(envs) > 1:
            raise ValueError(f"zero_shot_every evaluates one zero_shot environment during "
                             f"training, got {list(envs)}")  # fmt: skip
        return {"zero_shot_env": envs[0], "zero_shot_every": every,
                "zero_shot_episodes": int(self.settings.get("zero_shot_episodes",
                                                            _ZERO_SHOT_EPISODES))}  # fmt: skip

    def train_job(self, out: Path):
        """The :class:`jobs.rl.RLTrainJob` of the training stage, into ``out``."""
        from jobs.rl import RLTrainJob

        return RLTrainJob(out=out, ppo=self.ppo_config(), checkpoint_every=self.checkpoint_every,
                          **(self.zero_shot_curve() or {}))  # fmt: skip

    def eval_options(self) -> dict[str, Any] | None:
        """The evaluation stage's settings, None with ``eval_episodes = 0``."""
        episodes = int(self.settings.get("eval_episodes", _EVAL_EPISODES))
        if not episodes:
            return None
        envs = list(dict.fromkeys([self.env, *self.settings.get("zero_shot", ())]))
        return {"envs": envs, "episodes": episodes,
                "seed": int(self.settings.get("eval_seed", _EVAL_SEED)),
                "max_steps": self.settings.get("max_steps")}  # fmt: skip

    def stage_settings(self) -> dict[str, dict[str, Any] | None]:
        """What determines each stage's output (the JSON-able record in ``cell.json``).

        The training's holds ``zero_shot`` (:meth:`jobs.rl.RLTrainJob.zero_shot_options`) only
        where the cell evaluates zero-shot during training, so other cells keep their hashes.
        """
        train = {"kind": "rl", "ppo": self.ppo_config().to_dict()}
        if self.zero_shot_curve() is not None:
            train["zero_shot"] = self.train_job(Path()).zero_shot_options()
        return {"train": train, "evaluate": self.eval_options()}

    def hashes(self) -> dict[str, str | None]:
        """Hash per stage (the evaluation's chained on the training's) and of the whole cell."""
        stages = self.stage_settings()
        train = settings_hash(stages["train"])
        out = {"train": train,
               "evaluate": None if stages["evaluate"] is None
               else settings_hash([train, stages["evaluate"]])}  # fmt: skip
        out["cell"] = settings_hash(out)
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-able description (``sweep.json``, ``cell.json``)."""
        return {
            "name": self.name,
            "cell_kind": self.kind,
            "task": self.env,
            "env": self.env,
            "model": self.model,
            "variant": self.variant,
            "seed": self.seed,
            "label": self.label,
            "settings": {k: list(v) if isinstance(v, tuple) else v
                         for k, v in self.settings.items()},
        }  # fmt: skip


def _for_env(settings: Mapping[str, Any], env: str) -> dict[str, Any]:
    """The settings of one environment: table values picked (a table without it: unset)."""
    out = {}
    for key, value in settings.items():
        if isinstance(value, dict):
            if env in value:
                out[key] = value[env]
        else:
            out[key] = value
    return out


def _check_env_ids(ids: list[str], where: str) -> None:
    """Every id names a registered MiniGrid environment with an image view (folder-safe)."""
    from rl.envs import make_env

    for env_id in dict.fromkeys(ids):
        if not _ENV_ID.fullmatch(env_id):
            raise SweepError(f"{where}: {env_id!r} is not usable as a folder name")
        try:
            make_env(env_id).close()
        except ValueError as err:
            raise SweepError(f"{where}: {err}") from None


def expand_rl_grid(spec) -> list[RLCell]:
    """All RL cells of ``spec`` (a :class:`jobs.grid.SweepSpec` with ``envs``), seed by seed.

    Raises:
        SweepError: for an unknown environment, cell type or setting, datasets given, no seeds,
            or settings :class:`rl.ppo.PPOConfig` refuses (naming the variant).
    """
    from rl.model import CELLS

    where = spec.source
    if spec.data or spec.gen_data:
        raise SweepError(f"{where}: an RL grid (envs) trains on its environments; it takes no "
                         f"data or gen_data")  # fmt: skip
    envs = tuple(spec.envs)
    if not envs or len(set(envs)) != len(envs):
        raise SweepError(f"{where}: envs must name each environment once, got {list(envs)}")
    models = _choices("cell type", spec.models or (), CELLS, f"{where}: models")
    if not spec.seeds:
        raise SweepError(f"{where}: no seeds (--seeds 0,1,2 or [grid] seeds = [0, 1, 2])")
    variants = spec.variants or {DEFAULT_VARIANT: {}}
    shared = normalize_rl_settings(spec.settings, f"{where}: settings")
    overrides = normalize_rl_settings(spec.overrides, f"{where}: overrides")
    plans: list[tuple[str, str, str, dict[str, Any]]] = []
    named = list(envs)
    for name, variant in variants.items():
        vwhere = f"{where} variant {name!r}"
        extra = [k for k in variant if k not in VARIANT_GRID_KEYS and k not in rl_setting_keys()]
        if extra:
            raise _unknown("setting", extra, rl_setting_keys(), vwhere)
        v_envs = variant.get("envs", envs)
        named += list(v_envs)
        v_models = _choices("cell type", variant.get("models", models), CELLS,
                            f"{vwhere}: models")  # fmt: skip
        settings = {**shared, **{k: v for k, v in variant.items() if k not in VARIANT_GRID_KEYS},
                    **overrides}  # fmt: skip
        for value in settings.values():
            if isinstance(value, dict):
                named += list(value)
        for env in (e for e in envs if e in v_envs):
            resolved = _for_env(settings, env)
            named += list(resolved.get("zero_shot", ()))
            for model in (m for m in models if m in v_models):
                plans.append((env, model, name, dict(sorted(resolved.items()))))
    _check_env_ids(named, f"{where}: envs")
    cells = []
    for seed in spec.seeds:
        for env, model, name, settings in plans:
            cell = RLCell(env=env, model=model, variant=name, seed=seed, settings=settings)
            if seed == spec.seeds[0]:
                try:
                    cell.ppo_config()
                    cell.zero_shot_curve()
                except (ValueError, TypeError) as err:
                    raise SweepError(f"{where} variant {name!r} ({env}/{model}): {err}") from None
            cells.append(cell)
    return cells


# --- the stages (run by jobs.cell) ----------------------------------------------------------
def train_stage(cell: RLCell, work: Path, final: Path, on_progress) -> dict[str, Any]:
    """:func:`jobs.rl.train_rl` into ``work``, resuming from ``work/policy.pt`` if it is there."""
    from jobs.rl import train_rl

    job = cell.train_job(work)

    def on_update(row: dict[str, Any]) -> None:
        if on_progress is not None:
            on_progress("train", {**row, "budget": job.ppo.frames})

    result = train_rl(job, on_update=on_update)
    keys = ("frames", "updates", "episodes", "success", "return", "fps", "resumed")
    return {key: result[key] for key in keys}


def evaluate_stage(cell: RLCell, work: Path, final: Path, on_progress) -> dict[str, Any]:
    """:func:`jobs.rl.evaluate_rl` of ``work/policy.pt`` on each environment, into eval.json."""
    from jobs.rl import RLEvaluateJob, evaluate_rl

    options = cell.eval_options()
    results = {}
    for env in options["envs"]:
        job = RLEvaluateJob(policy=work / "policy.pt", env_id=env, episodes=options["episodes"],
                            seed=options["seed"], max_steps=options["max_steps"])  # fmt: skip
        results[env] = evaluate_rl(job)
    write_json(work / "eval.json", {
        "kind": "rl-evaluation", "policy": str(final / "policy.pt"), "trained_on": cell.env,
        "sweep_cell": {"name": cell.name, "variant": cell.variant, "label": cell.label},
        "evaluations": results,
    })  # fmt: skip
    own = results[cell.env]
    return {"eval_success": own["success_rate"], "eval_reward": own["mean_reward"],
            "zero_shot": {env: r["success_rate"] for env, r in results.items()
                          if env != cell.env}}  # fmt: skip


STAGES = {"train": train_stage, "evaluate": evaluate_stage}
"""Stage name -> ``run(cell, work, final, on_progress) -> info`` (in this order)."""


def summary(stages: dict[str, Any]) -> dict[str, Any]:
    """The ``cell.json`` summary of an RL cell's stage records."""
    train, evaluate = stages.get("train") or {}, stages.get("evaluate") or {}
    return {"frames": train.get("frames"), "success": train.get("success"),
            "return": train.get("return"), "eval_success": evaluate.get("eval_success"),
            "zero_shot": evaluate.get("zero_shot")}  # fmt: skip


def read_log(folder: str | Path) -> dict[str, Any]:
    """The training log of a finished RL cell (``config``, ``history``).

    Its ``log.json``, or for a cell kept in git (:func:`archive_cell`) ``log.json.gz``.
    """
    from jobs.rl import read_log as read_run_log

    log = read_run_log(folder)
    if not log or "history" not in log:
        raise SweepError(f"{folder}: no training log (log.json)")
    return log


def _copy_into_place(final: Path, write: Callable[[Path], None]) -> Path:
    """Makes ``final`` with ``write(folder)`` in a hidden folder beside it, then publishes it.

    ``write`` may raise (a check of the copy): nothing changes then. ``final`` is always the
    old folder or the new one (:func:`core.files.publish_folder`).
    """
    import shutil
    import uuid

    final.parent.mkdir(parents=True, exist_ok=True)
    stage_dir = final.parent / f".{final.name}.{uuid.uuid4().hex[:8]}"
    stage_dir.mkdir()
    try:
        write(stage_dir)
        publish_folder(stage_dir, final, trash=final.parent / f".{stage_dir.name}.old")
    finally:
        if stage_dir.exists():
            shutil.rmtree(stage_dir)
    return final


def _kept_log_matches(kept: Path, sha: str) -> bool:
    from jobs.rl import ARCHIVED_LOG, gunzip_or_none

    data = gunzip_or_none(kept / ARCHIVED_LOG)
    return data is not None and hashlib.sha256(data).hexdigest() == sha


def archive_cell(folder: str | Path, dest: str | Path) -> Path:
    """Copies a finished RL cell's results into ``dest/NAME``, small enough to keep in git.

    Kept: ``cell.json`` and ``eval.json`` as they are, ``log.json`` gzipped (``log.json.gz``,
    no timestamp); ``policy.pt`` (weights and Adam's state, 0.65 MB) is left out. ``gatelord
    table`` reads such a folder like the sweep's, and ``cell.json`` still holds every file's
    SHA-256, the policy's too. A cell kept already with the same ``cell.json`` and files is
    left as it is (another zlib may gzip the same log to other bytes). The copy is made beside
    ``dest/NAME`` and renamed into place, so an interrupted call leaves the old copy or none.

    Raises:
        SweepError: ``folder`` is not a finished RL cell (no ``cell.json`` with a ``train``
            stage, or a file other than the policy missing or not matching its SHA-256).
    """
    import shutil

    from core.files import file_sha256
    from jobs.cell import read_record
    from jobs.rl import ARCHIVED_LOG

    folder, final = Path(folder), Path(dest) / Path(folder).name
    record = read_record(folder)
    if record is None or "train" not in (record.get("stages") or {}):
        raise SweepError(f"{folder}: not a finished RL cell (no cell.json with a train stage)")
    files = {}
    for stage in record["stages"].values():
        for name, sha in (stage.get("files") or {}).items():
            if name == "policy.pt":
                continue
            if not (folder / name).is_file():
                raise SweepError(f"{folder / name}: missing (cell.json records it)")
            if file_sha256(folder / name) != sha:
                raise SweepError(f"{folder / name}: its SHA-256 is not the one cell.json records")
            files[name] = sha
    if (final / "cell.json").is_file() and (final / "cell.json").read_bytes() == (
        folder / "cell.json"
    ).read_bytes() and all(
        _kept_log_matches(final, sha) if name == "log.json"
        else (final / name).is_file() and file_sha256(final / name) == sha
        for name, sha in files.items()
    ):  # fmt: skip
        return final

    def write(stage_dir: Path) -> None:
        shutil.copy2(folder / "cell.json", stage_dir / "cell.json")
        for name in files:
            if name == "log.json":
                data = gzip.compress((folder / name).read_bytes(), compresslevel=9, mtime=0)
                (stage_dir / ARCHIVED_LOG).write_bytes(data)
            else:
                shutil.copy2(folder / name, stage_dir / name)

    return _copy_into_place(final, write)


PARTIAL_FILES = ("policy.pt", "log.json", "stages.json")
"""What a cell in flight resumes from (its last checkpoint), kept by :func:`keep_partial`."""


def partial_frames(folder: str | Path) -> int:
    """The frames of a cell in flight: its checkpoint's, if its log ends there too.

    Raises:
        SweepError: a file of :data:`PARTIAL_FILES` missing or unreadable, or the log and the
            checkpoint at different frames (a kill or a copy between their two writes).
    """
    from rl.checkpoint import read_policy

    folder = Path(folder)
    missing = [name for name in PARTIAL_FILES if not (folder / name).is_file()]
    if missing:
        raise SweepError(f"{folder}: not a cell in flight with a checkpoint (no {missing[0]})")
    try:
        frames = int(read_policy(folder / "policy.pt")["progress"]["frames"])
    except (ValueError, KeyError, TypeError) as err:
        raise SweepError(f"{folder / 'policy.pt'}: not a readable checkpoint ({err})") from None
    history = read_log(folder)["history"]
    logged = history[-1]["frames"] if history else 0
    if logged != frames:
        raise SweepError(f"{folder}: the checkpoint is at {frames} frames, the log at {logged} "
                         f"(copied or killed between their writes); stop the sweep and keep "
                         f"the cell after it resumed, or try again")  # fmt: skip
    return frames


def _copy_partial(src: Path, final: Path, frames: int) -> Path | None:
    """Copies ``src``'s :data:`PARTIAL_FILES` into ``final``, checking the copy.

    Not where a usable copy at ``final`` is as far on as ``frames``: None then.
    """
    import shutil

    if final.exists():
        try:
            if partial_frames(final) >= frames:
                return None
        except SweepError:
            pass  # an unusable copy is replaced

    def write(stage_dir: Path) -> None:
        for name in PARTIAL_FILES:
            shutil.copy2(src / name, stage_dir / name)
        partial_frames(stage_dir)

    return _copy_into_place(final, write)


def keep_partial(folder: str | Path, dest: str | Path) -> Path | None:
    """Copies an RL cell in flight (``OUT/.partial/NAME``) into ``dest/.partial/NAME``.

    The copy is what the cell resumes from on another machine (:func:`restore_partials`): its
    last checkpoint (``policy.pt``: weights, Adam's state, counters, generator), its log and the
    settings hash of its training (``stages.json``); its text log (``OUT/logs``) is not kept.
    A copy that is further on (more frames) is left as it is, and so is a cell finished in
    ``dest``: both return None. The copy is checked (:func:`partial_frames`) before it is
    renamed into place.

    Raises:
        SweepError: see :func:`partial_frames`, for ``folder`` or the copy.
    """
    folder, dest = Path(folder), Path(dest)
    frames = partial_frames(folder)
    if (dest / folder.name / "cell.json").is_file():
        return None
    return _copy_partial(folder, dest / ".partial" / folder.name, frames)


def restore_partials(source: str | Path, out: str | Path) -> list[str]:
    """Copies the cells in flight kept in ``source/.partial`` into ``out/.partial``.

    A cell finished in ``out`` or in ``source`` is left alone, and so is a cell in flight in
    ``out`` as far on as the kept copy (the sweep resumes what is there); a kept copy that is
    further on replaces it. Each copy is checked and made beside its place, then renamed into
    it. Returns the names of the cells copied.
    """
    source, out = Path(source), Path(out)
    copied = []
    for kept in sorted((source / ".partial").glob("*/policy.pt")):
        name = kept.parent.name
        if name.startswith(".") or (out / name / "cell.json").is_file() or (
            source / name / "cell.json"
        ).is_file():  # fmt: skip
            continue
        if _copy_partial(kept.parent, out / ".partial" / name, partial_frames(kept.parent)):
            copied.append(name)
    return copied
