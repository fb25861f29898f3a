"""BilliardBall-v0 (environments/billiard.py) and its datasets (environments/billiard_data.py).

The expectations are computed by hand from the intended world, not read back from the module,
so a changed constant shows up as a failure:
- the x/y joints damp the ball as dv/dt = -k v with k = 0.02 N s/m / 0.17 kg, so between contacts
  the speed is v0 exp(-k t) and the distance travelled v0 (1 - exp(-k t)) / k;
- one observation step is 20 MuJoCo steps of 2 ms = 0.04 s;
- the ball (radius 0.03 m) touches a cushion when its centre reaches 0.97 m (x) or 0.47 m (y);
- the pocket openings are 0.1 m squares at the corners and 0.2 m x 0.1 m gaps in the middle of
  the long cushions, 0.1 m deep.
"""

import json
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import environments  # noqa: F401 - registers BilliardBall-v0
from environments import billiard as bb
from environments import billiard_data as bd
from environments.datasets import DatasetError, load_dataset

K = 0.02 / 0.17  # 1/s: viscous damping / ball mass
DT = 0.04  # s per observation step (20 x 2 ms)
EDGE_X, EDGE_Y = 1.0 - 0.03, 0.5 - 0.03  # m: ball centre at a cushion contact


def travel(speed, t):
    """Distance (m) a ball shot at ``speed`` slides in ``t`` seconds without contacts."""
    return speed * (1.0 - math.exp(-K * t)) / K


def time_to(distance, speed):
    """Seconds until a ball shot at ``speed`` has slid ``distance`` (no contacts)."""
    return -math.log(1.0 - distance * K / speed) / K


def shoot(position, velocity, steps=50, render_mode=None):
    """Step a fixed shot; returns per-step arrays [steps + 1, ...] and the env (still open)."""
    env = bb.BilliardBallEnv(render_mode=render_mode)
    obs, info = env.reset(options={"position": position, "velocity": velocity})
    rows = [(obs, info, env.data.qpos[2])]
    for _ in range(steps):
        obs, reward, term, trunc, info = env.step(None)
        assert reward == 0.0 and not term and not trunc
        rows.append((obs, info, env.data.qpos[2]))
    out = {
        "obs": np.stack([r[0] for r in rows]),
        "position": np.stack([r[1]["position"] for r in rows]),
        "velocity": np.stack([r[1]["velocity"] for r in rows]),
        "collision": np.array([r[1]["collision"] for r in rows]),
        "pocketed": np.array([r[1]["pocketed"] for r in rows]),
        "z": np.array([r[2] for r in rows]),
    }
    env.close()
    return out


def onsets(flags):
    """Steps where a run of True flags starts."""
    flags = np.asarray(flags, bool)
    return [int(t) for t in np.nonzero(flags & ~np.r_[False, flags[:-1]])[0]]


# --- free sliding -----------------------------------------------------------------------------
def test_straight_line_and_exponential_speed_decay_before_any_cushion():
    v0 = np.array([0.5, 0.2])
    run = shoot((0.0, 0.0), v0, steps=20)
    pos, vel = run["position"], run["velocity"]
    # 20 steps = 0.8 s: 0.50 m of travel, the ball stays 0.5 m from the east cushion
    assert not run["collision"].any() and not run["pocketed"].any()
    assert np.abs(run["z"]).max() < 1e-3  # on the cloth
    # on the line through the start along v0 (hand-computed, and a least-squares fit)
    u = v0 / np.linalg.norm(v0)
    assert np.abs(pos[:, 0] * u[1] - pos[:, 1] * u[0]).max() < 1e-6
    centred = pos - pos.mean(axis=0)
    assert np.linalg.svd(centred, compute_uv=False)[1] / math.sqrt(len(pos)) < 1e-6
    # speed v0 exp(-k t), distance v0 (1 - exp(-k t)) / k, velocity direction unchanged
    t = np.arange(21) * DT
    speed = np.linalg.norm(vel, axis=1)
    np.testing.assert_allclose(speed / speed[0], np.exp(-K * t), rtol=1e-3)
    assert speed[0] == pytest.approx(math.hypot(0.5, 0.2), rel=1e-9)
    assert (np.diff(speed) < 0).all()
    expected = [travel(math.hypot(0.5, 0.2), ti) for ti in t]
    np.testing.assert_allclose(pos @ u, expected, atol=1e-4)
    np.testing.assert_allclose(vel / speed[:, None], np.tile(u, (21, 1)), atol=1e-9)
    # the observation is the position scaled by the table half sizes (1.0 m, 0.5 m)
    np.testing.assert_allclose(run["obs"], pos / [1.0, 0.5], atol=1e-7)


