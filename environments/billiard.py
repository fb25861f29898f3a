"""Billiard Ball on MuJoCo (GateL0RD supplement B.2, Sec. 6.1).

A ball is shot across a low-friction pool table and observed only by its position; there are no
actions. Its velocity is hidden: a world model must infer it from the first observations, keep
it while the ball rolls straight and change it at a cushion. The authors simulated the scene in
ODE and did not release it, so this one is our own MuJoCo scene (:func:`scene_xml`).

## The scene and why these numbers
- Table 2 m x 1 m (:data:`TABLE_HALF` 1.0 x 0.5 m), ball radius 3 cm, mass 0.17 kg (a pool ball).
- The ball has three slide joints (x, y, z) and no rotation, so it *slides*: its contacts with
  the cloth and the cushions are frictionless (``condim=1``) and a cushion reflects it with
  angle in = angle out. The x/y joints carry a viscous :data:`DAMPING` of 0.02 N s/m, the
  "low rolling friction": the speed decays as exp(-t * 0.02 / 0.17), i.e. by 21% over a 2 s
  sequence, smoothly and monotonically.
- Cushions are elastic: ball-cushion contacts are explicit pairs with a direct-form
  ``solref`` (stiffness 1e5, damping 6) and last ~5 timesteps (10 ms, under one observation
  step). The restitution depends on where the contact starts within a 2 ms step: measured
  0.948-1.0005 over 20 contact timings at 0.3-2 m/s (tests pin [0.94, 1.01]; >= 0.95 and angle
  out = angle in within 1 degree for the fixed 30 and 45 degree shots of the tests).
- Six pockets: the cloth is five boxes that leave square openings (side :data:`POCKET` = 0.1 m)
  at the four corners and 0.2 m wide openings in the middle of the long cushions. A ball whose
  centre passes over an opening falls (gravity) 0.1 m into a cavity closed by the cloth boxes'
  sides and the cushions, whose floor has friction 1: it drops and stays. ``pocketed`` is set
  once the ball's centre is below the cloth by more than its radius.
- One observation step is :data:`SUBSTEPS` = 20 MuJoCo steps of 2 ms (0.04 s), so a 50-step
  sequence lasts 2 s. Shots start at least 0.15 m inside the cushions in a uniform direction
  with a speed in :data:`SPEED_RANGE` = [0.25, 2.0) m/s: 0.5-4 m of travel (the dataset's
  collision and pocket statistics: docs/billiard.md).

## Observation, events
Observation: the ball position scaled into [-1, 1]^2 (x / 1.0, y / 0.5). ``info``: the
``velocity`` (m/s), ``collision`` (a cushion contact during the step that led to this
observation, read from MuJoCo touch sensors on the cushions, only while the ball is on the
table) and ``pocketed``. :func:`simulate` runs many shots at once with ``mujoco.rollout``; the
env and it give the same trajectories (tested).

Symbols: N = shots, T = observation steps.
"""

from __future__ import annotations

import functools
import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede importing mujoco

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402
from mujoco import rollout as mj_rollout  # noqa: E402

from core.worlds import get_world  # noqa: E402

TABLE_HALF = (1.0, 0.5)  # metres: the cloth is [-1, 1] x [-0.5, 0.5]
BALL_RADIUS = 0.03  # m
BALL_MASS = 0.17  # kg
DAMPING = 0.02  # N s / m on the x and y slide joints
POCKET = 0.1  # m: side of the corner openings, half the width of the side openings
POCKET_DEPTH = 0.1  # m: the cavity below a pocket opening
CUSHION_WIDTH = 0.1  # m
CUSHION_SOLREF = (-100000.0, -6.0)  # direct form: stiffness, damping of ball-cushion contacts
TIMESTEP = 0.002  # s per MuJoCo step
SUBSTEPS = 20  # MuJoCo steps per observation step (0.04 s)
SPEED_RANGE = (0.25, 2.0)  # m/s, initial speed
START_MARGIN = 0.15  # m: shots start this far inside the cushions
STEPS = get_world("billiard").dataset("billiard").steps  # per sequence (supplement B.2)
OBS_DIM, ACT_DIM = get_world("billiard").obs_dim, get_world("billiard").act_dim  # core.worlds
_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


