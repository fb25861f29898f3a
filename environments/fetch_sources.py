"""The data policies of the Fetch datasets (:mod:`environments.fetch_data`).

A data policy is any callable ``policy(state [B, 25] float64, goal [B, 3]) -> actions [B, 4]``,
an object with ``.act`` of that signature, a checkpoint path that
:func:`environments.fetch_mlp.load_policy` reads, or a *source spec*: a picklable, hashable
object with ``make_actor(env)`` that each worker process resolves once into an actor on its own
env (the guided expert of :mod:`jobs.fetch_expert` is one; the generator only calls
``make_actor`` and the actor's optional ``begin_episode(env, seed)``, so it needs no planner).
:class:`PolicySource` names one and gives its share of the episodes; :func:`resolve_policy`
turns one into its callable, cached per process (:func:`worker_cached`, which also holds the
worker's env); :func:`policy_fingerprint` is what stands for it in the settings hash and
``meta["sources"]`` (:func:`source_fingerprints`).

:data:`EXPERT_SHARE` is the default share of expert episodes per dataset (CLI
``--expert-share``). :class:`FetchDataError`, the error of the whole generator, lives here
because the sources raise it too. :mod:`environments.fetch_data` imports this module (never the
other way round) and re-exports its data-policy names (``PolicySource``, ``EXPERT_SHARE``,
``source_from_path``, ``resolve_policy``, ``Policy``, ``FetchDataError``).

Symbols: B = batch.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from core.files import file_sha256
from environments.fetch_mlp import load_policy

# Share of expert episodes (jobs.fetch_expert.ExpertSource) next to the distilled policy, per
# dataset (CLI --expert-share). An expert episode costs ~40 s of CPU (50 steps at ~0.8 s)
# against ~0.07 s for a policy episode: 0.25 % of diverse's 25.6k episodes is ~64 expert
# episodes, ~43 CPU-minutes.
# The grasp sets filter windows from up to 20x their size in episodes and take none: an expert
# episode would buy at most one window there, and the policy's own grasps fill them.
EXPERT_SHARE = {"diverse": 0.0025, "grasp": 0.0, "grasp-later": 0.0}

Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]


class FetchDataError(ValueError):
    """Bad settings, an unfillable quota or a broken data policy."""


@dataclass(frozen=True)
class PolicySource:
    """One data policy and its share of the episodes.

    Attributes:
        name: recorded per episode (``source`` indexes ``meta["sources"]``).
        policy: a callable ``(state [B, 25], goal [B, 3]) -> [B, 4]``, an object with ``.act``
            of that signature, a checkpoint path for ``fetch_mlp.load_policy`` (loaded once
            per process, its sha256 part of the settings hash), or a source spec with
            ``make_actor(env)`` such as ``jobs.fetch_expert.ExpertSource`` (resolved once per
            process on its env). Callables and specs must pickle for Ray; their ``fingerprint``
            attribute (else their qualified name) stands for them in the settings hash, so
            give one that changes with their behaviour.
        weight: relative share of the episodes.
    """

    name: str
    policy: Any
    weight: float = 1.0


# --- resolution, cached per worker process -------------------------------------------------
_WORKER: dict[Hashable, Any] = {}  # per process: the env, its fast step, policies, actors


def worker_cached(key: Hashable, make: Callable[[], Any]) -> Any:
    """``make()``, called once per process for ``key`` (nothing is kept if it raises)."""
    if key not in _WORKER:
        _WORKER[key] = make()
    return _WORKER[key]


def load_cached_policy(path: str | os.PathLike) -> Any:
    """The policy of an :mod:`environments.fetch_mlp` checkpoint, loaded once per process."""
    return worker_cached(f"policy:{os.fspath(path)}", lambda: load_policy(path)[0])


def resolve_policy(policy: Any, env=None) -> Policy:
    """The callable of a data policy (cached per process).

    Args:
        policy: a callable, an object with ``.act``, a checkpoint path, or a source spec with
            ``make_actor(env)`` (its actor, built once per process and env, is returned as it
            is: callable, maybe with ``begin_episode``).
        env: the process's env; needed for source specs.
    """
    if isinstance(policy, str | os.PathLike):
        policy = load_cached_policy(policy)
    elif callable(getattr(policy, "make_actor", None)):
        if env is None:
            raise FetchDataError(f"resolve_policy: the source spec {policy!r} needs an env")
        return worker_cached(("actor", policy, id(env)), lambda: policy.make_actor(env))
    act = getattr(policy, "act", None)
    if callable(act):
        return act
    if not callable(policy):
        raise FetchDataError(f"a data policy must be callable or have .act, got {policy!r}")
    return policy


def policy_fingerprint(policy: Any) -> str:
    """What stands for a data policy in the settings hash and ``meta["sources"]``.

    ``sha256:<hex>`` of a checkpoint path, else the policy's ``fingerprint`` attribute, else the
    module and qualified name of the callable (or of its type).
    """
    if isinstance(policy, str | os.PathLike):
        path = Path(policy)
        if not path.is_file():
            raise FetchDataError(f"data policy checkpoint {path} does not exist")
        return "sha256:" + file_sha256(path)
    fingerprint = getattr(policy, "fingerprint", None)
    if fingerprint is not None:
        return str(fingerprint)
    kind = policy if isinstance(policy, type) or callable(policy) else type(policy)
    name = getattr(kind, "__qualname__", type(kind).__qualname__)
    return f"{getattr(kind, '__module__', '?')}.{name}"


def source_fingerprints(sources: Sequence[PolicySource]) -> list[dict[str, Any]]:
    """``{name, weight, fingerprint}`` per source: the settings hash's and ``meta["sources"]``."""
    return [
        {"name": s.name, "weight": s.weight, "fingerprint": policy_fingerprint(s.policy)}
        for s in sources
    ]


# --- a checkpoint as a source ---------------------------------------------------------------------
def source_from_path(path: str | Path, name: str = "distilled") -> PolicySource:
    """A :class:`PolicySource` of a :mod:`environments.fetch_mlp` checkpoint (loaded by workers)."""
    path = Path(path)
    if not path.is_file():
        raise FetchDataError(f"data policy checkpoint {path} does not exist")
    return PolicySource(name, str(path.resolve()))


__all__: Sequence[str] = (
    "EXPERT_SHARE",
    "FetchDataError",
    "Policy",
    "load_cached_policy",
    "PolicySource",
    "policy_fingerprint",
    "resolve_policy",
    "source_fingerprints",
    "source_from_path",
    "worker_cached",
)