def test_speed_decays_slowly_and_monotonically_over_a_whole_sequence():
    # 0.47 m/s from (-0.4, 0.1) slides 0.85 m in 2 s and ends near (0.41, -0.17): no cushion
    v0 = np.array([0.45, -0.15])
    run = shoot((-0.4, 0.1), v0, steps=50)
    assert not run["collision"].any() and not run["pocketed"].any()
    speed = np.linalg.norm(run["velocity"], axis=1)
    ratio = speed[50] / speed[0]
    assert 0.75 <= ratio <= 0.85
    assert ratio == pytest.approx(math.exp(-K * 2.0), rel=1e-3)  # 0.7903
    assert (np.diff(speed) < 0).all()
    np.testing.assert_allclose(speed[1:] / speed[:-1], math.exp(-K * DT), rtol=1e-4)
    np.testing.assert_allclose(run["position"][50], [-0.4, 0.1] + v0 * travel(1.0, 2.0),
                               atol=1e-4)


# --- cushions ---------------------------------------------------------------------------------
@pytest.mark.parametrize("angle,hit_step,hit_y", [(30.0, 14.5, 0.1), (45.0, 12.5, 0.0)])
def test_cushion_reflects_angle_in_equals_angle_out(angle, hit_step, hit_y):
    """A 1 m/s shot reaches the east cushion at (0.97, ``hit_y``), 0.3 m or more from the
    pockets, half-way through step ``hit_step``; later it hits the north cushion at x = 0.3 or
    0.5 m, away from the side pocket.

    Tolerances: angle out = angle in within 1.0 degree; restitution |vx_out| / |vx_in|, with
    the damping over the contact divided out, in [0.95, 1.01]; the tangential velocity only
    decays by the damping (frictionless cushion, rtol 1e-3).
    """
    a = math.radians(angle)
    v0 = np.array([math.cos(a), math.sin(a)])  # 1 m/s, incidence `angle` from the normal
    s = travel(1.0, hit_step * DT)
    start = np.array([EDGE_X, hit_y]) - v0 * s  # (0.484, -0.180) and (0.627, -0.343)
    run = shoot(start, v0, steps=50)
    vel, flags = run["velocity"], run["collision"]
    east = math.ceil(hit_step)  # the step during which the contact happens
    # the north cushion: y motion is untouched by the east contact (frictionless)
    t_north = time_to(EDGE_Y - start[1], v0[1])
    north = math.ceil(t_north / DT)
    assert 0.1 < t_north / DT % 1 < 0.9  # not at a step boundary: the step is unambiguous
    assert not run["pocketed"].any()
    # the contact takes ~8 ms, within step `east`: flagged there and nowhere else before north
    assert np.nonzero(flags[:north])[0].tolist() == [east]
    assert onsets(flags) == [east, north]
    assert (vel[:east, 0] > 0).all() and (vel[east:north, 0] < 0).all()
    assert run["position"][:, 0].max() < EDGE_X + 0.003  # at most a few mm into the cushion
    v_in, v_out = vel[east - 1], vel[east + 1]  # around the contact step: 2 steps apart
    angle_in = math.degrees(math.atan2(abs(v_in[1]), abs(v_in[0])))
    angle_out = math.degrees(math.atan2(abs(v_out[1]), abs(v_out[0])))
    assert angle_in == pytest.approx(angle, abs=1e-6)
    assert angle_out == pytest.approx(angle_in, abs=1.0)
    damping = math.exp(-K * 2 * DT)
    restitution = abs(v_out[0]) / abs(v_in[0]) / damping
    assert 0.95 <= restitution <= 1.01
    assert v_out[1] / v_in[1] == pytest.approx(damping, rel=1e-3)
    # after north the y velocity flips too
    assert vel[north - 1, 1] > 0 > vel[min(north + 1, 50), 1]


