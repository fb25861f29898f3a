"""Fetch dataset generator: flags, windows, seeds, shards, Ray, bad input, Minari, CLI."""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest

from environments import fetch_data as fd
from environments import fetch_mlp
from environments.datasets import load_dataset
from environments.fetch import FetchPickAndPlacePOEnv

TABLE_Z = 0.42469  # resting height of the object's centre


class ReachGraspLift:
    """Test data policy: a stateless proportional reach-grasp-lift-carry controller."""

    fingerprint = "test-reach-grasp-lift-v1"

    def __call__(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        grip, obj, rel = state[:, :3], state[:, 3:6], state[:, 6:9]
        width = state[:, 9] + state[:, 10]
        xy = np.hypot(rel[:, 0], rel[:, 1])
        near = (xy < 0.01) & (np.abs(rel[:, 2]) < 0.015)
        held = near & (width > 0.03) & (width < 0.06)
        target = np.where((xy > 0.01)[:, None], obj + [0, 0, 0.05], obj)
        low = obj[:, 2] < TABLE_Z + 0.04
        carry = np.where(low[:, None], obj + [0, 0, 0.05], goal)
        target = np.where(held[:, None], carry, target)
        a = np.zeros((len(state), 4))
        a[:, :3] = np.clip((target - grip) * 20.0, -1, 1)
        closing = near & ~held & (width >= 0.06)
        a[:, :3] = np.where(closing[:, None], 0.0, a[:, :3])
        a[:, 3] = np.where(near, -1.0, 1.0)
        return a


class Idle:
    """Test data policy that never touches the object."""

    fingerprint = "test-idle-v1"

    def __call__(self, state, goal):
        return np.zeros((len(state), 4))


SOURCES = (fd.PolicySource("test", ReachGraspLift()),)


def config(dataset="grasp", **kw) -> fd.FetchDataConfig:
    kw.setdefault("sizes", (3, 2, 2))
    kw.setdefault("shard_episodes", 3)
    return fd.FetchDataConfig(dataset=dataset, sources=kw.pop("sources", SOURCES), **kw)


@pytest.fixture(scope="module")
def env():
    e = FetchPickAndPlacePOEnv()
    yield e
    e.close()


def drive(env, seed, plan):
    """Hand-written episode: per phase (offset from the object's start or None, grip, steps)."""
    obs, info = env.reset(seed=seed)
    obj0 = obs[3:6].copy()
    states, contacts = [info["state"]], [info["contacts"]]
    for offset, grip, steps in plan:
        for _ in range(steps):
            a = np.zeros(4, np.float32)
            if offset is not None:
                a[:3] = np.clip((obj0 + np.asarray(offset) - states[-1][:3]) * 20.0, -1, 1)
            a[3] = grip
            info = env.step(a)[4]
            states.append(info["state"])
            contacts.append(info["contacts"])
    state, contact = np.array(states)[None], np.array(contacts)[None]
    return state[0], fd.episode_flags(state[..., :11], contact)


# --- flags on hand-driven episodes -----------------------------------------------------------
def test_clean_grasp_and_lift(env):
    state, fl = drive(
        env,
        3,
        [((0, 0, 0.06), 1.0, 6), ((0, 0, 0.0), 1.0, 4), (None, -1.0, 4), ((0, 0, 0.1), -1.0, 6)],
    )
    onset = int(np.argmax(fl["finger_contact"][0]))
    assert onset == 12  # fingers close on the cube after 6 + 4 + 2 steps
    np.testing.assert_array_equal(fl["grasped"][0], fl["finger_contact"][0])
    assert fd.first_true(fl["grasped"])[0] == onset
    rise = state[:, 5] - state[0, 5]
    assert rise[onset : onset + 6].max() >= 0.01  # the lift that confirms it
    assert not fl["object_moved"][0, : onset + 1].any() and fl["object_moved"][0, -1]


def test_push_without_grasp(env):
    state, fl = drive(
        env, 3, [((-0.06, 0, 0.06), -1.0, 6), ((-0.06, 0, 0.0), -1.0, 4), ((0.10, 0, 0.0), -1.0, 8)]
    )
    assert np.linalg.norm(state[-1, 3:6] - state[0, 3:6]) > 0.1
    assert fl["object_moved"][0, -1] and not fl["grasped"].any()
    assert (state[:, 5] - state[0, 5]).max() < 0.01
    # the closed fingers touch the cube while pushing: contacts alone would call it a grasp
    assert fl["finger_contact"].any()


def test_touch_without_lift(env):
    state, fl = drive(
        env,
        3,
        [((0, 0, 0.06), 1.0, 6), ((0, 0, 0.0), 1.0, 4), (None, -1.0, 6), (None, 1.0, 3),
         ((0, 0, 0.1), 1.0, 4)],
    )  # fmt: skip
    assert fl["finger_contact"][0].sum() >= 4
    assert not fl["grasped"].any() and not fl["object_moved"].any()


# --- flags on synthetic arrays (thresholds pinned from both sides) ---------------------------
def synthetic(z_rise, lift_at, contact_steps=range(3, 12), steps=20):
    obs = np.zeros((1, steps + 1, 11))
    obs[0, :, 5] = TABLE_Z
    obs[0, lift_at:, 5] += z_rise
    contact = np.zeros((1, steps + 1), bool)
    contact[0, list(contact_steps)] = True
    return obs, contact


def test_lift_threshold_and_window():
    assert fd.contact_grasps(*synthetic(0.0105, 8)).any()
    assert not fd.contact_grasps(*synthetic(0.0095, 8)).any()
    assert fd.contact_grasps(*synthetic(0.02, 8))[0, 3:12].all()  # onset at 3, lift at 3 + 5
    assert not fd.contact_grasps(*synthetic(0.02, 9)).any()  # lift 6 steps after the onset
    assert not fd.contact_grasps(*synthetic(0.02, 8, contact_steps=range(3, 7))).any()


def test_moved_and_geometric_thresholds():
    obs = np.zeros((4, 3, 11))
    obs[0, 1, 3], obs[1, 1, 4], obs[2, 1, 3] = 0.0021, 0.0019, 0.0021
    obs[2, 2, 3] = 0.0  # back at the start: still counted as moved
    moved = fd.object_moved(obs)
    assert moved[0].tolist() == [False, True, True]
    assert not moved[1].any()
    assert moved[2].tolist() == [False, True, True]
    rel = np.array([[0.00049, -0.00049, -0.149], [0.00051, 0, 0], [0, 0.00051, 0], [0, 0, 0.151]])
    obs = np.zeros((4, 1, 11))
    obs[:, 0, 6:9] = rel
    assert fd.geometric_grasps(obs)[:, 0].tolist() == [True, False, False, False]


def test_window_starts():
    grasped = np.zeros((6, 51), bool)
    moved = np.zeros((6, 51), bool)
    for e, t in enumerate([12, 4, 30, 31, 6, 12]):
        grasped[e, t:] = True
    moved[5, 11] = True  # pushed right before the grasp
    seeds = np.arange(6)
    assert fd.window_starts(grasped, moved, seeds, "grasp").tolist() == [7, -1, 25, -1, 1, -1]
    later = fd.window_starts(grasped, moved, seeds, "grasp-later")
    assert later[1] == -1 and later[5] == -1 and later[4] == 0  # t = 6: only k = 6 fits
    for e in (0, 2, 3):
        assert 6 <= [12, 4, 30, 31][e] - later[e] <= 10 and later[e] + 25 <= 50


# --- the fast step -------------------------------------------------------------------------
def test_fast_step_equals_env_step():
    a_env, b_env = FetchPickAndPlacePOEnv(), FetchPickAndPlacePOEnv()
    fast = fd.FastFetchStep(b_env)
    policy = ReachGraspLift()
    rng = np.random.default_rng(0)
    for seed in (1, 2):
        _, info = a_env.reset(seed=seed)
        b_env.reset(seed=seed)
        state = np.empty(25)
        contacts = 0
        for t in range(30):
            act = policy(info["state"][None], info["goal"][None])[0]
            act = np.clip(act + (0.5 * rng.standard_normal(4) if t > 20 else 0), -1.3, 1.3)
            act = act.astype(np.float32)  # also out of range: both clip the same way
            info = a_env.step(act)[4]
            assert fast.step(act, state) == info["contacts"]
            np.testing.assert_array_equal(state, info["state"])
            contacts += info["grasped"]
        assert contacts > 5  # the comparison covered a grasp


# --- generation ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def grasp_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("fetch")
    out = {}
    for name in ("grasp", "grasp-later", "diverse"):
        fd.generate_fetch_dataset(config(name, sizes=(3, 2, 2)), root / name)
        out[name] = load_dataset(root / name)
        out[name][0]["_folder"] = root / name
    return out


def test_grasp_windows(grasp_sets):
    for name, (lo, hi) in (("grasp", (5, 5)), ("grasp-later", (6, 10))):
        meta, splits = grasp_sets[name]
        assert meta["steps"] == 25 and meta["grasp_step"] == [lo, hi]
        for split, data in splits.items():
            assert data["obs"].shape == (meta["sizes"][split], 26, 11)
            assert data["actions"].shape == (meta["sizes"][split], 25, 4)
            first = fd.first_true(data["grasped"])
            assert ((first >= lo) & (first <= hi)).all(), (name, split, first)
            for i, t in enumerate(first):
                assert not data["object_moved"][i, :t].any()
                assert not data["grasped"][i, :t].any()
            # the window's flags are the episode's, and the episode replays exactly
            w = data["window_start"]
            assert (data["first_grasp"] == w + first).all() and (w + 25 <= 50).all()
            np.testing.assert_array_equal(
                data["episode_actions"][np.arange(len(w))[:, None], w[:, None] + np.arange(25)],
                data["actions"],
            )
    data = grasp_sets["grasp"][1]["train"]
    obs = fd.replay(data, 1)
    np.testing.assert_array_equal(obs.astype(np.float32), data["obs"][1])


def test_diverse_and_loading(grasp_sets):
    from world_models.data import SequenceData

    meta, splits = grasp_sets["diverse"]
    assert meta["task"] == "fetch" and meta["steps"] == 50 and meta["events"] == list(fd.EVENTS)
    seq = SequenceData.from_arrays(splits["train"])
    assert seq.obs.shape == (3, 51, 11) and seq.actions.shape == (3, 50, 4)
    assert set(seq.events) == set(fd.EVENTS)  # state, goal and the per-sequence arrays are not
    assert (splits["train"]["window_start"] == 0).all()
    obs = fd.replay(splits["val"], 0)
    np.testing.assert_array_equal(obs.astype(np.float32), splits["val"]["obs"][0])
    stats = meta["statistics"]["train"]
    cats = stats["simulated_episodes"]
    assert set(cats) == {"grasp_lift", "push_slide", "untouched", "other"}
    assert abs(sum(cats.values()) - 1) < 1e-9
    assert stats["source_share"] == {"test": 1.0}
    assert sum(stats["first_grasp_histogram"].values()) == stats["episodes_considered"]
    for key in ("generation_seconds", "episode_seed_ranges", "thresholds", "noise", "versions"):
        assert key in meta
    assert meta["episodes_per_second_per_core"] > 0
    assert "pass_rate" in stats["geometric_vs_contact"]


def test_loader_validates_fetch_fields(grasp_sets, tmp_path):
    from environments.datasets import DatasetError

    src = tmp_path / "v"
    shutil.copytree(grasp_sets["grasp"][0]["_folder"], src)
    with np.load(src / "val.npz") as f:
        arrays = dict(f)
    arrays["window_start"] = arrays["window_start"] + 30  # window beyond the 50-step episode
    np.savez(src / "val.npz", **arrays)
    with pytest.raises(DatasetError, match=r"val.npz: field 'window_start'"):
        load_dataset(src)
    del arrays["seed"]
    np.savez(src / "val.npz", **arrays)
    with pytest.raises(DatasetError, match=r"val.npz: field 'seed' is missing"):
        load_dataset(src)


def test_splits_and_datasets_disjoint(grasp_sets):
    seen = {}
    for name, (meta, splits) in grasp_sets.items():
        for split, data in splits.items():
            lo, hi = meta["episode_seed_ranges"][split]
            assert ((data["seed"] >= lo) & (data["seed"] <= hi)).all()
            for other, seeds in seen.items():
                assert not set(seeds) & set(data["seed"].tolist()), (name, split, other)
            seen[(name, split)] = data["seed"].tolist()
    assert fd.episode_seed(0, "grasp", "val", 0) == 4 * fd.SEED_BLOCK
    assert fd.episode_seed(1, "diverse", "train", 5) == 9 * fd.SEED_BLOCK + 5


def test_geometric_criterion(tmp_path):
    fd.generate_fetch_dataset(
        config("grasp", sizes=(1, 1, 1), grasp_criterion="geometric", noise_scales=(0.0,)),
        tmp_path / "g",
    )
    meta, splits = load_dataset(tmp_path / "g")
    assert meta["grasp_criterion"] == "geometric"
    data = splits["train"]
    np.testing.assert_array_equal(data["grasped"], data["grasped_geometric"])
    assert data["grasped"][:, 5].all() and not data["grasped"][:, :5].any()


# --- shards: interrupt, corruption, resume -------------------------------------------------
def test_resume_after_interrupt_and_damage(tmp_path, caplog):
    cfg = config("diverse", sizes=(4, 2, 2), shard_episodes=2)  # 4 shards
    out = tmp_path / "d"
    calls = []

    def interrupt(p):
        calls.append(p["shard"])
        if len(calls) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fd.generate_fetch_dataset(cfg, out, progress=interrupt)
    assert not (out / "meta.json").exists() and not (out / "train.npz").exists()
    manifest = json.loads((out / "shards" / "manifest.json").read_text())["shards"]
    assert len(manifest) == 2
    r = fd.generate_fetch_dataset(cfg, out, keep_shards=True)
    assert (r.shards_reused, r.shards_generated) == (2, 2)
    first = load_dataset(out)[1]

    shards = out / "shards"
    (out / "meta.json").unlink()
    with open(shards / "train-00000.npz", "r+b") as f:  # corrupt: flip bytes in the middle
        f.seek(2000)
        f.write(b"\x00garbage\x00")
    (shards / "train-00001.npz").unlink()  # missing
    entries = json.loads((shards / "manifest.json").read_text())
    del entries["shards"]["val-00000"]  # killed between the file and its manifest entry
    (shards / "manifest.json").write_text(json.dumps(entries))
    (shards / ".test-00000.npz.tmp-999").write_bytes(b"half")  # killed while writing
    with caplog.at_level(logging.WARNING, logger="environments.fetch_data"):
        r = fd.generate_fetch_dataset(cfg, out, keep_shards=True)
    assert (r.shards_reused, r.shards_generated) == (1, 3)
    text = caplog.text
    assert "train-00000.npz is corrupt" in text and "val-00000.npz is partial" in text
    assert ".test-00000.npz.tmp-999" in text and not list(shards.glob(".*tmp*"))
    second = load_dataset(out)[1]
    for split in first:
        for key in first[split]:
            np.testing.assert_array_equal(first[split][key], second[split][key])

    r = fd.generate_fetch_dataset(cfg, out)  # complete and unchanged: nothing to do
    assert r.up_to_date and r.shards_generated == 0
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="environments.fetch_data"):
        r = fd.generate_fetch_dataset(
            config("diverse", sizes=(4, 2, 2), shard_episodes=2, noise_scales=(0.3,)),
            out,
            keep_shards=False,
        )
    assert r.shards_generated == 4 and "stale" in caplog.text
    assert not (out / "shards").exists()


