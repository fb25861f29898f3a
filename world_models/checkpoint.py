"""Checkpoints: one ``.pt`` file holding a plain dict, loaded ``weights_only``.

The dict holds ``format_version``, ``model_type``, ``config`` (JSON-able values of
:class:`~world_models.config.ModelConfig`), ``task``, ``obs_dim``, ``act_dim``, ``state_dict``,
``summary`` (training summary: epochs, seed, final MSEs, ...) and ``extra``. It is written
atomically (:func:`core.files.atomic_write`: temporary file in the same folder, fsync,
``os.replace``) and read only with
``torch.load(..., weights_only=True)``, so no code in a file ever runs; a file that would need
pickled code is refused. Every failure raises :class:`CheckpointError` with a one-line message
that names the file.

An ensemble file (:func:`save_ensemble`) is the same kind of dict with ``kind: "ensemble"``:
``format_version``, ``kind``, ``model_type``, ``config`` (the members' shared config), ``task``,
``obs_dim``, ``act_dim``, ``members`` (one dict per member: ``state_dict``, ``summary``,
``source`` (the member file's path) and ``sha256`` (of that file, :func:`core.files.file_sha256`)),
``summary`` (``members`` K, ``seeds`` the members' training seeds) and ``extra``.
:func:`load_checkpoint` reads both kinds: an ensemble file gives an
:class:`~world_models.ensemble.Ensemble`.
"""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path
from typing import Any

import torch

from core.files import file_sha256, write_torch
from world_models.config import ModelConfig
from world_models.ensemble import Ensemble, check_members
from world_models.model import WorldModel, build_model

FORMAT_VERSION = 1
_KEYS = ("format_version", "model_type", "config", "task", "obs_dim", "act_dim", "state_dict",
         "summary", "extra")
ENSEMBLE_KIND = "ensemble"
_ENSEMBLE_KEYS = ("format_version", "kind", "model_type", "config", "task", "obs_dim", "act_dim",
                  "members", "summary", "extra")
_MEMBER_KEYS = ("state_dict", "summary", "source", "sha256")


class CheckpointError(ValueError):
    """A checkpoint cannot be written or used; the message is one line naming the file."""


def _one_line(error: BaseException, limit: int = 300) -> str:
    """``error`` as ``"Type: message"`` on one line, at most ``limit`` characters."""
    text = " ".join(line.strip() for line in str(error).splitlines() if line.strip())
    text = f"{type(error).__name__}: {text}" if text else type(error).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _json_able(where: str, value: Any) -> Any:
    """``value`` as plain JSON types (tuples become lists), or a CheckpointError."""
    try:
        return json.loads(json.dumps(value, allow_nan=True))
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"save_checkpoint: {where} must hold only JSON-able values "
                              f"(str, int, float, bool, None, lists, dicts): {error}") from None


def save_checkpoint(path: str | os.PathLike, model: WorldModel, *, task: str, summary: dict,
                    extra: dict | None = None) -> Path:
    """Writes ``model`` and its metadata to ``path`` atomically.

    Args:
        path: destination ``.pt`` file; its folder is created if missing.
        model: the trained :class:`~world_models.model.WorldModel`.
        task: the task the model was trained for ("rrc", "shepherd", ...).
        summary: JSON-able training summary (epochs, seed, final val/test MSE, ...).
        extra: further JSON-able metadata. Default: ``{}``.

    Returns:
        The path written.

    Raises:
        CheckpointError: if summary/extra are not JSON-able or the file cannot be written.
    """
    path = Path(path)
    if not isinstance(model, WorldModel):
        raise CheckpointError(f"save_checkpoint: model must be a WorldModel, got {type(model)}")
    config = model.config
    payload = {
        "format_version": FORMAT_VERSION,
        "model_type": config.model_type,
        "config": config.to_dict(),
        "task": str(task),
        "obs_dim": config.obs_dim,
        "act_dim": config.act_dim,
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "summary": _json_able("summary", dict(summary)),
        "extra": _json_able("extra", dict(extra or {})),
    }
    return _write("save_checkpoint", path, payload)


def _write(where: str, path: Path, payload: dict) -> Path:
    try:
        write_torch(path, payload)
    except OSError as error:
        raise CheckpointError(f"{where}: cannot write {path}: {_one_line(error)}") from None
    return path


def save_ensemble(path: str | os.PathLike, members: list[str | os.PathLike], *,
                  extra: dict | None = None) -> Path:
    """Writes the checkpoints ``members`` as one ensemble file at ``path``, atomically.

    Args:
        path: destination ``.pt`` file; its folder is created if missing.
        members: single-model checkpoint files (:func:`save_checkpoint`) of one task, with one
            config (they may differ only in their weights).
        extra: further JSON-able metadata. Default: ``{}``.

    Returns:
        The path written.

    Raises:
        CheckpointError: for an unreadable member, an ensemble given as a member, members of
            different tasks or configs (naming the field and both files).
    """
    path = Path(path)
    if not members:
        raise CheckpointError("save_ensemble: an ensemble needs at least one member file")
    datas = []
    for member in map(Path, members):
        data = _read(member)
        if data.get("kind") == ENSEMBLE_KIND:
            raise CheckpointError(f"save_ensemble: {member} is an ensemble; give its member "
                                  f"files instead")
        datas.append(data)
    for data, member in zip(datas[1:], members[1:], strict=True):
        if data["task"] != datas[0]["task"]:
            raise CheckpointError(f"save_ensemble: ensemble members differ in task: "
                                  f"{datas[0]['task']!r} in {members[0]}, {data['task']!r} in "
                                  f"{member}")
    try:
        check_members([d["config"] for d in datas], [str(m) for m in members])
    except ValueError as error:
        raise CheckpointError(f"save_ensemble: {error}") from None
    for data, member in zip(datas, members, strict=True):  # every member must load
        _model_from(Path(member), data, data["state_dict"])
    first = datas[0]
    payload = {
        "format_version": FORMAT_VERSION,
        "kind": ENSEMBLE_KIND,
        **{k: first[k] for k in ("model_type", "config", "task", "obs_dim", "act_dim")},
        "members": [{"state_dict": d["state_dict"], "summary": d["summary"],
                     "source": str(m), "sha256": file_sha256(m)}
                    for d, m in zip(datas, members, strict=True)],
        "summary": {"members": len(datas), "seeds": [d["summary"].get("seed") for d in datas]},
        "extra": _json_able("extra", dict(extra or {})),
    }
    return _write("save_ensemble", path, payload)