def test_restitution_over_contact_phases():
    """Head-on and 45 degree shots that hit at 20 phases within one 2 ms MuJoCo step.

    Restitution (damping divided out) stays in [0.94, 1.01] (measured 0.948-1.0005: the
    soft contact of ~4 MuJoCo steps loses up to 5% depending on where it starts within a step)
    and the flagged step is the contact's, for normal speeds 0.3-2 m/s.
    """
    phases = 0.3 + np.arange(20) * 0.0001  # s: hit times spread over one 2 ms MuJoCo step
    for angle in (0.0, 45.0):
        for speed in (0.3, 1.0, 2.0):
            a = math.radians(angle)
            v0 = speed * np.array([math.cos(a), math.sin(a)])
            dist = np.array([travel(1.0, t) for t in phases])
            start = np.array([EDGE_X, 0.0]) - dist[:, None] * v0
            out = bb.simulate(start, np.tile(v0, (len(phases), 1)), steps=12, threads=1)
            vel = out["velocity"].astype(float)
            # hit at 7.5-7.55 steps: contact flagged on step 8 only
            assert (np.nonzero(out["collision"])[1] == 8).all()
            assert out["collision"].sum() == len(phases)
            restitution = -vel[:, 10, 0] / vel[:, 6, 0] / math.exp(-K * 4 * DT)
            assert ((restitution >= 0.94) & (restitution <= 1.01)).all(), (angle, speed)


# --- pockets ----------------------------------------------------------------------------------
POCKET_SHOTS = {
    # name: start, velocity, pocket mouth, earliest pocketing step (hand: the centre reaches
    # the opening, then free fall of one radius, sqrt(2 * 0.03 / 9.81) = 0.078 s)
    "north-east corner": ((0.5, 0.25), np.array([2.0, 1.0]) / math.sqrt(5.0), (1.0, 0.5),
                          math.ceil((time_to(math.hypot(0.4, 0.2), 1.0) + 0.078) / DT)),
    "north side": ((0.0, 0.0), (0.0, 1.0), (0.0, 0.5),
                   math.ceil((time_to(0.4, 1.0) + 0.078) / DT)),
    "north side, off centre": ((0.05, 0.0), (0.0, 1.0), (0.0, 0.5),
                               math.ceil((time_to(0.4, 1.0) + 0.078) / DT)),
}


@pytest.mark.parametrize("name", list(POCKET_SHOTS))
def test_ball_aimed_at_a_pocket_drops_and_stays(name):
    start, velocity, mouth, earliest = POCKET_SHOTS[name]
    run = shoot(start, velocity, steps=50)
    pocketed = run["pocketed"]
    assert pocketed.any()
    first = int(np.argmax(pocketed))
    assert earliest <= first <= earliest + 3  # 13-16 (corner: 14-17)
    assert pocketed[first:].all() and not pocketed[:first].any()
    assert (run["z"][first:] < -0.03).all()  # centre below the cloth
    assert run["z"][-1] == pytest.approx(-0.1, abs=0.005)  # resting on the pocket floor
    dist = np.linalg.norm(run["position"][first:] - mouth, axis=1)
    assert (dist < 0.12).all()
    assert not run["collision"][first + 1:].any()
    assert np.abs(run["velocity"][-1]).max() < 1e-3  # it stays


@pytest.mark.parametrize("x", [0.15, -0.15])
def test_ball_beside_the_side_pocket_rebounds(x):
    # the side opening is |x| < 0.1: a ball whose centre passes 5 cm beside it stays on the table
    run = shoot((x, 0.0), (0.0, 1.0), steps=50)
    assert not run["pocketed"].any()
    assert np.abs(run["z"]).max() < 1e-3
    # north cushion at step 13; back across the table to the south cushion (beside the south
    # side pocket too) after 1.41 m: step 39 with restitution 1
    north, south = onsets(run["collision"])
    assert north == math.ceil(time_to(EDGE_Y, 1.0) / DT) == 13
    assert math.ceil(time_to(3 * EDGE_Y, 1.0) / DT) == 39 and 37 <= south <= 41
    assert abs(run["position"][-1, 0] - x) < 1e-9


def test_ball_aimed_at_the_middle_of_the_east_cushion_is_not_pocketed():
    run = shoot((0.0, 0.0), (1.0, 0.0), steps=50)
    assert not run["pocketed"].any()
    assert np.abs(run["z"]).max() < 1e-3
    hit = math.ceil(time_to(EDGE_X, 1.0) / DT)  # 1.027 s: step 26
    assert hit == 26
    assert onsets(run["collision"]) == [hit] and run["collision"].sum() == 1
    assert (run["velocity"][hit:, 0] < 0).all() and np.abs(run["position"][:, 1]).max() < 1e-9


