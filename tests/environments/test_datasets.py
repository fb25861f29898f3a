import json

import numpy as np
import pytest
import torch

from environments.datasets import (
    DatasetError,
    GenerateConfig,
    generate_dataset,
    generate_split,
    load_dataset,
    load_split,
    rrc_actions,
)


@pytest.mark.parametrize("policy", ["time", "random"])
def test_rrc_splits_are_balanced_50_50(policy):
    cfg = GenerateConfig(task="rrc", policy=policy, sizes=(1000, 10, 10))
    a = generate_split(cfg, 1000, seed=1)
    frac = a["controlled"][:, -1].mean()
    assert abs(frac - 0.5) <= 0.02
    # control, once on, stays on
    c = a["controlled"]
    assert not (c[:, :-1] & ~c[:, 1:]).any()
    # the robot moves only while controlled
    robot_moved = np.abs(np.diff(a["obs"][:, :, 2:], axis=1)).max(-1) > 0
    assert not (robot_moved & ~c[:, 1:]).any()


def test_d_time_action_magnitude_grows_linearly_with_t():
    acts = rrc_actions("time", 500, 50, torch.Generator().manual_seed(0)).numpy()
    mag = np.linalg.norm(acts, axis=-1)  # [C, T]
    np.testing.assert_allclose(
        mag, np.broadcast_to(np.linspace(0.0001, 1, 50), mag.shape), rtol=1e-5, atol=1e-6
    )
    rnd = rrc_actions("random", 500, 50, torch.Generator().manual_seed(0)).numpy()
    slope = np.polyfit(np.arange(50), np.linalg.norm(rnd, axis=-1).mean(0), 1)[0]
    assert abs(slope) < 2e-3  # D_random: no trend
    assert rnd.min() >= -1 and rnd.max() <= 1


def test_shepherd_split_lever_75_caught_25():
    cfg = GenerateConfig(task="shepherd", sizes=(800, 10, 10))
    a = generate_split(cfg, 800, seed=2)
    assert abs(a["gate_open"][:, -1].mean() - 0.75) <= 0.02
    assert abs(a["caught"][:, -1].mean() - 0.25) <= 0.02
    assert not (a["caught"][:, -1] & ~a["gate_open"][:, -1]).any()
    # masked exactly where the sheep is not visible
    masked = (a["obs"][:, :, 2] == 0.0) & (a["obs"][:, :, 3] == 1.5)
    np.testing.assert_array_equal(masked, ~a["visible"])


def test_generate_writes_complete_dataset_and_loads(tmp_path):
    cfg = GenerateConfig(task="rrc", policy="time", sizes=(40, 20, 20), seed=5)
    calls = []
    out = generate_dataset(cfg, tmp_path / "d", progress=lambda n, total: calls.append((n, total)))
    meta, splits = load_dataset(out)
    assert meta["task"] == "rrc" and meta["policy"] == "time" and meta["seed"] == 5
    assert meta["sizes"] == {"train": 40, "val": 20, "test": 20} and meta["spec_hash"]
    assert splits["val"]["obs"].shape == (20, 51, 4) and splits["val"]["actions"].shape == (
        20,
        50,
        2,
    )
    assert calls[-1] == (80, 80)
    again = generate_dataset(cfg, tmp_path / "d2")
    np.testing.assert_array_equal(load_split(again, "train")["obs"], splits["train"]["obs"])
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_interrupted_generation_leaves_nothing_that_looks_complete(tmp_path):
    cfg = GenerateConfig(task="rrc", sizes=(40, 20, 20))

    def boom(n, total):
        if n >= 40:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate_dataset(cfg, tmp_path / "d", progress=boom)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(DatasetError, match="meta.json is missing"):
        load_dataset(tmp_path / "d")


@pytest.mark.parametrize("sizes", [(0, 10, 10), (10, 10), (10, -1, 10), (1.5, 10, 10)])
def test_invalid_sizes_fail_before_writing(sizes, tmp_path):
    with pytest.raises(ValueError, match="sizes"):
        GenerateConfig(task="rrc", sizes=sizes)


def test_unwritable_or_foreign_output_fails_before_work(tmp_path):
    (tmp_path / "file").write_text("x")
    cfg = GenerateConfig(task="rrc", sizes=(4, 4, 4))
    with pytest.raises(DatasetError, match="not a folder"):
        generate_dataset(cfg, tmp_path / "file")
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="not empty"):
        generate_dataset(cfg, tmp_path / "busy")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        import os

        if os.access(ro, os.W_OK):  # root ignores permissions: simulate via a read-only mount point
            pytest.skip("running as root: permission bits are not enforced")
        with pytest.raises(DatasetError, match="not writable"):
            generate_dataset(cfg, ro / "d")
    finally:
        ro.chmod(0o700)


def test_unwritable_output_under_root(tmp_path, monkeypatch):
    import os

    real = os.access
    monkeypatch.setattr(
        os, "access", lambda p, m: False if str(p).startswith(str(tmp_path)) else real(p, m)
    )
    with pytest.raises(DatasetError, match="not writable"):
        generate_dataset(GenerateConfig(task="rrc", sizes=(4, 4, 4)), tmp_path / "x" / "d")
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(
    "field,value,msg",
    [
        (
            "obs",
            lambda a: np.where(np.arange(a.size).reshape(a.shape) == 3, np.nan, a).astype(
                np.float32
            ),
            "NaN",
        ),
        ("obs", lambda a: a[..., :4], r"\[S, T, 7\]"),
        ("obs", lambda a: a.astype(np.float64), "float32"),
        ("actions", lambda a: a[:, :-2], "match obs"),
        ("caught", lambda a: a.astype(np.int8), "bool"),
    ],
)
def test_loading_malformed_split_names_file_and_field(tmp_path, field, value, msg):
    cfg = GenerateConfig(task="shepherd", sizes=(4, 4, 4))
    out = generate_dataset(cfg, tmp_path / "d")
    arrays = dict(np.load(out / "val.npz"))
    arrays[field] = value(arrays[field])
    np.savez(out / "val.npz", **arrays)
    with pytest.raises(DatasetError, match=rf"val\.npz: field '{field}' .*{msg}"):
        load_split(out, "val")


def test_loading_garbage_and_bad_meta(tmp_path):
    out = generate_dataset(GenerateConfig(task="rrc", sizes=(4, 4, 4)), tmp_path / "d")
    (out / "test.npz").write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match="test.npz: not a readable"):
        load_split(out, "test")
    meta = json.loads((out / "meta.json").read_text())
    meta["task"] = "chess"
    (out / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="field 'task'"):
        load_split(out, "train")
