"""Sharded, resumable dataset generation: shard store, atomic writes, executors, quotas.

A generator cuts its work into *shards*: consecutive episode seeds ``first_seed ..
first_seed + count - 1`` of one split, numbered ``index`` 0, 1, ... per split, named by a file
stem (``name``, e.g. ``train-00003``). Any object with these five attributes is a shard key
(:class:`ShardKey`; ``environments.fetch_data.ShardSpec`` is one). A module-level, picklable
function ``work(spec) -> {field: array}`` simulates one shard in whatever process runs it; its
result holds ``seconds`` (compute time, a 0-d array) next to the data.

Resume rules (:class:`ShardStore`, folder ``FOLDER`` with ``manifest.json``):

- Every file is written atomically (:func:`core.files.atomic_write`): into
  ``.<name>.tmp-<random>`` beside it, flushed and fsynced, then ``os.replace``-d. A killed run
  leaves at most such temp files; opening the store removes them (with a warning).
- A shard's manifest entry (settings hash, first seed, count, sha256, seconds) is dropped before
  its file is rewritten and added after the file is complete, so an entry never vouches for a
  file that is not whole.
- On a rerun a shard is *reused* when its file exists, it has an entry, the entry's settings
  hash, first seed and count equal the wanted ones and its sha256 equals the file's. Otherwise
  it is regenerated, with a warning naming the reason: *partial* (a file without an entry: the
  run died between the two), *stale* (other settings, first seed or count), *corrupt* (sha256
  mismatch). A missing file is regenerated silently; an unreadable manifest is a warning and
  every shard counts as unvouched.
- The settings hash is the caller's and must cover everything besides the seeds that decides a
  shard's content (format versions, policies, noise, package versions): a changed setting makes
  every shard stale, an unchanged one makes a rerun free.

Scheduling (:func:`fill_quotas`): per split a :class:`SplitQuota` (sequences wanted, episodes
allowed). Each finished shard says per episode whether it yields a sequence (``yields [E]``,
``>= 0``: yes). Shards are submitted in index order per split, to the split furthest behind
its quota first, as many as the executor's ``capacity``; a valid stored shard is loaded
instead of simulated. Only the contiguous prefix of finished shards (0, 1, ... without a gap)
counts towards a quota, so the result does not depend on the order in which shards finish
(Ray) or on which of them an earlier run left. Executors: :class:`LocalExecutor` (in-process,
one at a time) and :class:`RayExecutor` (Ray core tasks of one CPU, on a local or a joined
cluster).

Symbols: E = episodes of a shard.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from core.cluster import start_ray
from core.files import file_sha256, write_json, write_npz

logger = logging.getLogger(__name__)

MANIFEST_FORMAT = 1

Work = Callable[[Any], dict[str, np.ndarray]]


class ShardKey(Protocol):
    """What the store and the executors need to know of a shard (see the module docstring)."""

    @property
    def name(self) -> str:
        """File stem, unique within the store."""

    @property
    def split(self) -> str:
        """The split the shard belongs to."""

    @property
    def index(self) -> int:
        """Position of the shard within its split (0, 1, ...)."""

    @property
    def first_seed(self) -> int:
        """Seed of the shard's first episode."""

    @property
    def count(self) -> int:
        """Episodes in the shard."""


class ShardStore:
    """A folder of shard files and their ``manifest.json`` (resume rules: module docstring).

    Args:
        folder: created if missing; leftover temp files in it are removed.
        settings: the settings hash every entry must match.

    Attributes:
        reused: shards that :func:`fill_quotas` loaded instead of simulating.
        generated: shards written by :meth:`save`.
    """

    def __init__(self, folder: Path, settings: str):
        self.folder, self.settings = folder, settings
        folder.mkdir(parents=True, exist_ok=True)
        for tmp in folder.glob(".*.tmp-*"):
            logger.warning("removing the partial file %s of an interrupted run", tmp)
            tmp.unlink()
        path = folder / "manifest.json"
        try:
            self.entries = json.loads(path.read_text())["shards"] if path.exists() else {}
        except (json.JSONDecodeError, KeyError, TypeError):
            logger.warning("%s is unreadable; checking every shard again", path)
            self.entries = {}
        self.reused = self.generated = 0

    def valid(self, spec: ShardKey) -> bool:
        """Whether the shard of ``spec`` is on disk, complete and made with these settings."""
        path, entry = self.folder / f"{spec.name}.npz", self.entries.get(spec.name)
        if not path.exists():
            return False
        if entry is None:
            logger.warning("shard %s is partial (no manifest entry); regenerating it", path.name)
            return False
        wanted = {"settings": self.settings, "first_seed": spec.first_seed, "count": spec.count}
        if any(entry.get(k) != v for k, v in wanted.items()):
            logger.warning("shard %s is stale (other settings); regenerating it", path.name)
            return False
        if file_sha256(path) != entry.get("sha256"):
            logger.warning("shard %s is corrupt (sha256 mismatch); regenerating it", path.name)
            return False
        return True

    def load(self, spec: ShardKey) -> dict[str, np.ndarray]:
        """The arrays of a valid shard."""
        with np.load(self.folder / f"{spec.name}.npz", allow_pickle=False) as f:
            return {k: f[k] for k in f.files}

    def save(self, spec: ShardKey, arrays: dict[str, np.ndarray]) -> None:
        """Write a shard atomically, then its manifest entry."""
        path = self.folder / f"{spec.name}.npz"
        self.entries.pop(spec.name, None)
        write_npz(path, arrays)
        self.entries[spec.name] = {
            "settings": self.settings,
            "first_seed": spec.first_seed,
            "count": spec.count,
            "sha256": file_sha256(path),
            "seconds": float(arrays["seconds"]),
        }
        write_json(
            self.folder / "manifest.json", {"format": MANIFEST_FORMAT, "shards": self.entries}
        )
        self.generated += 1


