"""Fetch Pick&Place, partially observable (GateL0RD supplement B.5).

A 7-DoF arm with a two-finger gripper must bring a cube to a goal, half of the goals on the
table and half in the air. The world is gymnasium-robotics' ``FetchPickAndPlace-v4`` (MuJoCo);
this env hides part of its 25-dim state:

- observation [11], metres: gripper position (0-2), object position (3-5), object - gripper
  (6-8), finger joints right then left (9-10) = the underlying ``observation[:11]``;
- hidden: the object's rotation, all velocities, and the goal (the planning task holds it).

Action [-1, 1]^4: the gripper moves by 0.05 a[:3] through a mocap body welded to it (the target
is re-read from the gripper pose every step, so the control is closed-loop), a[3] opens (+) or
closes (-) both fingers; one step = 20 MuJoCo substeps of 2 ms.

:class:`FetchSimulator` is the ground truth for planning: the same step on copies of the MuJoCo
data (``mujoco.mj_copyData``), bit-identical to ``env.step``. ``mj_setState`` + ``mj_forward`` is
not exact here: the mocap target of the next step is read from body poses that ``mj_step``
leaves one substep behind, and a forward pass overwrites them. The env's ``get_state`` /
``set_state`` are such copies too, and ``simulator()`` gives the batched ``step(state,
actions [N, 4])`` / ``observe(state) -> [N, 11]`` protocol of the torch simulators on them
(``gatelord diagnose`` replays plans with it).

:meth:`FetchSimulator.rollout` spreads the candidates over ``workers`` threads (default
:func:`default_workers`): ``mj_step`` releases the GIL, each worker has its own ``MjData``, and
the candidates go in contiguous blocks, so the result is bit-identical for any worker count.

Symbols: N = candidate action sequences, H = horizon.
"""

from __future__ import annotations

import contextlib
import io
import os
import weakref
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from typing import Any, NamedTuple

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the renderer

import gymnasium as gym
import mujoco
import numpy as np
import torch
from gymnasium import spaces

from core.worlds import get_world

OBS_DIM, ACT_DIM = get_world("fetch").obs_dim, get_world("fetch").act_dim  # core.worlds
STATE_DIM = 25
SUBSTEPS = 20
POS_SCALE = 0.05  # metres of mocap displacement per unit action (the env's _set_action)
GRIPPER_ROTATION = (1.0, 0.0, 1.0, 0.0)  # fixed quaternion delta, as _set_action adds it
SUCCESS_DISTANCE = 0.05
OBS_BOUND = 10.0  # metres; far beyond the table (the object cannot get that far in an episode)
OBS_PARTS = {"gripper": (0, 3), "object": (3, 6), "relative": (6, 9), "fingers": (9, 11)}
MAX_DEFAULT_WORKERS = 2


def default_workers() -> int:
    """Rollout threads of a :class:`FetchSimulator` by default: ``min(2, usable CPUs)``.

    The threads hold the GIL only for the few numpy lines around each ``mj_step``, so two of
    them approach twice the speed of one where two cores are free, and add no CPU time where
    the cores are busy; pass ``workers`` for more, or 1 for no threads. The results do not
    depend on it.
    """
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    return max(1, min(MAX_DEFAULT_WORKERS, cpus))


def check_workers(workers: int | None) -> int:
    """``workers`` as a positive int (None: :func:`default_workers`); ValueError otherwise."""
    if workers is None:
        return default_workers()
    if isinstance(workers, bool) or not isinstance(workers, int | np.integer) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    return int(workers)