# --- bad input -----------------------------------------------------------------------------
def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="diverse.*grasp.*grasp-later"):
        config("grasps")
    with pytest.raises(ValueError, match="sizes"):
        config("grasp", sizes=(0, 1, 1))
    with pytest.raises(ValueError, match="max_episodes is 50"):
        config("grasp", sizes=(100, 1, 1), max_episodes=50)
    with pytest.raises(ValueError, match="grasp_criterion"):
        config("grasp", grasp_criterion="visual")
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a Fetch dataset"):
        fd.generate_fetch_dataset(config(), tmp_path / "x")


def test_unfillable_quota_fails_early(tmp_path):
    cfg = config(
        "grasp",
        sizes=(20, 1, 1),
        shard_episodes=2,
        max_episodes=200,
        sources=(fd.PolicySource("idle", Idle()),),
    )
    seen = []
    with pytest.raises(ValueError, match="max_episodes 200") as err:
        fd.generate_fetch_dataset(cfg, tmp_path / "q", progress=lambda p: seen.append(p))
    assert "yield 0.000" in str(err.value)
    assert seen[-1]["episodes"] <= 30  # after a few shards, not after the 200-episode cap
    assert not (tmp_path / "q" / "meta.json").exists()


def test_broken_policy(tmp_path):
    bad = fd.PolicySource("bad", lambda s, g: np.full((len(s), 3), np.nan))
    with pytest.raises(ValueError, match="finite actions"):
        fd.generate_fetch_dataset(config("diverse", sources=(bad,)), tmp_path / "b")