# --- env vs batch path, determinism ------------------------------------------------------------
SEEDS = (1, 10, 16)  # 1: three cushion contacts; 10 and 16: a contact, then pocketed


def _env_trajectories(seeds, steps=50):
    env = bb.BilliardBallEnv()
    runs = []
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        rows = [(obs, info)]
        for _ in range(steps):
            obs, _, _, _, info = env.step(None)
            rows.append((obs, info))
        runs.append({
            "obs": np.stack([o for o, _ in rows]),
            **{k: np.stack([i[k] for _, i in rows]) for k in
               ("position", "velocity", "collision", "pocketed")},
        })
    env.close()
    return {k: np.stack([r[k] for r in runs]) for k in runs[0]}


def test_simulate_matches_stepping_the_env():
    env_runs = _env_trajectories(SEEDS)
    assert env_runs["collision"].any(axis=1).all()  # the seeds cover contacts ...
    assert env_runs["pocketed"][:, -1].any()  # ... and pocketing
    assert not env_runs["collision"][:, 0].any() and not env_runs["pocketed"][:, 0].any()
    position, velocity = env_runs["position"][:, 0], env_runs["velocity"][:, 0]
    for threads, chunk in ((1, 2), (2, 2048)):  # chunks of 2 and 1; one call
        sim = bb.simulate(position, velocity, steps=50, threads=threads, chunk=chunk)
        assert sim["obs"].shape == (3, 51, 2) and sim["obs"].dtype == np.float32
        assert sim["collision"].dtype == np.bool_ and sim["collision"].shape == (3, 51)
        np.testing.assert_array_equal(sim["obs"], env_runs["obs"])
        np.testing.assert_array_equal(sim["collision"], env_runs["collision"])
        np.testing.assert_array_equal(sim["pocketed"], env_runs["pocketed"])
        np.testing.assert_allclose(sim["position"], env_runs["position"], atol=1e-6)
        np.testing.assert_allclose(sim["velocity"], env_runs["velocity"], atol=1e-6)


def test_same_seed_same_trajectory_different_seeds_differ():
    a, b = _env_trajectories((3, 3), steps=20), _env_trajectories((4,), steps=20)
    for key in a:
        np.testing.assert_array_equal(a[key][0], a[key][1], err_msg=key)
    assert not np.allclose(a["obs"][0], b["obs"][0])
    assert not np.allclose(a["velocity"][0, 0], b["velocity"][0, 0])


def test_seeded_shots_start_inside_the_margin_with_speeds_in_range():
    env = bb.BilliardBallEnv()
    for seed in range(30):
        _, info = env.reset(seed=seed)
        x, y = info["position"]
        assert abs(x) <= 1.0 - 0.15 and abs(y) <= 0.5 - 0.15
        assert 0.25 <= np.linalg.norm(info["velocity"]) < 2.0
        assert not info["collision"] and not info["pocketed"]


# --- spaces, errors, rendering ----------------------------------------------------------------
def test_spaces_and_empty_actions():
    env = gym.make("BilliardBall-v0")
    assert env.action_space.shape == (0,) and env.action_space.dtype == np.float32
    assert env.observation_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    for action in (None, np.zeros(0), np.zeros(0, np.float32), env.action_space.sample()):
        obs, reward, term, trunc, info = env.step(action)
        assert env.observation_space.contains(obs) and reward == 0.0 and not term
    for bad in (np.zeros(2), np.zeros(1), [0.0]):
        with pytest.raises(ValueError, match="no actions"):
            env.step(bad)
    for _ in range(50 - 4):
        *_, trunc, _ = env.step(None)
    assert trunc  # registered with a 50-step limit
    env.close()


def test_step_before_reset_says_to_reset():
    env = bb.BilliardBallEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(None)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(0, np.float32))


@pytest.mark.parametrize("name", ["position", "velocity"])
@pytest.mark.parametrize("bad", [(0.0, 0.0, 0.0), (np.nan, 0.0), (0.0, np.inf), (0.1,)])
def test_bad_reset_options_name_the_option(name, bad):
    env = bb.BilliardBallEnv()
    with pytest.raises(ValueError, match=rf"options\['{name}'\]"):
        env.reset(options={name: bad})
    env.reset(options={name: (0.1, 0.1)})  # the good value works after a failed reset


