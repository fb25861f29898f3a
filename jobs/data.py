"""Reading dataset folders for the jobs: one split as ``SequenceData``, checked against a world.

The training, evaluation and sweep-cell jobs all read their data through
:func:`load_sequences`, so that a dataset made for another world is refused the same way
everywhere.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["first", "load_sequences"]


def load_sequences(
    folder: str | Path, split: str, world: str, size: int | None = None
) -> tuple[Any, dict[str, Any]]:
    """One split of a dataset folder as ``SequenceData``, and the folder's ``meta.json``.

    Args:
        folder: a dataset folder (``gatelord generate --out``).
        split: ``"train"``, ``"val"`` or ``"test"``.
        world: the world the data must be for (``meta.json``'s ``task``).
        size: keep only the first ``size`` sequences (None or 0: all).

    Raises:
        ValueError: for a dataset of another world (naming both), or a malformed folder.
    """
    from environments.datasets import load_meta, load_split
    from world_models.data import SequenceData

    meta = load_meta(folder)
    if meta["task"] != world:
        raise ValueError(f"dataset {folder} is for task {meta['task']!r}, not {world!r}")
    data = SequenceData.from_arrays(load_split(folder, split, meta))
    return first(data, size), meta


def first(data: Any, size: int | None) -> Any:
    """The first ``size`` sequences of ``data`` (None or 0: all of it; None data stays None)."""
    return data if not size or data is None else data.subset(slice(0, size))