class FetchIds(NamedTuple):
    """Indices into one MuJoCo model that the step and the observation need."""

    grip_site: int
    object_site: int
    finger_qpos: tuple[int, int]  # right, left (observation order)
    actuator_qpos: tuple[int, ...]  # qpos address of each position actuator's joint
    mocap: int
    welded_body: int
    finger_geoms: tuple[int, int]  # right, left
    object_geom: int
    finger_qvel: tuple[int, int] = (-1, -1)  # right, left dof addresses (for full_state)

    @classmethod
    def of(cls, model: mujoco.MjModel) -> FetchIds:
        """Look the indices up by name in ``model``."""

        def ident(kind, name):
            i = mujoco.mj_name2id(model, kind, name)
            if i < 0:
                raise ValueError(f"Fetch model has no {kind.name} {name!r}")
            return i

        obj, joint, geom = (
            mujoco.mjtObj.mjOBJ_SITE,
            mujoco.mjtObj.mjOBJ_JOINT,
            mujoco.mjtObj.mjOBJ_GEOM,
        )
        (weld,) = [i for i in range(model.neq) if model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD]
        a, b = int(model.eq_obj1id[weld]), int(model.eq_obj2id[weld])
        mocap_body, welded = (a, b) if model.body_mocapid[a] >= 0 else (b, a)
        return cls(
            grip_site=ident(obj, "robot0:grip"),
            object_site=ident(obj, "object0"),
            finger_qpos=tuple(
                int(model.jnt_qposadr[ident(joint, f"robot0:{s}_gripper_finger_joint")])
                for s in "rl"
            ),
            actuator_qpos=tuple(
                int(model.jnt_qposadr[model.actuator_trnid[i, 0]]) for i in range(model.nu)
            ),
            mocap=int(model.body_mocapid[mocap_body]),
            welded_body=welded,
            finger_geoms=tuple(ident(geom, f"robot0:{s}_gripper_finger_link") for s in "rl"),
            object_geom=ident(geom, "object0"),
            finger_qvel=tuple(
                int(model.jnt_dofadr[ident(joint, f"robot0:{s}_gripper_finger_joint")])
                for s in "rl"
            ),
        )


def position_deltas(actions: np.ndarray) -> np.ndarray:
    """``[..., 3]`` mocap displacements of actions ``[..., 4]``, computed as ``_set_action`` does.

    The env clips to the float32 action box and scales by 0.05 in the action's own dtype, so the
    result (and a rollout) is bit-identical to ``env.step`` for float32 and float64 actions.
    """
    return np.clip(actions, np.float32(-1.0), np.float32(1.0))[..., :3] * POS_SCALE


def apply_action(data: mujoco.MjData, ids: FetchIds, delta: np.ndarray, grip: float) -> None:
    """Set ctrl and mocap for one step, as gymnasium-robotics' ``_set_action`` does.

    Args:
        data: the MuJoCo data to act on (right after the previous ``mj_step``).
        ids: :class:`FetchIds` of its model.
        delta: ``[3]`` from :func:`position_deltas`.
        grip: the clipped finger action a[3].
    """
    for i, adr in enumerate(ids.actuator_qpos):  # position actuators: relative targets
        data.ctrl[i] = data.qpos[adr] + grip
    data.mocap_pos[ids.mocap] = data.xpos[ids.welded_body]
    data.mocap_quat[ids.mocap] = data.xquat[ids.welded_body]
    data.mocap_pos[ids.mocap] += delta
    data.mocap_quat[ids.mocap] += GRIPPER_ROTATION


def step(model: mujoco.MjModel, data: mujoco.MjData, ids: FetchIds, action: np.ndarray) -> None:
    """One env step of ``action [4]`` on ``data``: ``_set_action``, then 20 substeps.

    The action is clipped to the box in its own dtype, exactly as ``env.step`` does, so the
    result is bit-identical to it (float32 and float64 actions).
    """
    grip = float(np.clip(action[3], np.float32(-1.0), np.float32(1.0)))
    apply_action(data, ids, position_deltas(action), grip)
    mujoco.mj_step(model, data, nstep=SUBSTEPS)


def observe(data: mujoco.MjData, ids: FetchIds, out: np.ndarray | None = None) -> np.ndarray:
    """The 11-dim observation (float64) of ``data``, equal to ``observation[:11]``."""
    out = np.empty(OBS_DIM) if out is None else out
    grip, obj = data.site_xpos[ids.grip_site], data.site_xpos[ids.object_site]
    out[0:3] = grip
    out[3:6] = obj
    out[6:9] = obj - grip
    out[9] = data.qpos[ids.finger_qpos[0]]
    out[10] = data.qpos[ids.finger_qpos[1]]
    return out


