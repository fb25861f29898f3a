"""The data policies of the Fetch datasets (:mod:`environments.fetch_data`).

A data policy is any callable ``policy(state [B, 25] float64, goal [B, 3]) -> actions [B, 4]``,
an object with ``.act`` of that signature, a checkpoint path that
:func:`environments.fetch_policy.load_policy` reads, or a *source spec*: a picklable, hashable
object with ``make_actor(env)`` that each worker process resolves once into an actor on its own
env. :class:`PolicySource` names one and gives its share of the episodes;
:func:`resolve_policy` turns one into its callable, cached per process (:func:`worker_cached`,
which also holds the worker's env); :func:`policy_fingerprint` is what stands for it in the
settings hash and ``meta["sources"]`` (:func:`source_fingerprints`).

Expert episodes: :class:`ExpertSource` is a source spec. ``PolicySource("expert",
ExpertSource(path), weight=w)`` plans every step with ``fetch_policy.GuidedExpert``
(policy-guided iCEM on the env's live MuJoCo data, which the fast step steps), reset and
reseeded per episode from ``[s, 3]`` (:class:`ExpertActor`), so an expert episode too is fixed
by its seed s; its actions get the episode's colored noise like any source's (the expert
replans from wherever the noise took it). It costs ~0.8 s per step (~40 s per episode) against
~0.07 s for a whole policy episode, hence the small default shares of :data:`EXPERT_SHARE` (CLI
``--expert-share``, :func:`policy_sources`).

:class:`FetchDataError`, the error of the whole generator, lives here because the sources raise
it too. :mod:`environments.fetch_data` imports this module (never the other way round) and
re-exports its data-policy names (``PolicySource``, ``ExpertSource``, ``ExpertActor``,
``EXPERT_SHARE``, ``policy_sources``, ``source_from_path``, ``resolve_policy``, ``Policy``,
``FetchDataError``), so code that imports them from there keeps working.

Symbols: B = batch.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from environments.shards import sha256

# Share of expert episodes (ExpertSource) next to the distilled policy, per dataset (CLI
# --expert-share). An expert episode costs ~40 s of CPU (50 steps at ~0.8 s) against ~0.07 s for
# a policy episode: 0.25 % of diverse's 25.6k episodes is ~64 expert episodes, ~43 CPU-minutes.
# The grasp sets filter windows from up to 20x their size in episodes and take none: an expert
# episode would buy at most one window there, and the policy's own grasps fill them.
EXPERT_SHARE = {"diverse": 0.0025, "grasp": 0.0, "grasp-later": 0.0}
_EXPERT_STREAM = 3  # second seed word of the expert's rng (1 and 2: fetch_data's noise, window)

Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]


class FetchDataError(ValueError):
    """Bad settings, an unfillable quota or a broken data policy."""


@dataclass(frozen=True)
class PolicySource:
    """One data policy and its share of the episodes.

    Attributes:
        name: recorded per episode (``source`` indexes ``meta["sources"]``).
        policy: a callable ``(state [B, 25], goal [B, 3]) -> [B, 4]``, an object with ``.act``
            of that signature, a checkpoint path for ``fetch_policy.load_policy`` (loaded
            once per process, its sha256 part of the settings hash), or a source spec with
            ``make_actor(env)`` such as :class:`ExpertSource` (resolved once per process on
            its env). Callables and specs must pickle for Ray; their ``fingerprint``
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


def _load_policy(path: str | os.PathLike) -> Any:
    """The policy of a ``fetch_policy`` checkpoint, loaded once per process."""

    def load() -> Any:
        from environments.fetch_policy import load_policy

        loaded = load_policy(path)
        return loaded[0] if isinstance(loaded, tuple) else loaded

    return worker_cached(f"policy:{os.fspath(path)}", load)


def resolve_policy(policy: Any, env=None) -> Policy:
    """The callable of a data policy (cached per process).

    Args:
        policy: a callable, an object with ``.act``, a checkpoint path, or a source spec with
            ``make_actor(env)`` (its actor, built once per process and env, is returned as it
            is: callable, maybe with ``begin_episode``).
        env: the process's env; needed for source specs.
    """
    if isinstance(policy, str | os.PathLike):
        policy = _load_policy(policy)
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
        return "sha256:" + sha256(path)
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