def scene_xml() -> str:
    """The MJCF of the table, its pockets, cushions (with touch sensors) and the ball."""
    w, h = TABLE_HALF
    p, depth, c, r = POCKET, POCKET_DEPTH, CUSHION_WIDTH / 2, BALL_RADIUS

    def cloth(name: str, x0: float, x1: float, y0: float, y1: float) -> str:
        return (f'<geom name="{name}" class="cloth" pos="{(x0 + x1) / 2} {(y0 + y1) / 2} '
                f'{-depth / 2}" size="{(x1 - x0) / 2} {(y1 - y0) / 2} {depth / 2}"/>')

    cloths = [cloth("cloth", -w, w, -h + p, h - p)]
    for side, sign in (("north", 1), ("south", -1)):
        y0, y1 = sorted((sign * (h - p), sign * h))
        cloths += [cloth(f"cloth_{side}_west", -w + p, -p, y0, y1),
                   cloth(f"cloth_{side}_east", p, w - p, y0, y1)]
    cushions = {  # name: centre x, y and half sizes x, y
        "cushion_east": (w + c, 0.0, c, h + 2 * c), "cushion_west": (-w - c, 0.0, c, h + 2 * c),
        "cushion_north": (0.0, h + c, w, c), "cushion_south": (0.0, -h - c, w, c),
    }  # fmt: skip
    bodies = "".join(
        f'<body name="{n}" pos="{x} {y} 0"><geom name="{n}" class="cushion" size="{sx} {sy} '
        f'{depth}"/><site name="{n}" type="box" size="{sx + 0.005} {sy + 0.005} {depth + 0.005}" '
        f'rgba="0 0 0 0"/></body>' for n, (x, y, sx, sy) in cushions.items()
    )
    k, b = CUSHION_SOLREF
    pairs = "".join(f'<pair geom1="ball" geom2="{n}" condim="1" solref="{k} {b}"/>'
                    for n in cushions)
    sensors = "".join(f'<touch name="{n}" site="{n}"/>' for n in cushions)
    return f"""<mujoco model="billiard">
  <option timestep="{TIMESTEP}" gravity="0 0 -9.81" integrator="implicitfast"/>
  <visual><global offwidth="640" offheight="360"/></visual>
  <default>
    <default class="cloth"><geom type="box" condim="1" contype="1" conaffinity="1"
      rgba="0.1 0.45 0.2 1"/></default>
    <default class="cushion"><geom type="box" condim="1" contype="2" conaffinity="2"
      rgba="0.35 0.2 0.1 1"/></default>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <camera name="top" pos="0 0 2.6" xyaxes="1 0 0 0 1 0" fovy="30"/>
    <geom name="pocket_floor" type="plane" pos="0 0 {-depth}" size="{w + 1} {h + 1} 0.1"
      condim="3" friction="1 0.005 0.0001" contype="1" conaffinity="1" rgba="0.05 0.05 0.05 1"/>
    {"".join(cloths)}
    {bodies}
    <body name="ball" pos="0 0 {r}">
      <joint name="x" type="slide" axis="1 0 0" damping="{DAMPING}"/>
      <joint name="y" type="slide" axis="0 1 0" damping="{DAMPING}"/>
      <joint name="z" type="slide" axis="0 0 1"/>
      <geom name="ball" type="sphere" size="{r}" mass="{BALL_MASS}" condim="1" contype="1"
        conaffinity="1" rgba="0.95 0.95 0.9 1"/>
    </body>
  </worldbody>
  <contact>{pairs}</contact>
  <sensor>{sensors}</sensor>
</mujoco>"""


@functools.cache
def load_model() -> mujoco.MjModel:
    """The compiled scene (cached; treat it as read-only)."""
    return mujoco.MjModel.from_xml_string(scene_xml())


