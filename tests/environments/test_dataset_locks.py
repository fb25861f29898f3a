"""One writer per dataset folder: a second generation is refused while the first finishes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from core.locks import FolderLock, FolderLocked, lock_path
from environments.datasets import GenerateConfig, generate_dataset, load_dataset

ROOT = Path(__file__).resolve().parents[2]

# generates a tiny RRC dataset into argv[1]; after the first progress call it says so and
# waits for a line on stdin, so the test can try a second writer meanwhile
_GENERATE = """
import sys
from environments.datasets import GenerateConfig, generate_dataset
said = []
def progress(done, total):
    if not said:
        said.append(1)
        print("generating", flush=True)
        sys.stdin.readline()
generate_dataset(GenerateConfig(task="rrc", sizes=(8, 4, 4), seed=0), sys.argv[1], progress)
print("done", flush=True)
"""


def test_second_generate_is_refused_while_the_first_finishes(tmp_path):
    out = tmp_path / "rrc"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    first = subprocess.Popen(
        [sys.executable, "-c", _GENERATE, str(out)], stdin=subprocess.PIPE,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env,
    )  # fmt: skip
    try:
        assert first.stdout.readline().strip() == "generating", first.stderr.read()
        with pytest.raises(FolderLocked) as info:
            generate_dataset(GenerateConfig(task="rrc", sizes=(8, 4, 4), seed=1), out)
        message = str(info.value)
        assert "\n" not in message and f"pid {first.pid}" in message
        assert "gatelord generate --task rrc" in message and info.value.exit_code == 2
        first.stdin.write("go\n")
        first.stdin.flush()
        assert first.stdout.readline().strip() == "done"
        assert first.wait(timeout=60) == 0, first.stderr.read()
    finally:
        first.kill()
    meta, splits = load_dataset(out)
    assert meta["seed"] == 0 and splits["train"]["obs"].shape[0] == 8  # the first one, whole
    assert not lock_path(out, sibling=True).exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rrc"]  # no partial folder left


_HOLD = """
import sys
from core.locks import FolderLock
with FolderLock(sys.argv[1], "another generator", sibling=True):
    print("held", flush=True)
    sys.stdin.read()
"""


class _Idle:
    fingerprint = "test-idle-v1"

    def __call__(self, state, goal):
        return np.zeros((len(state), 4))


def _billiard(out: Path) -> None:
    from environments import billiard_data as bd

    bd.generate_billiard_dataset(bd.BilliardDataConfig(sizes=(4, 4, 4), threads=1), out)


def _fetch(out: Path) -> None:
    from environments import fetch_data as fd

    config = fd.FetchDataConfig(dataset="diverse", sources=(fd.PolicySource("idle", _Idle()),),
                                sizes=(3, 2, 2), shard_episodes=3)  # fmt: skip
    fd.generate_fetch_dataset(config, out)


@pytest.mark.parametrize("generate", [_billiard, _fetch], ids=["billiard", "fetch"])
def test_billiard_and_fetch_generation_take_the_lock(tmp_path, generate):
    out = tmp_path / "data"
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD, str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(FolderLocked, match=f"another generator \\(pid {holder.pid} "):
            generate(out)
        assert not (out / "meta.json").exists()
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    with FolderLock(out, "free again", sibling=True):
        pass