# --- executors -----------------------------------------------------------------------------
class Executor(Protocol):
    """Runs ``work`` on submitted shards; ``capacity`` of them may be in flight."""

    capacity: int

    def submit(self, spec: ShardKey) -> None:
        """Start (or queue) one shard."""

    def inflight(self, split: str | None = None) -> int:
        """Shards submitted and not yet returned (of ``split``, or of all)."""

    def next_done(self) -> tuple[ShardKey, dict[str, np.ndarray]]:
        """Wait for a shard to finish; its spec and arrays."""

    def drop(self, split: str) -> None:
        """Forget (cancel) the shards of ``split`` that are in flight."""

    def close(self) -> None:
        """Cancel what is in flight and release the workers."""


class LocalExecutor:
    """Runs shards one after another in this process (``next_done`` does the work)."""

    capacity = 1

    def __init__(self, work: Work):
        self.work = work
        self.queue: list[ShardKey] = []

    def submit(self, spec: ShardKey) -> None:
        """Queue one shard."""
        self.queue.append(spec)

    def inflight(self, split: str | None = None) -> int:
        """Queued shards (of ``split``, or of all)."""
        return sum(split is None or s.split == split for s in self.queue)

    def next_done(self) -> tuple[ShardKey, dict[str, np.ndarray]]:
        """Run the oldest queued shard."""
        spec = self.queue.pop(0)
        return spec, self.work(spec)

    def drop(self, split: str) -> None:
        """Unqueue the shards of ``split``."""
        self.queue = [s for s in self.queue if s.split != split]

    def close(self) -> None:
        """Unqueue everything."""
        self.queue.clear()


def _single_threaded(work: Work, spec: ShardKey) -> dict[str, np.ndarray]:
    """Ray task body: one torch thread (if torch is there), then ``work(spec)``."""
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency of the project
        pass
    else:
        torch.set_num_threads(1)
    return work(spec)


class RayExecutor:
    """Runs shards as Ray core tasks (one CPU each, one retry) on a local or a joined cluster.

    Args:
        work: module-level function of a shard (pickled by reference to the workers).
        workers: CPUs of the local cluster started here (ignored with ``address``).
        address: join this cluster instead (``ray start --head``); None starts a local one,
            unless Ray is initialised already, which is then used and left running.
    """

    def __init__(self, work: Work, workers: int, address: str | None):
        self.started = start_ray(workers, address)
        import ray

        self.ray, self.work = ray, work
        cpus = int(ray.cluster_resources().get("CPU", workers))
        self.capacity = 2 * max(1, cpus if address else workers)
        self.task = ray.remote(num_cpus=1, max_retries=1)(_single_threaded)
        self.refs: dict[Any, ShardKey] = {}

    def submit(self, spec: ShardKey) -> None:
        """Start one shard as a task."""
        self.refs[self.task.remote(self.work, spec)] = spec

    def inflight(self, split: str | None = None) -> int:
        """Running tasks (of ``split``, or of all)."""
        return sum(split is None or s.split == split for s in self.refs.values())

    def next_done(self) -> tuple[ShardKey, dict[str, np.ndarray]]:
        """Wait for any task to finish."""
        (ref,), _ = self.ray.wait(list(self.refs), num_returns=1)
        spec = self.refs.pop(ref)
        return spec, self.ray.get(ref)

    def drop(self, split: str) -> None:
        """Cancel the tasks of ``split``."""
        for ref, spec in list(self.refs.items()):
            if spec.split == split:
                self.ray.cancel(ref, force=True)
                del self.refs[ref]

    def close(self) -> None:
        """Cancel every task; shut Ray down if this executor started it."""
        for ref in self.refs:
            self.ray.cancel(ref, force=True)
        self.refs.clear()
        if self.started:
            self.ray.shutdown()