def sample_shots(rng: np.random.Generator, n: int,
                 speeds: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Random shots: positions, directions and speeds.

    Positions are uniform :data:`START_MARGIN` inside the cushions, directions uniform, speeds
    uniform in :data:`SPEED_RANGE` (or the given ``speeds`` [N]).

    Returns:
        (position [N, 2], velocity [N, 2]) in m and m/s, float64.
    """
    w, h = TABLE_HALF
    m = START_MARGIN
    position = rng.uniform([-w + m, -h + m], [w - m, h - m], size=(n, 2))
    angle = rng.uniform(0.0, 2.0 * np.pi, size=n)
    speed = rng.uniform(*SPEED_RANGE, size=n) if speeds is None else np.asarray(speeds, float)
    velocity = speed[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    return position, velocity


def to_obs(position: np.ndarray) -> np.ndarray:
    """Ball position(s) [..., 2] in m -> observation units in [-1, 1], float32."""
    scaled = np.asarray(position)[..., :2] / np.asarray(TABLE_HALF)
    return np.clip(scaled, -1.0, 1.0).astype(np.float32)


def _initial_states(model: mujoco.MjModel, position: np.ndarray,
                    velocity: np.ndarray) -> np.ndarray:
    """Full physics states [N, nstate] of the ball resting on the cloth at the shots."""
    data = mujoco.MjData(model)
    states = np.empty((len(position), mujoco.mj_stateSize(model, _STATE_SPEC)))
    for i, (p, v) in enumerate(zip(position, velocity, strict=True)):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = (p[0], p[1], 0.0)
        data.qvel[:] = (v[0], v[1], 0.0)
        mujoco.mj_getState(model, data, states[i], _STATE_SPEC)
    return states


def _dropped(qpos_z: np.ndarray | float) -> np.ndarray | bool:
    """The ball's centre is below the cloth by more than its radius: it fell into a pocket."""
    return qpos_z < -BALL_RADIUS


def _events(qpos_z: np.ndarray, touch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per MuJoCo step: pocketed (sticky) and cushion contact on the table, both [..., n]."""
    pocketed = np.maximum.accumulate(_dropped(qpos_z), axis=-1)
    return pocketed, touch & ~pocketed


def simulate(position: np.ndarray, velocity: np.ndarray, steps: int = STEPS,
             threads: int | None = None, chunk: int = 2048) -> dict[str, np.ndarray]:
    """Roll out N shots with ``mujoco.rollout`` (no actions: every shot is independent).

    Args:
        position: [N, 2] initial ball positions (m).
        velocity: [N, 2] initial velocities (m/s).
        steps: observation steps T (each :data:`SUBSTEPS` MuJoCo steps).
        threads: rollout threads (default: the CPUs of this process).
        chunk: shots per rollout call (bounds the memory of the per-substep states).

    Returns:
        ``obs`` float32 [N, T+1, 2]; ``position``, ``velocity`` float32 [N, T+1, 2] (m, m/s);
        ``collision`` and ``pocketed`` bool [N, T+1] aligned with ``obs`` (``collision[:, t]``:
        a cushion contact during the step that led to o_t; False at t = 0).
    """
    model = load_model()
    threads = threads or len(os.sched_getaffinity(0))
    datas = [mujoco.MjData(model) for _ in range(threads)]
    n, sub = len(position), steps * SUBSTEPS
    qpos = np.empty((n, steps + 1, 3))
    qvel = np.empty((n, steps + 1, 3))
    touch = np.zeros((n, steps + 1), dtype=bool)
    pocketed = np.zeros((n, steps + 1), dtype=bool)
    for start in range(0, n, chunk):
        sl = slice(start, min(start + chunk, n))
        init = _initial_states(model, position[sl], velocity[sl])
        # state [n, sub, nstate] after each MuJoCo step: time, qpos (3), qvel (3), ...
        state, sensor = mj_rollout.rollout(model, datas, init, nstep=sub)
        ends = state[:, SUBSTEPS - 1 :: SUBSTEPS]  # after each observation step
        qpos[sl, 0], qvel[sl, 0] = init[:, 1:4], init[:, 4:7]
        qpos[sl, 1:], qvel[sl, 1:] = ends[:, :, 1:4], ends[:, :, 4:7]
        contact = (sensor > 0).any(axis=-1)  # [n, sub]: after each MuJoCo step
        pocketed_sub, on_table = _events(state[:, :, 3], contact)  # as the env, per MuJoCo step
        touch[sl, 1:] = on_table.reshape(-1, steps, SUBSTEPS).any(axis=-1)
        pocketed[sl, 1:] = pocketed_sub[:, SUBSTEPS - 1 :: SUBSTEPS]
    return {
        "obs": to_obs(qpos[:, :, :2]),
        "position": qpos[:, :, :2].astype(np.float32),
        "velocity": qvel[:, :, :2].astype(np.float32),
        "collision": touch,
        "pocketed": pocketed,
    }


class BilliardBallEnv(gym.Env):
    """Billiard Ball: a ball shot across a pool table, observed by its position only.

    ## Description
    At reset the ball is shot (random position, direction and speed; or ``options``
    ``position`` / ``velocity`` in m and m/s). Every step advances the MuJoCo scene by 20 steps
    of 2 ms; the ball slides, loses speed slowly through viscous damping, reflects at the
    elastic cushions and drops into a pocket, where it stays. See the module docstring for the
    physical parameters and why they were chosen.

    ## Action Space
    ``Box(-1, 1, (0,), float32)``: there are no actions; ``step`` takes an empty array (or
    ``None``).

    ## Observation Space
    ``Box(-1, 1, (2,), float32)``: the ball position, x / 1.0 m and y / 0.5 m.

    ## Hidden state, info
    ``velocity`` (m/s), ``position`` (m), ``collision`` (a cushion contact during this step,
    MuJoCo touch sensors, only on the table), ``pocketed``.

    ## Rewards
    Always 0 (a prediction benchmark, not a control task).

    ## Episode End
    Never terminates; registered with a 50-step time limit.

    >>> import gymnasium as gym, environments
    >>> env = gym.make("BilliardBall-v0")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, env.action_space.shape
    ((2,), (0,))
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(self, render_mode: str | None = None, width: int = 640, height: int = 360):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.action_space = spaces.Box(-1.0, 1.0, (ACT_DIM,), dtype=np.float32)
        self.observation_space = spaces.Box(-1.0, 1.0, (OBS_DIM,), dtype=np.float32)
        self.model = load_model()
        self.data = mujoco.MjData(self.model)
        self._size = (width, height)
        self._renderer = None
        self._pocketed = False
        self._collision = False
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Shoot the ball; draws only from ``self.np_random`` (unless ``options`` fix the shot)."""
        super().reset(seed=seed)
        options = options or {}
        position, velocity = sample_shots(self.np_random, 1)
        if "position" in options:
            position = self._vector(options["position"], "position")
        if "velocity" in options:
            velocity = self._vector(options["velocity"], "velocity")
        state = _initial_states(self.model, position, velocity)[0]
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_setState(self.model, self.data, state, _STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)  # geom poses for render() before a step
        self._pocketed = self._collision = False
        self._started = True
        return self._obs(), self._info()

    @staticmethod
    def _vector(value: Any, name: str) -> np.ndarray:
        arr = np.asarray(value, dtype=float)
        if arr.shape != (2,) or not np.isfinite(arr).all():
            raise ValueError(f"BilliardBall-v0: options[{name!r}] must be 2 finite numbers, "
                             f"got {value!r}")
        return arr[None]

    def step(self, action=None):
        """Advance the scene by one observation step (:data:`SUBSTEPS` MuJoCo steps)."""
        if not self._started:
            raise RuntimeError("BilliardBall-v0: call reset() before step()")
        if action is not None and np.asarray(action).size != 0:
            raise ValueError(f"BilliardBall-v0 has no actions: step() takes an empty array or "
                             f"None, got shape {np.shape(action)}")
        collision = False
        for _ in range(SUBSTEPS):
            mujoco.mj_step(self.model, self.data)
            self._pocketed |= bool(_dropped(self.data.qpos[2]))
            collision |= bool((self.data.sensordata > 0).any()) and not self._pocketed
        self._collision = collision
        return self._obs(), 0.0, False, False, self._info()

    def _obs(self) -> np.ndarray:
        return to_obs(self.data.qpos[:2])

    def _info(self) -> dict[str, Any]:
        return {
            "position": self.data.qpos[:2].copy(),
            "velocity": self.data.qvel[:2].copy(),
            "collision": self._collision,
            "pocketed": self._pocketed,
        }

    def render(self):
        """Top view of the table (``render_mode="rgb_array"``, headless with ``MUJOCO_GL``)."""
        if self.render_mode is None:
            raise ValueError("BilliardBall-v0: render() needs render_mode='rgb_array'")
        if self._renderer is None:
            width, height = self._size
            self._renderer = mujoco.Renderer(self.model, height=height, width=width)
        self._renderer.update_scene(self.data, camera="top")
        return self._renderer.render()

    def close(self):
        """Free the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