def full_state(
    model: mujoco.MjModel, data: mujoco.MjData, ids: FetchIds, out: np.ndarray | None = None
) -> np.ndarray:
    """The 25-dim state (float64) of ``data``, computed as gymnasium-robotics' ``_get_obs``.

    Positions (0-8) and fingers (9-10) as :func:`observe`; object Euler angles (11-13, the env's
    ``rotations.mat2euler``), object linear velocity relative to the gripper (14-16), object
    angular velocity (17-19), gripper linear velocity (20-22) and finger velocities (23-24),
    all velocities times the step time 0.04 s (site Jacobians ``mj_jacSite`` times ``qvel``).
    Equal to ``info["state"]`` of :class:`FetchPickAndPlacePOEnv` after the same step.
    """
    from gymnasium_robotics.utils.rotations import mat2euler

    out = np.empty(STATE_DIM) if out is None else out
    observe(data, ids, out[:OBS_DIM])
    dt = SUBSTEPS * model.opt.timestep
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, None, ids.grip_site)
    grip_velp = jacp @ data.qvel * dt
    mujoco.mj_jacSite(model, data, jacp, None, ids.object_site)
    mujoco.mj_jacSite(model, data, None, jacr, ids.object_site)
    out[11:14] = mat2euler(data.site_xmat[ids.object_site].reshape(3, 3))
    out[14:17] = jacp @ data.qvel * dt - grip_velp
    out[17:20] = jacr @ data.qvel * dt
    out[20:23] = grip_velp
    out[23] = data.qvel[ids.finger_qvel[0]] * dt
    out[24] = data.qvel[ids.finger_qvel[1]] * dt
    return out


def finger_contacts(data: mujoco.MjData, ids: FetchIds) -> tuple[bool, bool]:
    """Whether the right and the left finger geom touch the object (MuJoCo contacts)."""
    right = left = False
    r, l_, o = ids.finger_geoms[0], ids.finger_geoms[1], ids.object_geom
    for k in range(data.ncon):
        pair = (int(data.contact.geom1[k]), int(data.contact.geom2[k]))
        if o in pair:
            right = right or r in pair
            left = left or l_ in pair
    return right, left


def copy_data(model: mujoco.MjModel, data: mujoco.MjData) -> mujoco.MjData:
    """An exact copy of ``data`` (state, warm start and the derived body poses)."""
    copy = mujoco.MjData(model)
    mujoco.mj_copyData(copy, model, data)
    return copy


FetchStates = mujoco.MjData | Sequence[mujoco.MjData]
"""A batch of simulator states: one ``MjData`` (N = 1) or a sequence of N."""


def _as_batch(state: FetchStates) -> list[mujoco.MjData]:
    if isinstance(state, mujoco.MjData):
        return [state]
    datas = list(state)
    if not datas or not all(isinstance(d, mujoco.MjData) for d in datas):
        raise TypeError(
            "FetchSimulator: a state is a mujoco.MjData or a non-empty sequence of them, got "
            f"{type(state).__name__}"
        )
    return datas


