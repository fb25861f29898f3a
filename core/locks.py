"""An exclusive lock on an output folder: one writer at a time per sweep, dataset or shard store.

:class:`FolderLock` is a context manager around a lock file: ``FOLDER/.lock`` for a folder that
stays in place while it is written (a sweep folder, a resumable dataset), or the sibling
``.NAME.lock`` for a folder that is written elsewhere and renamed into place when complete
(``sibling=True``: a staged dataset folder). The lock itself is ``flock`` on the open lock
file, so the kernel releases it when the holder exits, however it exits; the file's content
names the holder (pid, host, start time, purpose, command) for the message a second writer
gets, :class:`FolderLocked`.

A lock file that is not locked was left by a process that ended without removing it (killed,
or on a machine that went down): it is taken over, with a warning that names the old holder
and whether that process is gone. The lock file is removed on release; acquisition checks that
the file it locked is still the one at the path, so a release racing with an acquisition never
lets two writers in. On a file system without ``flock`` the lock file is created with
``O_EXCL`` instead and a holder's liveness is judged by its pid (same host only).

Within one process the lock is re-entrant for the thread that holds it (a job that locks its
folder may call another job that locks it too); another thread of the process is refused like
another process.
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["LOCK_NAME", "FolderLock", "FolderLocked", "lock_path"]

logger = logging.getLogger(__name__)

LOCK_NAME = ".lock"
"""Name of the lock file inside a locked folder."""

_NO_FLOCK = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}
_HELD: dict[Path, list[Any]] = {}  # lock file -> [fd, owning thread id, depth]
_HELD_GUARD = threading.Lock()


class FolderLocked(RuntimeError):
    """The folder is locked by another writer; the message is one line naming the holder.

    Attributes:
        exit_code: the command line's exit status for this error (2).
        folder: the locked folder.
        holder: what the lock file says of its holder (``pid``, ``host``, ``started``,
            ``purpose``, ``command``); empty if it could not be read.
    """

    exit_code = 2

    def __init__(self, folder: Path, holder: dict[str, Any]):
        self.folder, self.holder = folder, holder
        if holder:
            who = (
                f"{holder.get('purpose') or 'a writer'} (pid {holder.get('pid')} on "
                f"{holder.get('host')}, started {holder.get('started')})"
            )
        else:
            who = "another process (its lock file is being written or unreadable)"
        super().__init__(f"{folder} is in use by {who}; wait for it to finish or stop it")


def lock_path(folder: str | Path, *, sibling: bool = False) -> Path:
    """The lock file of ``folder``: ``FOLDER/.lock``, or ``.NAME.lock`` beside it."""
    folder = Path(folder).expanduser().resolve()
    return folder.parent / f".{folder.name}.lock" if sibling else folder / LOCK_NAME


def _read_holder(path: Path) -> dict[str, Any]:
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def _pid_alive(pid: Any) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _one_line(text: str, limit: int = 300) -> str:
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


class FolderLock:
    """Exclusive lock on ``folder`` while the ``with`` block runs (module docstring).

    Args:
        folder: the output folder; created (or, with ``sibling``, its parent) if missing.
        purpose: what the holder does, shown to a refused writer (e.g. ``"gatelord sweep"``).
        sibling: lock with ``.NAME.lock`` beside the folder instead of ``FOLDER/.lock`` (for a
            folder that is replaced by a rename when it is complete).

    Raises:
        FolderLocked: on entering, when another process (or thread) holds the lock.
    """

    def __init__(self, folder: str | Path, purpose: str, *, sibling: bool = False):
        self.folder = Path(folder).expanduser().resolve()
        self.purpose = purpose
        self.path = lock_path(self.folder, sibling=sibling)

    def __enter__(self) -> FolderLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def acquire(self) -> None:
        """Takes the lock (re-entrant for the holding thread); see :class:`FolderLocked`."""
        me = threading.get_ident()
        with _HELD_GUARD:
            held = _HELD.get(self.path)
            if held is not None:
                if held[1] != me:
                    raise FolderLocked(self.folder, _read_holder(self.path))
                held[2] += 1
                return
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = self._lock_file()
            _HELD[self.path] = [fd, me, 1]

    def release(self) -> None:
        """Gives the lock up (the outermost release removes the lock file)."""
        with _HELD_GUARD:
            held = _HELD.get(self.path)
            if held is None or held[1] != threading.get_ident():
                return
            held[2] -= 1
            if held[2] > 0:
                return
            del _HELD[self.path]
            try:
                self.path.unlink(missing_ok=True)  # before unlocking: see _lock_file
            finally:
                os.close(held[0])

    def _lock_file(self) -> int:
        """Open, ``flock`` and fill the lock file; the locked descriptor."""
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as err:
                os.close(fd)
                if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise FolderLocked(self.folder, self._holder_when_refused()) from None
                if err.errno in _NO_FLOCK:
                    return self._exclusive_file()
                raise
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # the holder released (and removed) it between our open and flock
                os.close(fd)
                continue
            try:
                self._take_over(fd)
            except BaseException:
                os.close(fd)
                raise
            return fd

    def _exclusive_file(self) -> int:
        """Without ``flock`` (some network file systems): the lock file made with ``O_EXCL``.

        An existing file is the holder's unless it names a process of this host that is gone
        (then it is taken over); liveness of a holder on another host cannot be checked.
        """
        logger.warning("%s: the file system has no flock; locking by pid", self.path)
        for _ in range(100):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                holder = self._holder_when_refused()
                gone = holder.get("host") == socket.gethostname() and not _pid_alive(
                    holder.get("pid")
                )
                if not holder or not gone:
                    raise FolderLocked(self.folder, holder) from None
                logger.warning("taking over the lock %s left by pid %s on %s (started %s), which "
                               "is gone", self.path, holder.get("pid"), holder.get("host"),
                               holder.get("started"))  # fmt: skip
                self.path.unlink(missing_ok=True)
                continue
            self._take_over(fd)
            return fd
        raise FolderLocked(self.folder, _read_holder(self.path))

    def _holder_when_refused(self) -> dict[str, Any]:
        """The holder's record; it may be written just now, so a few short tries."""
        for _ in range(20):
            holder = _read_holder(self.path)
            if holder:
                return holder
            time.sleep(0.01)
        return {}

    def _take_over(self, fd: int) -> None:
        """Warn about a lock file left behind, then write this process's record into it."""
        old = os.read(fd, 1 << 16)
        if old.strip():
            try:
                holder = json.loads(old)
            except ValueError:
                holder = {}
            holder = holder if isinstance(holder, dict) else {}
            here = holder.get("host") == socket.gethostname()
            if here and not _pid_alive(holder.get("pid")):
                state = "which is gone"
            elif here:
                state = "which no longer holds it"
            else:
                state = "on another host, which no longer holds it"
            logger.warning(
                "taking over the lock %s left by pid %s on %s (started %s), %s",
                self.path, holder.get("pid"), holder.get("host"), holder.get("started"), state,
            )  # fmt: skip
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "purpose": self.purpose,
            "command": _one_line(" ".join(sys.argv)),
        }
        data = json.dumps(record).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)
        os.fsync(fd)