# --- quotas --------------------------------------------------------------------------------
@dataclass
class SplitQuota:
    """Progress of one split towards its quota.

    Attributes:
        name: the split.
        quota: sequences wanted.
        cap: episodes that may be simulated at most.
        done: finished shards, ``index -> yields [E]`` (``>= 0``: the episode gives a sequence).
        next_index: the next shard to submit.
        seconds: compute time summed over the finished shards.
    """

    name: str
    quota: int
    cap: int
    done: dict[int, np.ndarray] = field(default_factory=dict)
    next_index: int = 0
    seconds: float = 0.0

    def prefix(self) -> tuple[int, int, int]:
        """(shards, episodes, sequences) of the contiguous finished prefix."""
        k = episodes = windows = 0
        while k in self.done:
            episodes += len(self.done[k])
            windows += int((self.done[k] >= 0).sum())
            k += 1
        return k, episodes, windows

    def filled(self) -> bool:
        """Whether the finished prefix holds the quota."""
        return self.prefix()[2] >= self.quota

    def measured(self) -> tuple[int, int]:
        """(episodes, sequences) over all finished shards."""
        eps = sum(len(w) for w in self.done.values())
        return eps, int(sum((w >= 0).sum() for w in self.done.values()))


def _want_more(st: SplitQuota, inflight: int, shard_episodes: int, filtered: bool) -> bool:
    if st.filled() or st.next_index * shard_episodes >= st.cap:
        return False
    if not filtered:
        return st.next_index * shard_episodes < st.quota
    eps, wins = st.measured()
    rate = wins / eps if eps else 1.0  # optimistic until the first shard is in
    expected = st.measured()[1] + rate * inflight * shard_episodes
    return expected < st.quota


def fill_quotas(
    quotas: dict[str, SplitQuota],
    store: ShardStore,
    executor: Executor,
    make_spec: Callable[[str, int], ShardKey],
    yields: Callable[[dict[str, np.ndarray]], np.ndarray],
    *,
    shard_episodes: int,
    filtered: bool,
    on_shard: Callable[[ShardKey], None] | None = None,
    check: Callable[[SplitQuota], None] | None = None,
) -> None:
    """Run and store shards until every quota is filled or its cap is spent (module docstring).

    Args:
        quotas: the splits' progress, updated in place.
        store: where shards are reused from and saved to.
        executor: runs the shards that are not in the store.
        make_spec: ``(split, index) -> shard key``.
        yields: ``arrays -> [E]`` per episode, ``>= 0`` where it gives a sequence.
        shard_episodes: episodes per (full) shard.
        filtered: whether episodes may yield nothing (then the measured yield decides how many
            shards to submit), else each episode yields exactly one sequence.
        on_shard: called after each finished shard has been counted (progress).
        check: called after each finished shard of a filtered split that is not yet filled;
            may raise to stop early (an unfillable quota).

    Returns:
        None; a split that is not ``filled()`` afterwards ran into its cap.
    """

    def record(spec: ShardKey, arrays: dict[str, np.ndarray]) -> None:
        st = quotas[spec.split]
        st.done[spec.index] = yields(arrays)
        st.seconds += float(arrays["seconds"])
        if on_shard is not None:
            on_shard(spec)
        if st.filled():
            executor.drop(spec.split)
        elif filtered and check is not None:
            check(st)

    while True:
        submitted = True
        while submitted and executor.inflight() < executor.capacity:
            submitted = False
            for st in sorted(quotas.values(), key=lambda s: s.measured()[1] / s.quota):
                if _want_more(st, executor.inflight(st.name), shard_episodes, filtered):
                    spec = make_spec(st.name, st.next_index)
                    st.next_index += 1
                    submitted = True
                    if store.valid(spec):
                        store.reused += 1
                        record(spec, store.load(spec))
                    else:
                        executor.submit(spec)
                    break
        if executor.inflight() == 0:
            break
        spec, arrays = executor.next_done()
        if quotas[spec.split].filled():
            continue  # a late shard of a split that is already full
        store.save(spec, arrays)
        record(spec, arrays)


__all__ = [
    "Executor",
    "LocalExecutor",
    "RayExecutor",
    "ShardKey",
    "ShardStore",
    "SplitQuota",
    "fill_quotas",
]
