"""The folder lock with real processes: refused while held, released on exit, stale taken over."""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from core.locks import LOCK_NAME, FolderLock, FolderLocked, lock_path

ROOT = Path(__file__).resolve().parents[2]

# holds the lock of argv[1] until stdin closes (or it is killed); prints "held" once it has it
_HOLDER = """
import sys
from core.locks import FolderLock
with FolderLock(sys.argv[1], "test holder", sibling=sys.argv[2] == "1"):
    print("held", flush=True)
    sys.stdin.read()
"""

_TRY = """
import sys
from core.locks import FolderLock, FolderLocked
try:
    with FolderLock(sys.argv[1], "second"):
        print("acquired")
except FolderLocked as err:
    print(err)
    sys.exit(err.exit_code)
"""


def _holder(folder: Path, sibling: bool = False) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", _HOLDER, str(folder), "1" if sibling else "0"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    assert proc.stdout.readline().strip() == "held"
    return proc


def _try(folder: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", _TRY, str(folder)], capture_output=True, text=True, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=60,
    )  # fmt: skip


def test_second_process_is_refused_while_the_first_holds(tmp_path):
    folder = tmp_path / "out"
    first = _holder(folder)
    try:
        refused = _try(folder)
        assert refused.returncode == 2, refused.stderr
        line = refused.stdout.strip()
        assert "\n" not in line
        assert f"pid {first.pid} on {socket.gethostname()}" in line
        assert "test holder" in line and "started 20" in line and str(folder) in line
        with pytest.raises(FolderLocked):  # and this process too
            FolderLock(folder, "third").acquire()
    finally:
        first.stdin.close()
        assert first.wait(timeout=30) == 0
    assert not (folder / LOCK_NAME).exists()  # removed on release
    assert _try(folder).stdout.strip() == "acquired"


def test_a_killed_holder_releases_and_its_file_is_taken_over(tmp_path, caplog):
    folder = tmp_path / "data"
    first = _holder(folder, sibling=True)
    first.send_signal(signal.SIGKILL)
    first.wait(timeout=30)
    path = lock_path(folder, sibling=True)
    assert path == tmp_path / ".data.lock" and json.loads(path.read_text())["pid"] == first.pid
    with caplog.at_level(logging.WARNING, logger="core.locks"):
        with FolderLock(folder, "me", sibling=True):
            assert json.loads(path.read_text())["pid"] == os.getpid()
    assert f"left by pid {first.pid}" in caplog.text and "which is gone" in caplog.text
    assert not path.exists()


def test_stale_file_of_a_dead_pid_is_taken_over(tmp_path, caplog):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    pid = int(dead.stdout)
    folder = tmp_path / "out"
    folder.mkdir()
    record = {"pid": pid, "host": socket.gethostname(), "started": "2020-01-01T00:00:00+0000"}
    (folder / LOCK_NAME).write_text(json.dumps(record))
    with caplog.at_level(logging.WARNING, logger="core.locks"), FolderLock(folder, "me"):
        pass
    assert f"left by pid {pid}" in caplog.text and "which is gone" in caplog.text


def test_released_on_exceptions_and_keyboard_interrupt(tmp_path):
    for error in (ValueError, KeyboardInterrupt):
        with pytest.raises(error), FolderLock(tmp_path, "x"):
            raise error
        assert not (tmp_path / LOCK_NAME).exists()
        assert _try(tmp_path).returncode == 0


def test_reentrant_in_the_holding_thread_only(tmp_path):
    with FolderLock(tmp_path, "outer"):
        with FolderLock(tmp_path, "inner"):
            pass
        assert (tmp_path / LOCK_NAME).exists()  # the outer one still holds it
        errors = []

        def other() -> None:
            try:
                FolderLock(tmp_path, "thread").acquire()
            except FolderLocked as err:
                errors.append(err)

        thread = threading.Thread(target=other)
        thread.start()
        thread.join()
        assert len(errors) == 1 and f"pid {os.getpid()}" in str(errors[0])
        assert _try(tmp_path).returncode == 2
    assert not (tmp_path / LOCK_NAME).exists()


def test_without_flock_the_pid_decides(tmp_path, monkeypatch, caplog):
    import errno

    import core.locks

    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(core.locks.fcntl, "flock", no_flock)
    alive = {"pid": os.getppid(), "host": socket.gethostname(), "started": "x", "purpose": "p"}
    (tmp_path / LOCK_NAME).write_text(json.dumps(alive))
    with pytest.raises(FolderLocked, match=f"pid {os.getppid()} "):
        FolderLock(tmp_path, "me").acquire()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    (tmp_path / LOCK_NAME).write_text(json.dumps({**alive, "pid": int(dead.stdout)}))
    with caplog.at_level(logging.WARNING, logger="core.locks"), FolderLock(tmp_path, "me"):
        assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()
    assert "which is gone" in caplog.text and not (tmp_path / LOCK_NAME).exists()