# --- Ray, Minari, CLI ----------------------------------------------------------------------
def test_ray_two_workers_equal_local(tmp_path, grasp_sets):
    pytest.importorskip("ray")
    fd.generate_fetch_dataset(
        config("grasp", sizes=(3, 2, 2)), tmp_path / "r", backend="ray", workers=2
    )
    meta, splits = load_dataset(tmp_path / "r")
    local = grasp_sets["grasp"][1]
    for split in splits:
        for key in local[split]:
            np.testing.assert_array_equal(local[split][key], splits[split][key])


def test_minari_export(grasp_sets, tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    src = tmp_path / "m"
    fd.generate_fetch_dataset(config("grasp", sizes=(2, 1, 1)), src, minari=True)
    meta, splits = load_dataset(src)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(src / "minari"))
    ds = minari.load_dataset("gatelord/fetch-grasp/train-v0")
    assert ds.total_episodes == 2
    episode = next(iter(ds.iterate_episodes()))
    np.testing.assert_allclose(episode.observations, splits["train"]["obs"][0])
    np.testing.assert_array_equal(episode.actions, splits["train"]["actions"][0])
    np.testing.assert_array_equal(episode.infos["grasped"], splits["train"]["grasped"][0])
    assert episode.truncations[-1] and not episode.terminations.any()
    assert ds.spec.env_spec.id == "FetchPickAndPlacePO-v0"