class FetchSimulator:
    """The ground-truth Fetch step on private copies of an env's MuJoCo data.

    A state is a ``mujoco.MjData`` (:meth:`FetchPickAndPlacePOEnv.get_state`); :meth:`step`
    and :meth:`observe` are the batched simulator protocol of the torch simulators (a batch is
    a sequence of ``MjData``), :meth:`rollout` the fast path of the oracle (numpy, many
    candidates from one state), spread over ``workers`` threads.

    The threads (``workers - 1`` in a ``ThreadPoolExecutor``; the calling thread takes the
    first block) start at the first rollout of two or more candidates and stop at
    :meth:`close`, on leaving a ``with`` block, or when the simulator is garbage-collected.

    Args:
        model: the env's ``MjModel`` (shared, read-only).
        workers: rollout threads, one ``MjData`` each (None: :func:`default_workers`; 1: no
            threads). The results are bit-identical for every value.
    """

    def __init__(self, model: mujoco.MjModel, workers: int | None = None):
        self.model = model
        self.ids = FetchIds.of(model)
        self.workers = check_workers(workers)
        self._datas = [mujoco.MjData(model) for _ in range(self.workers)]
        self._pool: ThreadPoolExecutor | None = None
        self._pool_pid = -1
        self._finalizer: weakref.finalize | None = None
        self.obs_dim, self.act_dim = OBS_DIM, ACT_DIM

    def _executor(self) -> ThreadPoolExecutor:
        """The worker threads (started on first use, stopped with the simulator).

        A forked child has none of its parent's threads: it starts a pool of its own.
        """
        if self._pool is not None and self._pool_pid != os.getpid():
            self._finalizer.detach()
            self._pool = self._finalizer = None
        if self._pool is None:
            pool = ThreadPoolExecutor(self.workers - 1, thread_name_prefix="fetch-sim")
            self._pool, self._pool_pid = pool, os.getpid()
            self._finalizer = weakref.finalize(self, pool.shutdown, wait=True)
        return self._pool

    def close(self) -> None:
        """Stop the worker threads (idempotent; a later rollout starts them again)."""
        if self._finalizer is not None:
            self._finalizer()
        self._pool = self._finalizer = None

    def __enter__(self) -> FetchSimulator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def snapshot(self, data: mujoco.MjData) -> mujoco.MjData:
        """An exact copy of ``data`` (:func:`copy_data`)."""
        return copy_data(self.model, data)

    def step(self, state: FetchStates, actions: torch.Tensor | np.ndarray) -> list[mujoco.MjData]:
        """One env step of every row of ``actions [N, 4]`` from ``state``: N new states.

        ``state`` is one ``MjData`` (batch 1, broadcast over the N actions, as the torch
        simulators broadcast a batch-1 state) or a sequence of N of them; it is left unchanged.
        Each result is a :meth:`snapshot` of its start advanced by the module's :func:`step`, so
        a chain of these steps is bit-identical to ``env.step`` with the same actions.
        """
        datas = _as_batch(state)
        acts = actions.detach().cpu().numpy() if torch.is_tensor(actions) else np.asarray(actions)
        if acts.ndim != 2 or acts.shape[-1] != ACT_DIM:
            raise ValueError(
                f"FetchSimulator.step: actions must be [N, {ACT_DIM}], got {tuple(acts.shape)}"
            )
        if len(datas) == 1:
            datas = datas * len(acts)
        elif len(datas) != len(acts):
            raise ValueError(
                f"FetchSimulator.step: {len(datas)} states for {len(acts)} actions "
                "(pass one state or one per action)"
            )
        out = []
        for data, action in zip(datas, acts, strict=True):
            nxt = self.snapshot(data)
            step(self.model, nxt, self.ids, action)
            out.append(nxt)
        return out

    def observe(self, state: FetchStates) -> torch.Tensor:
        """``[N, 11]`` float32 observations of one ``MjData`` (N = 1) or a sequence of N."""
        datas = _as_batch(state)
        out = np.empty((len(datas), OBS_DIM))
        for i, data in enumerate(datas):
            observe(data, self.ids, out[i])
        return torch.from_numpy(out).to(torch.float32)

    def rollout(
        self, state: mujoco.MjData, actions: np.ndarray, *, return_states: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Observations ``[N, H, 11]`` (float64) after each step of ``actions [N, H, 4]``.

        Every candidate starts from ``state``, which is left unchanged. With ``return_states``
        the result is ``(obs, states)``, ``states [N, H, 25]`` the :func:`full_state` after each
        step (``info["state"]`` of the env); the observations are the same either way.

        The N candidates are split into ``min(workers, N)`` contiguous blocks, one per worker
        thread and ``MjData``; every candidate runs the same steps as with one worker, so the
        result is bit-identical to the serial rollout. One rollout at a time per simulator
        (the workers' ``MjData`` are its own).
        """
        actions = np.asarray(actions)
        if actions.ndim != 3 or actions.shape[-1] != ACT_DIM:
            raise ValueError(
                f"FetchSimulator.rollout: actions must be [N, H, {ACT_DIM}], got {actions.shape}"
            )
        n, h = actions.shape[:2]
        out = np.empty((n, h, OBS_DIM))
        states = np.empty((n, h, STATE_DIM)) if return_states else None
        blocks = max(1, min(self.workers, n))
        bounds = [k * n // blocks for k in range(blocks + 1)]
        m, ids, datas, args = self.model, self.ids, self._datas, (state, actions, out, states)
        futures = [
            self._executor().submit(_rollout_block, m, ids, datas[k], *bounds[k : k + 2], *args)
            for k in range(1, blocks)
        ]
        try:
            _rollout_block(m, ids, datas[0], 0, bounds[1], *args)
        finally:  # never return (or raise) while a worker still writes into its MjData
            wait(futures)
        for future in futures:
            future.result()
        return (out, states) if return_states else out


def _rollout_block(
    m: mujoco.MjModel,
    ids: FetchIds,
    d: mujoco.MjData,
    start: int,
    stop: int,
    state: mujoco.MjData,
    actions: np.ndarray,
    out: np.ndarray,
    states: np.ndarray | None,
) -> None:
    """Candidates ``start .. stop - 1`` of :meth:`FetchSimulator.rollout` on the worker's ``d``.

    A module function, so that no work item keeps the simulator (and its pool) alive.
    """
    for i in range(start, stop):
        mujoco.mj_copyData(d, m, state)
        for t in range(actions.shape[1]):
            step(m, d, ids, actions[i, t])
            observe(d, ids, out[i, t])
            if states is not None:
                full_state(m, d, ids, states[i, t])


class FetchRollout(NamedTuple):
    """Predicted future of N candidates (the rollout protocol).

    Attributes:
        obs: ``[N, H, 11]`` float32 observations o_{t+1} .. o_{t+H}.
        latent: None.
        gates: None.
    """

    obs: torch.Tensor
    latent: None = None
    gates: None = None


class FetchOracle:
    """Ground-truth world model of a live ``FetchPickAndPlacePO-v0`` env.

    ``observe`` snapshots the env's MuJoCo data (the history is not needed); ``rollout``
    simulates every candidate from that snapshot (:meth:`FetchSimulator.rollout`).

    Args:
        env: a ``FetchPickAndPlacePO-v0`` env (wrappers allowed).
        workers: rollout threads of its :class:`FetchSimulator` (None: :func:`default_workers`);
            the predictions are bit-identical for every value.
    """

    model_type = "oracle"

    def __init__(self, env: gym.Env, workers: int | None = None):
        base = env.unwrapped
        if not isinstance(base, FetchPickAndPlacePOEnv):
            raise TypeError(f"FetchOracle needs FetchPickAndPlacePO-v0, got {type(base).__name__}")
        self._env = base
        self.sim = FetchSimulator(base.mj_model, workers=workers)
        self.obs_dim, self.act_dim = OBS_DIM, ACT_DIM

    def close(self) -> None:
        """Stop the simulator's worker threads (:meth:`FetchSimulator.close`)."""
        self.sim.close()

    def observe(self, obs_hist: torch.Tensor, act_hist: torch.Tensor) -> mujoco.MjData:
        """A copy of the env's current MuJoCo data."""
        return self.sim.snapshot(self._env.mj_data)

    @torch.inference_mode()
    def rollout(
        self, o_t: torch.Tensor, action_seqs: torch.Tensor, state: Any = None
    ) -> FetchRollout:
        """Simulate ``action_seqs [N, H, 4]`` from ``state`` (default: the env's present).

        ``state`` is an ``MjData`` (from :meth:`observe` or the env's ``get_state``) or a
        sequence of exactly one.
        """
        if state is None:
            state = self._env.mj_data
        elif not isinstance(state, mujoco.MjData):
            datas = _as_batch(state)
            if len(datas) != 1:
                raise ValueError(
                    f"FetchOracle.rollout: state must be one MjData, got a batch of {len(datas)}"
                )
            state = datas[0]
        actions = action_seqs.detach().cpu().numpy()
        obs = self.sim.rollout(state, actions)
        return FetchRollout(torch.from_numpy(obs).to(torch.float32))


class FetchPickAndPlacePOEnv(gym.Env):
    """``FetchPickAndPlace-v4`` with the 11-dim partial observation of supplement B.5.

    ``info`` after ``reset`` and every ``step``: ``state`` (the full 25-dim observation),
    ``goal`` [3], ``is_success`` (object within 0.05 m of the goal), ``grasped`` (both finger
    geoms touch the object, from MuJoCo contacts), ``contacts`` (right, left).

    Args:
        render_mode: ``None`` or ``"rgb_array"`` (headless with ``MUJOCO_GL=egl``).
        planning: accepted for the task interface; Fetch has one variant.
        width, height: rendered image size.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(
        self,
        render_mode: str | None = None,
        planning: bool = True,
        width: int = 480,
        height: int = 480,
    ):
        with contextlib.redirect_stderr(io.StringIO()):  # its import prints an Adroit notice
            from gymnasium_robotics.envs.fetch.pick_and_place import (
                MujocoFetchPickAndPlaceEnv,
            )

        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self._inner = MujocoFetchPickAndPlaceEnv(
            render_mode=render_mode, width=width, height=height
        )
        self.ids = FetchIds.of(self._inner.model)
        self.observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (OBS_DIM,), np.float64)
        self.action_space = self._inner.action_space
        self._ready = False

    @property
    def mj_model(self) -> mujoco.MjModel:
        """The MuJoCo model."""
        return self._inner.model

    @property
    def mj_data(self) -> mujoco.MjData:
        """The live MuJoCo data (do not modify; the oracle copies it)."""
        return self._inner.data

    @property
    def goal(self) -> np.ndarray:
        """``[3]`` the episode's goal position (metres)."""
        return self._inner.goal.copy()

    def oracle(self, workers: int | None = None) -> FetchOracle:
        """The ground-truth world model of this env, rolling out on ``workers`` threads."""
        return FetchOracle(self, workers=workers)

    def get_state(self) -> mujoco.MjData:
        """The full simulator state now: an exact copy of the MuJoCo data (``mj_copyData``).

        Not ``mj_getState``: a restore from it plus ``mj_forward`` drifts (module docstring).
        """
        if not self._ready:
            raise RuntimeError("FetchPickAndPlacePOEnv: call reset() before get_state()")
        return copy_data(self.mj_model, self.mj_data)

    def set_state(self, state: mujoco.MjData) -> None:
        """Overwrite the live MuJoCo data with ``state`` (from :meth:`get_state`), exactly.

        The goal and the time limit's step count are not part of the state: restore states of
        the present episode.
        """
        if not isinstance(state, mujoco.MjData):
            raise TypeError(
                f"FetchPickAndPlacePOEnv.set_state: state must be a mujoco.MjData, got "
                f"{type(state).__name__}"
            )
        mujoco.mj_copyData(self.mj_data, self.mj_model, state)

    def simulator(self) -> FetchSimulator:
        """The ground-truth simulator of this env (``step``/``observe`` on ``MjData`` states)."""
        return FetchSimulator(self.mj_model)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset the underlying env (object and goal drawn by its own sampler)."""
        super().reset(seed=seed)
        obs, _ = self._inner.reset(seed=seed, options=options)
        self._ready = True
        success = bool(self._inner._is_success(obs["achieved_goal"], obs["desired_goal"]))
        return obs["observation"][:OBS_DIM].copy(), self._info(obs, success)

    def step(self, action):
        """One step (20 substeps); reward 1.0 on success, else 0.0."""
        if not self._ready:
            raise RuntimeError("FetchPickAndPlacePOEnv: call reset() before step()")
        action = np.asarray(action)
        if action.shape != (ACT_DIM,) or not np.all(np.isfinite(action)):
            raise ValueError(
                f"FetchPickAndPlacePOEnv.step: action must be {ACT_DIM} finite values in "
                f"[-1, 1] (larger ones are clipped), got {action.tolist()}"
            )
        obs, _, terminated, truncated, info = self._inner.step(action)
        success = bool(info["is_success"])
        return (
            obs["observation"][:OBS_DIM].copy(),
            float(success),
            terminated,
            truncated,
            (self._info(obs, success)),
        )

    def _info(self, obs: dict[str, np.ndarray], success: bool) -> dict[str, Any]:
        right, left = finger_contacts(self.mj_data, self.ids)
        return {
            "state": obs["observation"].copy(),
            "goal": obs["desired_goal"].copy(),
            "is_success": success,
            "grasped": right and left,
            "contacts": (right, left),
        }

    def render(self):
        """An RGB image of the scene (the goal drawn as the env's red target)."""
        if self.render_mode is None:
            raise ValueError("FetchPickAndPlacePO-v0: render() needs render_mode='rgb_array'")
        return self._inner.render()

    def close(self):
        """Free the renderer."""
        self._inner.close()