def _read(path: Path) -> dict:
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist or is not a file")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise CheckpointError(
            f"checkpoint {path} refused: it contains pickled code (objects other than tensors "
            f"and plain values), and checkpoints are only loaded with weights_only=True"
        ) from None
    except Exception as error:  # truncated zip, not a torch file, empty file, ...
        raise CheckpointError(f"checkpoint {path} is not a readable checkpoint (truncated or "
                              f"not a torch file): {_one_line(error)}") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"checkpoint {path} is not a checkpoint: it holds a "
                              f"{type(data).__name__}, expected a dict")
    ensemble = data.get("kind") == ENSEMBLE_KIND
    missing = [k for k in (_ENSEMBLE_KEYS if ensemble else _KEYS) if k not in data]
    if ensemble and not missing and (not isinstance(data["members"], list) or not all(
            isinstance(m, dict) and all(k in m for k in _MEMBER_KEYS) for m in data["members"])):
        missing = [f"members[*].{k}" for k in _MEMBER_KEYS]
    if missing:
        raise CheckpointError(f"checkpoint {path} is not a checkpoint: missing keys {missing}")
    if data["format_version"] != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {data['format_version']!r},"
                              f" but this version of gatelord reads format {FORMAT_VERSION}")
    return data


def load_checkpoint(path: str | os.PathLike, *, task: str | None = None,
                    obs_dim: int | None = None,
                    act_dim: int | None = None) -> tuple[WorldModel | Ensemble, dict]:
    """Rebuilds the model stored at ``path`` (in eval mode) from the file alone.

    Args:
        path: a file written by :func:`save_checkpoint`, or an ensemble file
            (:func:`save_ensemble`), which gives an :class:`~world_models.ensemble.Ensemble`.
        task: if given, the task the checkpoint must have been trained for.
        obs_dim: if given, the observation size the model must have.
        act_dim: if given, the action size the model must have.

    Returns:
        ``(model, info)`` with ``info`` the checkpoint dict without ``state_dict`` (for an
        ensemble: ``members`` without their ``state_dict``).

    Raises:
        CheckpointError: for a missing, truncated, foreign or pickled-code file, a bad format
            version, missing keys, or a task/dims other than requested (naming both).
    """
    path = Path(path)
    data = _read(path)
    if task is not None and data["task"] != task:
        raise CheckpointError(f"checkpoint {path} was trained for task {data['task']!r}, "
                              f"but task {task!r} was requested")
    for name, wanted in (("obs_dim", obs_dim), ("act_dim", act_dim)):
        if wanted is not None and data[name] != wanted:
            raise CheckpointError(f"checkpoint {path} has {name}={data[name]}, "
                                  f"but {name}={wanted} was requested")
    if data.get("kind") == ENSEMBLE_KIND:
        members = [_model_from(path, data, m["state_dict"], f"member {i}: ")
                   for i, m in enumerate(data["members"])]
        try:
            model = Ensemble(members, [m["source"] for m in data["members"]])
        except ValueError as error:
            raise CheckpointError(f"checkpoint {path}: {_one_line(error)}") from None
        info = {k: v for k, v in data.items() if k != "members"}
        info["members"] = [{k: v for k, v in m.items() if k != "state_dict"}
                           for m in data["members"]]
        return model.eval(), info
    model = _model_from(path, data, data["state_dict"])
    info = {k: v for k, v in data.items() if k != "state_dict"}
    return model, info


def _model_from(path: Path, data: dict, state_dict: dict, what: str = "") -> WorldModel:
    """The model of ``data``'s config with ``state_dict`` loaded (eval mode)."""
    try:
        config = ModelConfig.from_dict(data["config"])
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"checkpoint {path} has an invalid config: "
                              f"{_one_line(error)}") from None
    if (config.model_type, config.obs_dim, config.act_dim) != (
            data["model_type"], data["obs_dim"], data["act_dim"]):
        raise CheckpointError(f"checkpoint {path} is inconsistent: its config does not match "
                              f"model_type/obs_dim/act_dim")
    model = build_model(config)
    try:
        model.load_state_dict(state_dict, strict=True)
    except (RuntimeError, TypeError, AttributeError) as error:
        raise CheckpointError(f"checkpoint {path}: {what}state_dict does not fit its config: "
                              f"{_one_line(error)}") from None
    return model.eval()
