"""FetchPickAndPlacePO-v0 and its exact ground-truth simulator."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

import environments  # noqa: F401
from environments import fetch
from environments.fetch import FetchOracle, FetchSimulator, position_deltas


@pytest.fixture(scope="module")
def env():
    e = gym.make("FetchPickAndPlacePO-v0")
    yield e
    e.close()


def _site(env, name):
    base = env.unwrapped
    return base.mj_data.site_xpos[mujoco.mj_name2id(base.mj_model, mujoco.mjtObj.mjOBJ_SITE, name)]


def _qpos(env, name):
    base = env.unwrapped
    j = mujoco.mj_name2id(base.mj_model, mujoco.mjtObj.mjOBJ_JOINT, name)
    return base.mj_data.qpos[base.mj_model.jnt_qposadr[j]]


def test_registered_with_50_step_limit(env):
    assert env.spec.max_episode_steps == 50
    assert env.observation_space.shape == (11,) and env.action_space.shape == (4,)
    assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()


@pytest.mark.parametrize("seed", [0, 5, 123])
def test_observation_equals_underlying_env_for_same_seed_and_actions(env, seed):
    ref = gym.make("FetchPickAndPlace-v4")
    obs, info = env.reset(seed=seed)
    r, _ = ref.reset(seed=seed)
    np.testing.assert_array_equal(obs, r["observation"][:11])
    np.testing.assert_array_equal(info["goal"], r["desired_goal"])
    rng = np.random.default_rng(seed)
    for _ in range(15):
        a = rng.uniform(-1, 1, 4).astype(np.float32)
        obs, _, _, _, info = env.step(a)
        r, _, _, _, rinfo = ref.step(a)
        np.testing.assert_array_equal(obs, r["observation"][:11])
        np.testing.assert_array_equal(info["state"], r["observation"])
        assert info["is_success"] == bool(rinfo["is_success"])
    ref.close()


def test_observation_slices_and_order(env):
    obs, info = env.reset(seed=3)
    for _ in range(3):
        obs, _, _, _, info = env.step(np.array([0.3, -0.2, 0.1, -1.0]))
    grip, obj = _site(env, "robot0:grip"), _site(env, "object0")
    np.testing.assert_array_equal(obs[0:3], grip)
    np.testing.assert_array_equal(obs[3:6], obj)
    np.testing.assert_array_equal(obs[6:9], obj - grip)
    assert obs[9] == _qpos(env, "robot0:r_gripper_finger_joint")
    assert obs[10] == _qpos(env, "robot0:l_gripper_finger_joint")
    assert info["state"].shape == (25,)
    np.testing.assert_array_equal(info["state"][:11], obs)
    np.testing.assert_array_equal(fetch.observe(env.unwrapped.mj_data, env.unwrapped.ids), obs)


def test_reset_reproducible_and_goals_half_in_the_air(env):
    a, ia = env.reset(seed=9)
    b, ib = env.reset(seed=9)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ia["goal"], ib["goal"])
    table_z = a[5]  # the object rests on the table at reset
    in_air = []
    for s in range(200):
        obs, info = env.reset(seed=s)
        assert obs[5] == pytest.approx(table_z, abs=1e-6)
        in_air.append(info["goal"][2] > table_z + 1e-9)
        if not in_air[-1]:
            assert info["goal"][2] == pytest.approx(table_z, abs=1e-6)
    # the env's sampler: in the air with probability 1/2 (binomial, 200 draws: +-4.5 sd)
    assert 68 <= sum(in_air) <= 132


def test_position_deltas_follow_set_action_in_the_action_dtype():
    a64 = np.array([[0.3, -2.0, 1.0 / 3.0, 0.7]])
    np.testing.assert_array_equal(position_deltas(a64), [[0.3 * 0.05, -0.05, (1.0 / 3.0) * 0.05]])
    a32 = a64.astype(np.float32)
    d32 = position_deltas(a32)
    assert d32.dtype == np.float32
    np.testing.assert_array_equal(d32, np.clip(a32, -1, 1)[:, :3] * np.float32(0.05))


@pytest.mark.parametrize("seed", [1, 2, 7])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_oracle_rollout_equals_env_step_bit_for_bit(env, seed, dtype):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.3, 1.3, (3, 30, 4)).astype(dtype)  # some beyond the bounds
    sim = FetchSimulator(env.unwrapped.mj_model)
    state = sim.snapshot(env.unwrapped.mj_data)
    before = state.qpos.copy()
    pred = sim.rollout(state, actions)
    np.testing.assert_array_equal(state.qpos, before)  # the start state is left unchanged
    for i in range(3):
        env.reset(seed=seed)
        for t in range(30):
            obs, *_ = env.step(actions[i, t])
            np.testing.assert_array_equal(pred[i, t], obs, err_msg=f"candidate {i}, step {t}")


def test_set_state_and_forward_is_not_exact_but_copy_data_is(env):
    """Why the oracle copies MjData: a state restore + forward pass drifts (architecture.md)."""
    env.reset(seed=4)
    base = env.unwrapped
    m, d = base.mj_model, base.mj_data
    for _ in range(5):
        env.step(np.array([0.5, 0.2, -0.3, 0.4]))
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state, spec)
    restored = mujoco.MjData(m)
    mujoco.mj_setState(m, restored, state, spec)
    mujoco.mj_forward(m, restored)
    sim = FetchSimulator(m)
    actions = np.tile([0.5, 0.2, -0.3, 0.4], (1, 25, 1))
    exact = sim.rollout(sim.snapshot(d), actions)
    drifted = sim.rollout(restored, actions)
    real = np.stack([env.step(a)[0] for a in actions[0]])
    np.testing.assert_array_equal(exact[0], real)
    assert np.abs(drifted[0] - real).max() > 1e-6


def test_oracle_protocol_float32_and_unchanged_env(env):
    obs, _ = env.reset(seed=8)
    oracle = FetchOracle(env)
    state = oracle.observe(None, None)
    seqs = torch.rand(4, 6, 4) * 2 - 1
    out = oracle.rollout(torch.from_numpy(obs), seqs, state)
    assert out.obs.shape == (4, 6, 11) and out.obs.dtype == torch.float32
    assert out.latent is None and out.gates is None
    np.testing.assert_array_equal(fetch.observe(env.unwrapped.mj_data, env.unwrapped.ids), obs)
    real = [env.step(a.numpy())[0] for a in seqs[2]]
    torch.testing.assert_close(out.obs[2], torch.tensor(np.stack(real), dtype=torch.float32))
    with pytest.raises(ValueError, match=r"\[N, H, 4\]"):
        oracle.sim.rollout(state, np.zeros((6, 4)))
    with pytest.raises(TypeError, match="FetchPickAndPlacePO"):
        FetchOracle(gym.make("Shepherd-v0"))


def _drive(env, target, grip, steps):
    """Move the gripper towards ``target`` with a proportional controller; return infos."""
    infos = []
    for _ in range(steps):
        obs = fetch.observe(env.unwrapped.mj_data, env.unwrapped.ids)
        a = np.append(np.clip((target - obs[0:3]) / 0.05, -1, 1), grip)
        infos.append(env.step(a)[4])
    return infos


def test_grasped_flag_from_finger_contacts(env):
    obs, info = env.reset(seed=0)
    assert info["grasped"] is False and info["contacts"] == (False, False)
    obj = obs[3:6]
    _drive(env, obj + [0, 0, 0.08], 1.0, 12)  # above the object, fingers open
    infos = _drive(env, obj + [0, 0, 0.0], 1.0, 8)  # around it, open: no grasp yet
    assert not any(i["grasped"] for i in infos)
    infos = _drive(env, obj, -1.0, 6)  # close the fingers
    assert infos[-1]["grasped"] and infos[-1]["contacts"] == (True, True)
    infos = _drive(env, obj + [0, 0, 0.15], -1.0, 10)  # lift
    lifted = fetch.observe(env.unwrapped.mj_data, env.unwrapped.ids)
    assert infos[-1]["grasped"] and lifted[5] > obj[2] + 0.1
    infos = _drive(env, obj + [0, 0, 0.15], 1.0, 10)  # open: the object drops
    assert not infos[-1]["grasped"]


def test_render_headless(tmp_path):
    e = gym.make("FetchPickAndPlacePO-v0", render_mode="rgb_array")
    e.reset(seed=0)
    img = e.render()
    e.close()
    assert img.shape == (480, 480, 3) and img.dtype == np.uint8 and img.std() > 10
    with pytest.raises(ValueError, match="rgb_array"):
        e2 = gym.make("FetchPickAndPlacePO-v0").unwrapped
        e2.reset(seed=0)
        e2.render()


# --- the simulator protocol of gatelord diagnose (get_state / set_state / simulator) -------
@pytest.mark.parametrize("seed", [2, 11])
def test_simulator_step_from_get_state_equals_env_step_exactly(env, seed):
    env.reset(seed=seed)
    base = env.unwrapped
    sim = base.simulator()
    rng = np.random.default_rng(seed)
    actions = torch.from_numpy(rng.uniform(-1.3, 1.3, (40, 4)).astype(np.float32))
    state = [base.get_state()]  # a batch of one
    for t, a in enumerate(actions):
        before = state[0]
        qpos = before.qpos.copy()
        state = sim.step(state, a[None])
        obs, *_ = env.step(a.numpy())
        np.testing.assert_array_equal(before.qpos, qpos)  # the input state is left unchanged
        assert len(state) == 1 and state[0] is not before
        pred = sim.observe(state)
        assert pred.shape == (1, 11) and pred.dtype == torch.float32
        assert torch.equal(pred[0], torch.from_numpy(obs).to(torch.float32)), f"step {t}"
        # the state itself, not only the observation: a fresh copy of the env's data
        np.testing.assert_array_equal(state[0].qpos, base.get_state().qpos)
        np.testing.assert_array_equal(state[0].qvel, base.get_state().qvel)
        np.testing.assert_array_equal(fetch.observe(state[0], base.ids), obs)


def test_get_state_is_a_copy_and_set_state_restores_exactly(env):
    env.reset(seed=6)
    base = env.unwrapped
    for _ in range(4):
        env.step(np.array([0.4, -0.3, 0.2, -0.5], dtype=np.float32))
    saved = base.get_state()
    assert isinstance(saved, mujoco.MjData) and saved is not base.mj_data
    actions = np.random.default_rng(6).uniform(-1, 1, (12, 4)).astype(np.float32)
    first = np.stack([env.step(a)[0] for a in actions])
    assert not np.array_equal(saved.qpos, base.mj_data.qpos)  # the env moved on, the copy not
    base.set_state(saved)
    np.testing.assert_array_equal(base.mj_data.qpos, saved.qpos)
    again = np.stack([env.step(a)[0] for a in actions])
    np.testing.assert_array_equal(again, first)
    with pytest.raises(TypeError, match="MjData"):
        base.set_state(saved.qpos)
    with pytest.raises(RuntimeError, match="reset"):
        fetch.FetchPickAndPlacePOEnv().get_state()


def test_simulator_batches_broadcast_and_match_rollout(env):
    env.reset(seed=3)
    base = env.unwrapped
    sim = base.simulator()
    state = base.get_state()
    acts = torch.tensor([[0.5, 0.0, 0.0, 1.0], [-0.5, 0.3, 0.2, -1.0], [0.0, 0.0, 0.0, 0.0]])
    batch = sim.step(state, acts)  # one state broadcast over three actions
    assert len(batch) == 3
    rollout = sim.rollout(state, acts.numpy()[:, None])  # [3, 1, 11]
    torch.testing.assert_close(sim.observe(batch), torch.from_numpy(rollout[:, 0]).float(),
                               rtol=0, atol=0)  # fmt: skip
    nxt = sim.step(batch, acts)  # one state per action
    rollout = sim.rollout(state, np.repeat(acts.numpy()[:, None], 2, axis=1))
    assert torch.equal(sim.observe(nxt), torch.from_numpy(rollout[:, 1]).float())
    with pytest.raises(ValueError, match="3 states for 2 actions"):
        sim.step(batch, acts[:2])
    with pytest.raises(ValueError, match=r"\[N, 4\]"):
        sim.step(state, acts[0])
    with pytest.raises(TypeError, match="MjData"):
        sim.observe([])
    oracle = FetchOracle(env)  # the oracle takes the env's state, or a batch of one
    seqs = acts[None, :2]
    obs = torch.from_numpy(base.get_state().qpos)  # unused by the oracle with a state
    assert torch.equal(oracle.rollout(obs, seqs, [state]).obs, oracle.rollout(obs, seqs, state).obs)
    with pytest.raises(ValueError, match="batch of 3"):
        oracle.rollout(obs, seqs, batch)
