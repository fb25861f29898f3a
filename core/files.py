"""Files that are never seen half-written, and the hashes that identify files and settings.

Every writer of the toolkit goes through :func:`atomic_write`: the content goes into a temporary
file ``.<name>.tmp-<random>`` beside the target, is flushed and fsynced, and is renamed over the
target in one step, so a reader (or a rerun after Ctrl-C) sees the old file or the new one,
never a part. Folders are published the same way with :func:`publish_folder`.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = [
    "TMP_MARK",
    "atomic_write",
    "file_sha256",
    "publish_folder",
    "read_json",
    "settings_hash",
    "write_json",
    "write_npz",
    "write_torch",
]

TMP_MARK = ".tmp-"
"""Part of every temporary file's name: ``.<name>.tmp-<random>`` (``glob(".*.tmp-*")``)."""


def atomic_write(path: str | Path, write: Callable[[Path], None], *, mode: int = 0o644) -> Path:
    """Writes ``path`` through ``write(tmp)`` into a temporary file beside it, then renames it.

    Args:
        path: the target file; its folder is created if missing.
        write: called with the temporary path; writes the whole content there.
        mode: permission bits of the result (results are shared on clusters).

    Returns:
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}{TMP_MARK}")
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_json(path: str | Path, value: Any, *, indent: int | None = 2) -> Path:
    """Writes ``value`` as JSON atomically (see :func:`atomic_write`)."""
    text = json.dumps(value, indent=indent)
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def write_npz(path: str | Path, arrays: dict[str, Any]) -> Path:
    """Writes ``arrays`` as an uncompressed ``.npz`` atomically (see :func:`atomic_write`)."""
    import numpy as np

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:  # a handle: np.savez would append ".npz" to a name
            np.savez(handle, **arrays)

    return atomic_write(path, write)


def write_torch(path: str | Path, payload: Any) -> Path:
    """Writes ``torch.save(payload)`` atomically (see :func:`atomic_write`).

    The payload goes through an open file handle: given a file name, ``torch.save`` records the
    temporary name as the archive's internal prefix, so the same payload would give other
    bytes each time. torch is imported here, not with this module.
    """
    import torch

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            torch.save(payload, handle)

    return atomic_write(path, write)


def read_json(path: str | Path) -> dict[str, Any] | None:
    """The JSON object in ``path``, or None if it is missing, unreadable or not an object."""
    try:
        value = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return value if isinstance(value, dict) else None


def publish_folder(work: str | Path, final: str | Path, *, trash: str | Path | None = None) -> None:
    """Moves the finished folder ``work`` to ``final`` (same file system), replacing it.

    An existing ``final`` is renamed aside first and removed after the move, so ``final`` is
    always either the old folder or the new one.

    Args:
        work: the complete folder.
        final: where it goes.
        trash: where the old ``final`` is put until it is removed (a crash in between leaves
            it there); default ``.<name>.old-<pid>`` beside ``final``.
    """
    import shutil

    work, final = Path(work), Path(final)
    old = None
    if final.exists():
        old = Path(trash) if trash else final.with_name(f".{final.name}.old-{os.getpid()}")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
    os.replace(work, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def settings_hash(value: Any, *, compact: bool = True) -> str:
    """Short (16 hex digits) SHA-256 of a JSON-able value with its keys sorted.

    Args:
        value: the settings; values JSON cannot encode are written with ``str``.
        compact: no spaces after separators (sweep cells); ``False`` keeps ``json.dumps``'
            default separators, the form dataset spec hashes were first written with.
    """
    separators = (",", ":") if compact else None
    text = json.dumps(value, sort_keys=True, separators=separators, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
