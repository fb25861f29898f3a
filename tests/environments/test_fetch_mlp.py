"""The Fetch MLP data policy and its checkpoint file."""

import numpy as np
import pytest
import torch

from environments import fetch_mlp


def test_policy_act_shapes_dtypes_and_bounds():
    pol = fetch_mlp.FetchPolicy(hidden=(16,))
    a = pol.act(np.zeros(25), np.ones(3))
    assert a.shape == (4,) and a.dtype == np.float32
    b = pol.act(np.random.default_rng(0).normal(size=(7, 25)), np.ones((7, 3)))
    assert b.shape == (7, 4) and b.dtype == np.float32
    assert np.all(np.abs(b) <= 1)
    c = pol.act(np.zeros((3, 25)), np.ones(3))  # one goal for a batch
    assert c.shape == (3, 4)
    np.testing.assert_allclose(c[0], a, atol=1e-6)


def test_policy_save_load_round_trip_and_refusals(tmp_path):
    pol = fetch_mlp.FetchPolicy(hidden=(8, 8))
    rng = np.random.default_rng(1)
    pol.set_normalization(rng.normal(size=(20, 25)), rng.normal(size=(20, 3)))
    path = tmp_path / "p.pt"
    fetch_mlp.save_policy(pol, path, {"a": 1, "b": [0.5, "x"]})
    loaded, report = fetch_mlp.load_policy(path)
    assert report == {"a": 1, "b": [0.5, "x"]}
    s, g = rng.normal(size=(5, 25)), rng.normal(size=(5, 3))
    assert np.array_equal(loaded.act(s, g), pol.act(s, g))
    assert list(tmp_path.iterdir()) == [path]  # no temp file left
    assert (path.stat().st_mode & 0o777) == 0o644
    bad = tmp_path / "bad.pt"
    torch.save({"state_dict": {}}, bad)
    with pytest.raises(ValueError, match="bad.pt"):
        fetch_mlp.load_policy(bad)
    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt"):
        fetch_mlp.load_policy(junk)
