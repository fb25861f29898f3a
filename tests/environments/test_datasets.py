import json

import numpy as np
import pytest
import torch

from environments import shepherd as shp
from environments.datasets import (
    SHEPHERD_PARTS,
    DatasetError,
    GenerateConfig,
    ReleasedPolicy,
    generate_dataset,
    generate_rrc,
    generate_shepherd,
    generate_split,
    load_dataset,
    load_split,
    rrc_actions,
    sample_shepherd_released_initial,
    shepherd_part_accepted,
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


def test_shepherd_first_version_split_lever_75_caught_25():
    cfg = GenerateConfig(task="shepherd", policy="random", sizes=(800, 10, 10))
    a = generate_split(cfg, 800, seed=2)
    assert abs(a["gate_open"][:, -1].mean() - 0.75) <= 0.02
    assert abs(a["caught"][:, -1].mean() - 0.25) <= 0.02
    assert not (a["caught"][:, -1] & ~a["gate_open"][:, -1]).any()
    # masked exactly where the sheep is not visible
    masked = (a["obs"][:, :, 2] == 0.0) & (a["obs"][:, :, 3] == 1.5)
    np.testing.assert_array_equal(masked, ~a["visible"])


def test_shepherd_default_is_the_released_generator():
    assert GenerateConfig(task="shepherd").policy == "released"
    assert GenerateConfig(task="rrc").policy == "time"
    with pytest.raises(ValueError, match="'released', 'random'.*got 'time'"):
        GenerateConfig(task="shepherd", policy="time")


def test_shepherd_released_split_four_parts_cage_carried_at_start():
    a = generate_split(GenerateConfig(task="shepherd", sizes=(800, 10, 10)), 800, seed=2)
    gate, caught, carried = a["gate_open"], a["caught"], a["cage_carried"]
    # every sequence starts with the cage carried, within 0.05 of the agent (arena units)
    assert carried[:, 0].all()
    obs0 = a["obs"][:, 0]
    dx = np.abs(obs0[:, 4] - obs0[:, 0]) * 2.0  # observation x = (x - 1) / 2
    dy = np.abs(obs0[:, 5] - obs0[:, 1])
    assert dx.max() <= 0.05 + 1e-6 and dy.max() <= 0.05 + 1e-6
    assert dx.max() > 0.04  # the offset is drawn, not zero
    # four equal parts: gate never opened (1/4); gate opened between step 30 and 70 in the two
    # "open" parts (>= 1/2); sheep caught in (at least) the last part
    assert (~gate[:, -1]).sum() == 200 and gate[:, -1].sum() == 600
    in_window = ~gate[:, 30] & gate[:, 70]
    assert in_window.sum() >= 400
    assert (in_window & ~caught[:, -1]).sum() >= 200
    assert 200 <= caught[:, -1].sum() <= 240
    assert not (caught[:, -1] & ~gate[:, -1]).any()
    # the grasp comes in phases: the cage is dropped and carried again within sequences
    assert (carried[:, :-1] & ~carried[:, 1:]).any(axis=1).all()  # every sequence drops it
    masked = (a["obs"][:, :, 2] == 0.0) & (a["obs"][:, :, 3] == 1.5)
    np.testing.assert_array_equal(masked, ~a["visible"])


def test_shepherd_part_acceptance_rules_on_hand_made_events():
    t = 100  # 101 states
    gate = torch.zeros(5, t + 1, dtype=torch.bool)
    gate[1, 31:] = True  # opened at step 31: in the window
    gate[2, 30:] = True  # open at step 30 already: not in the window
    gate[3, 70:] = True  # open exactly at 70: in the window
    gate[4, 71:] = True  # opened after 70: not in the window, but opened
    caught = torch.zeros_like(gate)
    caught[3, 90:] = True
    chunk = {"gate_open": gate, "caught": caught}
    acc = {p: shepherd_part_accepted(p, chunk).tolist() for p in SHEPHERD_PARTS}
    assert acc["closed-left"] == [True, False, False, False, False]
    assert acc["open-left"] == [False, True, False, True, False]
    assert acc["open-right"] == [False, True, False, False, False]
    assert acc["caught-right"] == [False, False, False, True, False]


def test_shepherd_released_start_distribution():
    g = torch.Generator().manual_seed(0)
    n = 40000
    right = sample_shepherd_released_initial(n, "right", g)
    left = sample_shepherd_released_initial(n, "left", g)
    (fx0, fx1), (fy0, fy1) = shp.FIELD
    # right: x = 1 + 2u, clipped at 2.95 (2.5%)
    assert right.agent[:, 0].min() >= 1.0 and right.agent[:, 0].max() == fx1
    assert abs((right.agent[:, 0] == fx1).float().mean() - 0.025) < 0.004
    # left: x = -5 + 8u: clipped at -0.95 for u < 0.50625; y = -2 + 2u clipped at -0.95 (52.5%)
    assert abs((left.agent[:, 0] == fx0).float().mean() - 0.50625) < 0.01
    assert abs((left.agent[:, 1] == fy0).float().mean() - 0.525) < 0.01
    assert abs((left.agent[:, 1] == fy1).float().mean() - 0.025) < 0.004
    for s in (left, right):
        assert s.carried.all() and not s.gate_open.any() and not s.caught.any()
        assert (s.cage - s.agent).abs().max() <= 0.05 + 1e-6
        assert s.cage[:, 0].min() >= fx0 and s.cage[:, 1].max() <= fy1
        assert s.speed.min() >= shp.SHEEP_SPEED[0] and s.speed.max() < shp.SHEEP_SPEED[1]


def test_released_grasp_sign_flips_with_probability_0_1():
    n, steps = 20000, 60
    policy = ReleasedPolicy(n, biased=False, g=torch.Generator().manual_seed(1))
    closed = torch.zeros(n, dtype=torch.bool)
    a = torch.stack([policy(closed) for _ in range(steps)], 1)  # [N, T, 3]
    sign = torch.where(a[..., 2] > 0, 1.0, -1.0)
    # a[2] = 0.5 u + 0.5 f: within 0.5 of +-0.5, its sign is f
    assert ((a[..., 2] - 0.5 * sign).abs() <= 0.5).all()
    flips = (sign[:, 1:] != sign[:, :-1]).float().mean()
    assert abs(flips - 0.1) < 0.004
    assert abs((sign[:, 0] > 0).float().mean() - 0.9) < 0.01  # f starts at +1, may flip first
    assert a[..., :2].abs().max() <= 1.0 and abs(a[..., :2].mean()) < 0.01  # unbiased moves


def test_released_bias_switches_on_with_probability_0_02_until_the_gate_opens():
    n, steps = 20000, 51
    policy = ReleasedPolicy(n, biased=True, g=torch.Generator().manual_seed(2))
    closed = torch.zeros(n, dtype=torch.bool)
    a = torch.stack([policy(closed) for _ in range(steps)], 1)
    # active at step t iff switched on at a step before t: P = 1 - 0.98 ** t; then
    # a_y = 0.5 a_y + 0.5 (mean 0.5) and a_x = 0.5 a_x - 0.5 (mean -0.5)
    for t in (0, 10, 50):
        expected = 0.5 * (1 - 0.98**t)
        assert abs(a[:, t, 1].mean() - expected) < 0.015, t
        assert abs(a[:, t, 0].mean() + expected) < 0.015, t
    # a biased a_y lies in [0, 1]: a_y < 0 only without the bias, 0.5 * 0.98 ** 50 = 0.182
    assert abs((a[:, 50, 1] < 0).float().mean() - 0.5 * 0.98**50) < 0.01
    # once the gate is open, no bias
    opened = torch.ones(n, dtype=torch.bool)
    b = torch.stack([policy(opened) for _ in range(10)], 1)
    assert abs(b[..., :2].mean()) < 0.01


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


def test_released_colored_actions_half_of_the_sequences():
    n, steps = 4000, 50
    g = torch.Generator().manual_seed(3)
    policy = ReleasedPolicy(n, biased=False, g=g, beta=3.0, steps=steps)
    closed = torch.zeros(n, dtype=torch.bool)
    a = torch.stack([policy(closed) for _ in range(steps)], 1)
    colored = policy.colored
    assert abs(colored.float().mean() - 0.5) < 0.03
    assert a.abs().max() <= 1.0
    # colored sequences are smooth (beta 3: neighbours nearly equal), the released ones not
    step = (a[:, 1:, :2] - a[:, :-1, :2]).abs().mean(dim=(1, 2))
    assert step[colored].mean() < 0.1 < 0.5 < step[~colored].mean()
    # the colored grasp keeps its sign for long stretches: dropped at once in about half the
    # sequences, carried for a long time in the others
    assert abs((a[colored, 0, 2] < 0).float().mean() - 0.5) < 0.05
    flips = (a[colored, 1:, 2].sign() != a[colored, :-1, 2].sign()).float().mean()
    assert flips < 0.08
    # 0.8 x colorednoise's series (marginal variance ~1.4 at beta 3, T 50): 29% saturate at +-1
    assert abs((a[colored, :, :2].abs() == 1.0).float().mean() - 0.29) < 0.03


def test_action_beta_is_checked_and_off_by_default():
    assert GenerateConfig(task="shepherd").action_beta == 0.0
    with pytest.raises(ValueError, match="action_beta must be a finite number >= 0, got -1"):
        GenerateConfig(task="shepherd", action_beta=-1.0)
    with pytest.raises(ValueError, match="Shepherd 'released' policy only, got task 'rrc'"):
        GenerateConfig(task="rrc", action_beta=3.0)
    a = generate_split(GenerateConfig(task="shepherd", sizes=(80, 8, 8)), 80, seed=4)
    b = generate_split(GenerateConfig(task="shepherd", sizes=(80, 8, 8), action_beta=3.0), 80, 4)
    assert b["cage_carried"].mean() > a["cage_carried"].mean()
    assert b["gate_open"][:, -1].mean() == 0.75 and b["cage_carried"][:, 0].all()


@pytest.mark.parametrize(
    ("generate", "config", "kwargs"),
    [
        (generate_rrc, dict(task="rrc", policy="random"), dict(dataset="random")),
        (generate_rrc, dict(task="rrc", policy="time"), dict(dataset=None)),
        (generate_shepherd, dict(task="shepherd", policy="released", chunk=1024, action_beta=3.0),
         dict(dataset=None, chunk=1024, action_beta=3.0)),
    ],
)
def test_registry_generators_write_what_generate_dataset_writes(tmp_path, generate, config,
                                                                 kwargs):
    calls = []
    out = generate(tmp_path / "a", sizes=(8, 4, 4), seed=2, progress=lambda *a: calls.append(a),
                   **kwargs)  # fmt: skip
    ref = generate_dataset(GenerateConfig(sizes=(8, 4, 4), seed=2, **config), tmp_path / "b")
    (meta, splits), (ref_meta, ref_splits) = load_dataset(out), load_dataset(ref)
    assert out == tmp_path / "a" and meta == ref_meta and calls[-1] == (16, 16)
    for split, arrays in ref_splits.items():
        assert splits[split].keys() == arrays.keys()
        for key, value in arrays.items():
            np.testing.assert_array_equal(splits[split][key], value, err_msg=f"{split}.{key}")


def test_registry_generator_defaults_and_unknown_options(tmp_path):
    out = generate_rrc(tmp_path / "d", dataset=None, sizes=(4, 4, 4), seed=0, steps=20)
    meta = json.loads((out / "meta.json").read_text())
    assert (meta["policy"], meta["steps"], meta["events"]) == ("time", 20, ["controlled"])
    with pytest.raises(ValueError, match=r"unknown options \['speed'\]"):
        generate_shepherd(tmp_path / "e", dataset=None, sizes=(4, 4, 4), seed=0, speed=1)
    with pytest.raises(ValueError, match="'released', 'random'.*got 'time'"):
        generate_shepherd(tmp_path / "e", dataset="time", sizes=(4, 4, 4), seed=0)
    assert not (tmp_path / "e").exists()