def test_cli_fetch(tmp_path, capsys, monkeypatch):
    from cli import main

    ckpt = tmp_path / "policy.pt"
    fetch_mlp.save_policy(fetch_mlp.FetchPolicy(), ckpt)
    out = tmp_path / "cli"
    args = ["generate", "--task", "fetch", "--out", str(out), "--policy", str(ckpt)]
    code = main([*args, "--dataset", "diverse", "--sizes", "2,2,2", "--shard-episodes", "2"])
    assert code == 0
    meta, splits = load_dataset(out)
    # diverse adds the expert at --expert-share 0.0025 (none of these 6 seeds draws it)
    assert meta["policy"] == "distilled+expert" and splits["test"]["obs"].shape == (2, 51, 11)
    assert meta["sources"][0]["fingerprint"].startswith("sha256:")
    assert [s["weight"] for s in meta["sources"]] == [0.9975, 0.0025]
    assert meta["sources"][1]["fingerprint"].startswith("expert-v1 sha256:")
    assert main([*args, "--dataset", "diverse", "--expert-share", "1.5"]) == 2
    assert "expert_share" in capsys.readouterr().err
    rrc = ["generate", "--task", "rrc", "--out", str(tmp_path / "r"), "--expert-share", "0"]
    assert main(rrc) == 2
    assert "--expert-share" in capsys.readouterr().err
    assert main([*args, "--dataset", "lifts"]) == 2
    assert "diverse" in capsys.readouterr().err
    assert main([*args, "--dataset", "grasp", "--sizes", "9,2,2", "--max-episodes", "5"]) == 2
    assert "max_episodes" in capsys.readouterr().err
    missing = ["generate", "--task", "fetch", "--out", str(tmp_path / "z")]
    assert main([*missing, "--policy", str(tmp_path / "none.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err
    monkeypatch.chdir(tmp_path)  # no checkpoints/fetch-policy.pt here
    assert main(missing) == 2
    assert "--rebuild-policy" in capsys.readouterr().err


# --- replaying a planner's intentions ----------------------------------------------------------
def test_replay_plans_remakes_the_generators_episodes(grasp_sets, env):
    """From each stored episode's reset state, its actions give its arrays bit for bit."""
    _, splits = grasp_sets["diverse"]
    arrays = splits["train"]
    for i in range(len(arrays["seed"])):
        seed = int(arrays["seed"][i])
        env.reset(seed=seed)
        start = env.get_state()
        qpos = start.qpos.copy()
        got = fd.replay_plans(env, start, arrays["actions"][i : i + 1], seed=seed)
        assert set(got) == set(arrays)  # the split format: trainable beside the dataset
        for key, value in got.items():
            assert value.dtype == arrays[key].dtype, key
            if key in ("source", "noise_scale"):
                continue
            np.testing.assert_array_equal(value[0], arrays[key][i], err_msg=key)
        assert got["source"][0] == fd.PLANNER_SOURCE and got["noise_scale"][0] == 0
        np.testing.assert_array_equal(start.qpos, qpos)  # the start state is left alone
    assert arrays["grasped"].any()  # the equality covered a grasp


def test_replay_plans_clips_and_checks(grasp_sets, env):
    _, splits = grasp_sets["diverse"]
    arrays = splits["val"]
    env.reset(seed=int(arrays["seed"][0]))
    start = env.get_state()
    actions = np.stack([arrays["actions"][0], arrays["actions"][0] * 3.0])
    got = fd.replay_plans(env, start, actions)
    clipped = fd.replay_plans(env, start, np.clip(actions, -1, 1))
    np.testing.assert_array_equal(got["obs"], clipped["obs"])
    assert got["obs"].shape == (2, 51, 11) and not np.array_equal(got["obs"][0], got["obs"][1])
    with pytest.raises(ValueError, match=r"\[C, T, 4\]"):
        fd.replay_plans(env, start, actions[0])
    with pytest.raises(ValueError, match="'touch'"):
        fd.replay_plans(env, start, actions, criterion="touch")
