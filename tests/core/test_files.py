"""core.files at its call sites: the hashes stay the ones written before it existed, files whole."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from core import files

ROOT = Path(__file__).resolve().parents[2]


class _Fixed:
    """A data policy known only by its fingerprint."""

    fingerprint = "test-fixed-v1"

    def __call__(self, state, goal):
        return np.zeros((len(state), 4))


def test_settings_hashes_are_pinned(monkeypatch):
    """Values computed by each module's own hash code before they shared core.files."""
    from environments import fetch_data as fd
    from environments.datasets import GenerateConfig, spec_hash
    from jobs.grid import settings_hash

    value = {"b": [1, 2.5, None], "a": "x", "t": (1, 2), "p": Path("/x")}
    assert settings_hash(value) == "3b946447305a18f7"  # sweep cells: compact separators
    assert spec_hash(GenerateConfig(task="rrc")) == "3d3121592f64a72b"  # datasets: json default
    assert spec_hash(GenerateConfig(task="rrc", policy="random")) == "fc51392e43a1bf05"
    assert spec_hash(GenerateConfig(task="shepherd")) == "a95e5d2193f7bcb4"
    assert spec_hash(GenerateConfig(task="shepherd", action_beta=3.0)) == "76d5fd9c20911865"
    monkeypatch.setattr(fd, "_versions", lambda: {"mujoco": "1", "numpy": "2"})
    for dataset, shards, whole in (
        ("grasp", "b4cdb7bd6b41214a", "4b6bf23a6ef89f6d"),
        ("diverse", None, "916cb97148c728e3"),
    ):
        config = fd.FetchDataConfig(dataset=dataset, sources=(fd.PolicySource("test", _Fixed()),),
                                    sizes=(3, 2, 2), shard_episodes=3)  # fmt: skip
        settings, _ = fd._shard_settings(config)
        assert shards is None or settings == shards
        assert fd._dataset_hash(config, settings) == whole


def test_compact_flag_changes_the_hash():
    assert files.settings_hash({"a": 1}) != files.settings_hash({"a": 1}, compact=False)


def test_atomic_write_leaves_the_old_file_on_error(tmp_path):
    target = tmp_path / "sub" / "x.npz"
    files.write_npz(target, {"a": np.arange(3)})
    with np.load(target) as f:
        assert f["a"].tolist() == [0, 1, 2]

    def broken(tmp: Path) -> None:
        tmp.write_bytes(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        files.atomic_write(target, broken)
    assert sorted(p.name for p in target.parent.iterdir()) == ["x.npz"]
    assert target.stat().st_mode & 0o777 == 0o644


def test_write_json_keeps_the_old_content_when_a_later_write_fails(tmp_path):
    target = tmp_path / "x.json"
    files.write_json(target, {"a": 1})

    def broken(tmp):
        tmp.write_text("half")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        files.atomic_write(target, broken)
    assert json.loads(target.read_text()) == {"a": 1} and len(list(tmp_path.iterdir())) == 1


def test_write_torch_gives_the_same_bytes_for_the_same_payload(tmp_path):
    import torch

    payload = {"w": torch.arange(4.0), "name": "x"}
    a = files.write_torch(tmp_path / "a.pt", payload)
    b = files.write_torch(tmp_path / "b.pt", payload)
    assert a.read_bytes() == b.read_bytes()  # no temporary name inside the archive
    assert torch.load(a, weights_only=True)["w"].tolist() == [0.0, 1.0, 2.0, 3.0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.pt", "b.pt"]


@pytest.mark.parametrize(
    ("module", "heavy"),
    [
        ("world_models.train", "gymnasium"),
        ("world_models.checkpoint", "gymnasium"),
        ("jobs.cell", "gymnasium"),
        ("core.noise", "torch"),
        ("core.locks", "numpy"),
        ("core.cluster", "ray"),
    ],
)
def test_imports_stay_light(module, heavy):
    code = f"import sys, {module}; assert {heavy!r} not in sys.modules, sorted(sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            cwd=ROOT)  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