# --- the guided expert ---------------------------------------------------------------------
@dataclass(frozen=True)
class ExpertSource:
    """The guided expert of a distilled policy as a data source (a picklable source spec).

    Use as ``PolicySource("expert", ExpertSource(path), weight=w)``. Each worker process turns
    it once into an :class:`ExpertActor`: ``fetch_policy.GuidedExpert(env, policy, config,
    seed)`` on the process's env, ``policy`` loaded from ``policy_path``. Its fingerprint (in the
    settings hash and ``meta["sources"]``) holds the checkpoint's sha256 and the config.

    Attributes:
        policy_path: the guiding policy's ``fetch_policy`` checkpoint (made absolute).
        config: the expert's ``fetch_policy.ExpertConfig``; None takes ``ExpertConfig()`` as it
            is when the spec is fingerprinted and resolved.
    """

    policy_path: str
    config: Any = None

    def __post_init__(self):
        object.__setattr__(self, "policy_path", str(Path(self.policy_path).resolve()))

    def expert_config(self) -> Any:
        """The ``ExpertConfig`` the expert runs with."""
        from environments.fetch_policy import ExpertConfig

        return ExpertConfig() if self.config is None else self.config

    @property
    def fingerprint(self) -> str:
        """``expert-v1 sha256:<checkpoint> config:<ExpertConfig as JSON>``."""
        path = Path(self.policy_path)
        if not path.is_file():
            raise FetchDataError(f"expert policy checkpoint {path} does not exist")
        config = json.dumps(dataclasses.asdict(self.expert_config()), sort_keys=True)
        return f"expert-v1 sha256:{sha256(path)} config:{config}"

    def make_actor(self, env) -> ExpertActor:
        """The expert on ``env`` (the worker's env, which the episodes step)."""
        from environments.fetch_policy import GuidedExpert

        expert = GuidedExpert(env, _load_policy(self.policy_path), self.expert_config(), seed=0)
        return ExpertActor(expert)


class ExpertActor:
    """A ``GuidedExpert`` as a data policy whose episodes depend only on their seed.

    :meth:`begin_episode` (called by ``fetch_data.run_episode`` right after ``env.reset``)
    resets the guidance weight to ``config.guidance_init``, forgets iCEM's warm start and
    reseeds the planner's generator from ``np.random.default_rng([seed, 3])``; :meth:`act` plans
    from the env's live MuJoCo data, which ``env.step`` and ``fetch_data.FastFetchStep`` both
    advance.

    Args:
        expert: a ``fetch_policy.GuidedExpert``.
    """

    def __init__(self, expert):
        self.expert = expert

    def begin_episode(self, env, seed: int) -> None:
        """Start the episode of env seed ``seed`` (``env`` must be the expert's env)."""
        if env.unwrapped is not self.expert.env:
            raise FetchDataError("ExpertActor: the episode's env is not the one the expert reads")
        rng = np.random.default_rng([int(seed), _EXPERT_STREAM])
        self.expert.weight = self.expert.config.guidance_init
        self.expert.reset(int(rng.integers(2**63)))

    def act(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """``[1, 4]`` the expert's action now (``state [1, 25]``, ``goal [1, 3]``: the env's)."""
        return self.expert.plan()[None]

    __call__ = act


# --- the CLI's sources ---------------------------------------------------------------------
def source_from_path(path: str | Path, name: str = "distilled") -> PolicySource:
    """A :class:`PolicySource` of a ``fetch_policy`` checkpoint (loaded lazily by workers)."""
    path = Path(path)
    if not path.is_file():
        raise FetchDataError(f"data policy checkpoint {path} does not exist")
    return PolicySource(name, str(path.resolve()))


def policy_sources(
    path: str | Path, expert_share: float = 0.0, expert: Any = None
) -> tuple[PolicySource, ...]:
    """The sources of the CLI: the distilled policy and a share of its guided expert.

    Args:
        path: the ``fetch_policy`` checkpoint.
        expert_share: share of expert episodes in [0, 1] (:data:`EXPERT_SHARE` has the
            defaults): ``distilled`` gets weight ``1 - expert_share``, ``expert``
            (:class:`ExpertSource` of the same checkpoint) ``expert_share``; a source of weight
            0 is left out, so 0 gives exactly :func:`source_from_path`'s single source.
        expert: the expert's ``ExpertConfig`` (None: the default).
    """
    share = float(expert_share)
    if not 0.0 <= share <= 1.0:
        raise FetchDataError(f"expert_share must be in [0, 1], got {expert_share!r}")
    distilled = source_from_path(path)
    sources = [dataclasses.replace(distilled, weight=1.0 - share)] if share < 1.0 else []
    if share > 0.0:
        sources.append(PolicySource("expert", ExpertSource(distilled.policy, expert), share))
    return tuple(sources)


__all__: Sequence[str] = (
    "EXPERT_SHARE",
    "ExpertActor",
    "ExpertSource",
    "FetchDataError",
    "Policy",
    "PolicySource",
    "policy_fingerprint",
    "policy_sources",
    "resolve_policy",
    "source_fingerprints",
    "source_from_path",
    "worker_cached",
)