def test_check_env_without_warnings():
    # check_env handles the (0,)-shaped action space: it samples empty actions
    env = gym.make("BilliardBall-v0", render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    env.close()
    assert [str(w.message) for w in caught] == []


def _green(img):
    flat = img.reshape(-1, 3).astype(int)
    return ((flat[:, 1] > flat[:, 0] + 30) & (flat[:, 1] > flat[:, 2] + 30)).mean()


def _ball_pixel(x, y, width=640, height=360):
    """Pixel (row, col) of the centre of the ball at (x, y): camera 2.6 m above, fovy 30 deg."""
    half = (2.6 - 0.03) * math.tan(math.radians(15.0))  # m covered by half the image height
    return round(height / 2 - y / half * height / 2), round(width / 2 + x / half * height / 2)


def test_render_top_view_shows_the_cloth_and_the_ball():
    env = bb.BilliardBallEnv(render_mode="rgb_array")
    for step in (False, True):  # right after reset and after a step
        env.reset(options={"position": (0.5, -0.2), "velocity": (0.3, 0.0)})
        if step:
            env.step(None)
        img = env.render()
        assert img.dtype == np.uint8 and img.shape == (360, 640, 3)
        assert _green(img) > 0.4  # the cloth covers ~55% of the frame
        r, c = _ball_pixel(*env.data.qpos[:2])
        patch = img[r - 3:r + 4, c - 3:c + 4].astype(int)
        assert patch.min() > 150 and np.abs(patch[..., 0] - patch[..., 1]).max() < 30  # white
        assert _green(img[r - 3:r + 4, c - 40:c - 30]) == 1.0  # cloth beside the ball
    env.close()
    env.close()  # twice is fine
    with pytest.raises(ValueError, match="rgb_array"):
        plain = bb.BilliardBallEnv()
        plain.reset(seed=0)
        plain.render()


# --- datasets ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("billiard") / "ds"
    bd.generate_billiard_dataset(bd.BilliardDataConfig(sizes=(400, 80, 80), threads=1), out)
    return out


def test_dataset_layout_and_meta(dataset):
    meta, splits = load_dataset(dataset)
    assert meta["task"] == "billiard" and meta["act_dim"] == 0 and meta["obs_dim"] == 2
    assert meta["events"] == ["collision", "pocketed"] and meta["steps"] == 50
    assert json.loads((dataset / "meta.json").read_text()) == meta
    for split, size in zip(("train", "val", "test"), (400, 80, 80), strict=True):
        arrays = splits[split]
        obs, actions = arrays["obs"], arrays["actions"]
        assert obs.shape == (size, 51, 2) and obs.dtype == np.float32
        assert obs.min() >= -1.0 and obs.max() <= 1.0
        assert actions.shape == (size, 50, 0) and actions.dtype == np.float32
        for event in ("collision", "pocketed"):
            assert arrays[event].shape == (size, 51) and arrays[event].dtype == np.bool_
        # starts 0.15 m inside the cushions: |x| <= 0.85 / 1.0, |y| <= 0.35 / 0.5
        assert np.abs(obs[:, 0, 0]).max() <= 0.85 and np.abs(obs[:, 0, 1]).max() <= 0.7
        stats = meta["statistics"][split]
        assert stats["speed_bin_counts"] == [size // 4] * 4


def test_dataset_balance_and_events(dataset):
    edges = bd.bin_edges()
    np.testing.assert_allclose(edges, [0.25, 0.6875, 1.125, 1.5625, 2.0])
    _, splits = load_dataset(dataset)
    for split, size in zip(("train", "val", "test"), (400, 80, 80), strict=True):
        a = splits[split]
        bins, speed = a["speed_bin"], a["initial_speed"]
        assert np.bincount(bins, minlength=4).tolist() == [size // 4] * 4  # 100 x 4 for train
        assert (speed >= edges[bins]).all() and (speed < edges[bins + 1]).all()
        # the stored velocity belongs to the same sequence as its speed
        np.testing.assert_allclose(np.linalg.norm(a["velocity"][:, 0], axis=1), speed,
                                   rtol=1e-5)
        pocketed = a["pocketed"]
        for b in range(4):
            frac = pocketed[bins == b, -1].mean()
            assert 0.15 <= frac < 1.0, (split, b, frac)
        assert (np.diff(pocketed.astype(int), axis=1) >= 0).all()  # never back to False
        assert not a["collision"][:, 0].any() and not pocketed[:, 0].any()
        assert a["collision"][:, 1:].any(axis=1).mean() > 0.5  # most shots reach a cushion
    # the sequences are the world's: re-simulate a few from their first observation
    a = splits["val"]
    sim = bb.simulate(a["obs"][:5, 0] * [1.0, 0.5], a["velocity"][:5, 0], threads=1)
    np.testing.assert_allclose(sim["obs"], a["obs"][:5], atol=1e-3)


def _arrays(folder):
    _, splits = load_dataset(folder)
    return splits


def test_dataset_is_deterministic_for_a_seed(tmp_path):
    small = {"sizes": (40, 8, 8), "threads": 1}
    bd.generate_billiard_dataset(bd.BilliardDataConfig(**small), tmp_path / "a")
    bd.generate_billiard_dataset(bd.BilliardDataConfig(**small), tmp_path / "b")
    bd.generate_billiard_dataset(bd.BilliardDataConfig(seed=1, **small), tmp_path / "c")
    a, b, c = _arrays(tmp_path / "a"), _arrays(tmp_path / "b"), _arrays(tmp_path / "c")
    for split in a:
        assert a[split].keys() == b[split].keys()
        for key in a[split]:
            np.testing.assert_array_equal(a[split][key], b[split][key], err_msg=f"{split}.{key}")
        assert not np.array_equal(a[split]["obs"], c[split]["obs"])


def test_registry_generator_writes_what_generate_billiard_dataset_writes(tmp_path):
    calls = []
    out = bd.generate_billiard(tmp_path / "a", dataset=None, sizes=(8, 4, 4), seed=2,
                               progress=lambda *a: calls.append(a), threads=1)  # fmt: skip
    bd.generate_billiard_dataset(bd.BilliardDataConfig(sizes=(8, 4, 4), seed=2, threads=1),
                                 tmp_path / "b")  # fmt: skip
    a, b = _arrays(out), _arrays(tmp_path / "b")
    for split in b:
        assert a[split].keys() == b[split].keys()
        for key in b[split]:
            np.testing.assert_array_equal(a[split][key], b[split][key], err_msg=f"{split}.{key}")
    meta = json.loads((out / "meta.json").read_text())
    ref = json.loads((tmp_path / "b" / "meta.json").read_text())
    meta.pop("generation_seconds"), ref.pop("generation_seconds")
    assert meta == ref and meta["dataset"] == "billiard" and calls[-1] == (16, 16)
    with pytest.raises(ValueError, match="unknown dataset kind 'diverse'"):
        bd.generate_billiard(tmp_path / "c", dataset="diverse", sizes=None, seed=0)
    with pytest.raises(ValueError, match=r"unknown options \['policy'\]"):
        bd.generate_billiard(tmp_path / "c", dataset="billiard", sizes=None, seed=0, policy=1)
    assert not (tmp_path / "c").exists()


def test_generation_fails_when_no_shot_can_be_pocketed(tmp_path, monkeypatch):
    # a scene whose pockets never take the ball would fill no bin's quota: an error, no hang
    simulate = bb.simulate

    def never_pocketed(*args, **kwargs):
        out = simulate(*args, **kwargs)
        out["pocketed"][:] = False
        return out

    monkeypatch.setattr(bd.bb, "simulate", never_pocketed)
    with pytest.raises(DatasetError, match="speed bin 0"):
        bd.generate_billiard_dataset(bd.BilliardDataConfig(sizes=(4, 4, 4), threads=1),
                                     tmp_path / "ds")
    assert not (tmp_path / "ds").exists()  # nothing half-written
    # pocket_min 0 needs no pocketed shot
    bd.generate_billiard_dataset(bd.BilliardDataConfig(sizes=(4, 4, 4), pocket_min=0.0,
                                                       threads=1), tmp_path / "ok")
    assert (tmp_path / "ok" / "meta.json").is_file()


@pytest.mark.parametrize("kwargs,word", [
    ({"sizes": (401, 80, 80)}, "401"),
    ({"sizes": (400, 82, 80)}, "82"),
    ({"sizes": (400, 80)}, "sizes"),
    ({"pocket_min": 1.0}, "1.0"),
    ({"pocket_min": -0.1}, "-0.1"),
])
def test_data_config_rejects_bad_values(kwargs, word):
    with pytest.raises(ValueError, match=word):
        bd.BilliardDataConfig(**kwargs)


@pytest.mark.parametrize("pocket_min", [0.0, 0.99])
def test_data_config_accepts_the_ends_of_pocket_min(pocket_min):
    assert bd.BilliardDataConfig(sizes=(4, 4, 4), pocket_min=pocket_min).pocket_min == pocket_min
