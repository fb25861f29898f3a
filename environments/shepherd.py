"""Shepherd (GateL0RD supplement B.4).

An agent must catch a sheep with a portable cage. The sheep falls from the top of a stable;
behind a wall of per-episode height it is occluded and waits at the closed gate. Touching the
lever opens the gate for good, and the sheep reappears just below the gate at the same x and
keeps falling at its own speed until it lands in the cage or on the bottom border.

Hidden from the observation: the occluded sheep (position and that it waits), whether the gate
is open, whether the cage is carried, and the sheep's speed.

Symbols: N = batch of parallel worlds.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from core.worlds import get_world
from environments import _render
from environments._geometry import (
    DTYPE,
    clip_box_np,
    clip_box_torch,
    validate_action,
    within_np,
    within_torch,
)

FIELD = ((-0.95, 2.95), (-0.95, -0.05))  # agent and cage, arena units
SHEEP_X = (1.5, 2.5)  # start x range; x never changes
SHEEP_START_Y = 0.95
RELEASE_Y = -0.05  # where a released sheep reappears, just below the gate (y = 0)
BOTTOM_Y = -0.95
GATE_X = (1.05, 2.95)  # the stable spans these x; the gate is its floor at y = 0
WALL_HEIGHT = (0.35, 0.65)
SHEEP_SPEED = (0.015, 0.035)  # per-episode speed range, arena units per step
CONSTANT_SHEEP_SPEED = 0.025  # the released code's constant speed (option)
LEVER = (-0.85, 0.0)
LEVER_RADIUS = 0.2
CAGE_RADIUS = 0.1  # grasp and catch distance
STEP_SIZE = 0.1
PLANNING_SCALE = 1.5
PLANNING_START_X = 2.9
MASK = (0.0, 1.5)  # observation of an occluded sheep, observation units
OBS_DIM, ACT_DIM = get_world("shepherd").obs_dim, get_world("shepherd").act_dim  # core.worlds


class ShepherdState(NamedTuple):
    """Full state of N worlds (float32 / bool tensors).

    Attributes:
        agent: [N, 2] agent position.
        cage: [N, 2] cage position.
        sheep: [N, 2] true sheep position (also while occluded).
        speed: [N] sheep speed per step.
        wall: [N] wall height.
        gate_open: [N] bool, gate opened by the lever.
        carried: [N] bool, cage held by the agent.
        caught: [N] bool, sheep in the cage.
    """

    agent: torch.Tensor
    cage: torch.Tensor
    sheep: torch.Tensor
    speed: torch.Tensor
    wall: torch.Tensor
    gate_open: torch.Tensor
    carried: torch.Tensor
    caught: torch.Tensor


def _to_obs_np(p: np.ndarray) -> np.ndarray:
    return np.array([(p[0] - DTYPE(1.0)) * DTYPE(0.5), p[1]], dtype=DTYPE)


def _to_obs_torch(p: torch.Tensor) -> torch.Tensor:
    return torch.stack([(p[..., 0] - 1.0) * 0.5, p[..., 1]], dim=-1)


class ShepherdSimulator:
    """Batched torch twin of :class:`ShepherdEnv` (the ground-truth ``oracle``).

    Args:
        lever_radius: agent-lever distance that opens the gate.
        cage_radius: distance for grasping the cage and for catching the sheep.
    """

    obs_dim = OBS_DIM
    act_dim = ACT_DIM

    def __init__(self, lever_radius: float = LEVER_RADIUS, cage_radius: float = CAGE_RADIUS):
        self.lever_radius = lever_radius
        self.cage_radius = cage_radius

    def step(self, s: ShepherdState, action: torch.Tensor) -> ShepherdState:
        """Advance every world by one step (order as in :meth:`ShepherdEnv.step`).

        Args:
            s: current state, batch N or 1 (broadcast over the actions).
            action: [N, 3] actions in [-1, 1].
        """
        a = action.clamp(-1.0, 1.0).to(s.agent.dtype)
        n = a.shape[0]
        move = STEP_SIZE * a[:, :2]
        agent = clip_box_torch(s.agent + move, FIELD)
        carried = s.carried.expand(n)
        cage = torch.where(
            carried[:, None], clip_box_torch(s.cage + move, FIELD), s.cage.expand(n, 2)
        )
        sheep = self._move_sheep(s, n)
        gate_open = s.gate_open | within_torch(agent, agent.new_tensor(LEVER), self.lever_radius)
        grasp = a[:, 2] > 0
        carried = grasp & (carried | within_torch(agent, cage, self.cage_radius))
        released = sheep[:, 1] < 0.0
        near = within_torch(cage, sheep, self.cage_radius)
        caught = s.caught | (~carried & gate_open & released & near)
        return ShepherdState(
            agent, cage, sheep, s.speed.expand(n), s.wall.expand(n), gate_open, carried, caught
        )

    @staticmethod
    def _move_sheep(s: ShepherdState, n: int) -> torch.Tensor:
        x, y = s.sheep[..., 0].expand(n), s.sheep[..., 1].expand(n)
        speed, wall = s.speed.expand(n), s.wall.expand(n)
        released = y < 0.0
        fallen = y - speed
        in_stable = torch.clamp(fallen, min=0.0)  # waits at the gate while it is closed
        through_gate = (~released) & (in_stable < wall) & s.gate_open.expand(n)
        new_y = torch.where(released, torch.clamp(fallen, min=BOTTOM_Y), in_stable)
        new_y = torch.where(through_gate, new_y.new_tensor(RELEASE_Y), new_y)
        new_y = torch.where(s.caught.expand(n), y, new_y)
        return torch.stack([x, new_y], dim=-1)

    @staticmethod
    def visible(s: ShepherdState) -> torch.Tensor:
        """``[N]`` bool: the sheep is above the wall or already released."""
        y = s.sheep[..., 1]
        return (y >= s.wall) | (y < 0.0)

    @classmethod
    def observe(cls, s: ShepherdState) -> torch.Tensor:
        """Observation ``[N, 7]``: agent, sheep (or the mask), cage, wall height."""
        sheep = _to_obs_torch(s.sheep)
        mask = sheep.new_tensor(MASK).expand_as(sheep)
        sheep = torch.where(cls.visible(s)[:, None], sheep, mask)
        return torch.cat(
            [_to_obs_torch(s.agent), sheep, _to_obs_torch(s.cage), s.wall[:, None]], dim=-1
        )


class ShepherdEnv(gym.Env):
    """Shepherd: open the gate with the lever and catch the sheep in the cage.

    ## Description
    Per step, in this order: the agent moves by ``0.1 * a[0:2]`` (a carried cage by the same
    commanded displacement), both clipped to the field; the sheep falls by its speed; the gate
    opens for good if the agent is within ``lever_radius`` of the lever at (-0.85, 0); the cage is
    grasped if ``a[2] > 0`` and the agent is within ``cage_radius`` of it (kept while
    ``a[2] > 0``, dropped when ``a[2] <= 0``); the sheep is caught if the cage is not carried, the
    gate is open, the sheep has left the stable (y < 0) and the cage is within ``cage_radius``
    of it. In the stable (y >= 0) the
    sheep is hidden once it falls below the wall height and waits at the closed gate; one step
    after the gate has opened it reappears at y = -0.05 with the same x and keeps falling at its
    speed down to y = -0.95. A caught sheep stops.

    ## Hidden state
    ``gate_open``, ``cage_carried``, ``caught`` and ``sheep_visible`` (in ``info``); the occluded
    sheep's position and its speed.

    ## Action Space
    ``Box(-1, 1, (3,), float32)``: agent displacement (x, y) times 0.1, and grasp (``a[2] > 0``).

    ## Observation Space
    Positions are scaled into [-1, 1]: x_obs = (x - 1) / 2, y_obs = y.

    | Num | Observation  | Min    | Max    | Unit              |
    |-----|--------------|--------|--------|-------------------|
    | 0   | agent x      | -0.975 | 0.975  | observation units |
    | 1   | agent y      | -0.95  | -0.05  | observation units |
    | 2   | sheep x      | 0.0    | 0.75   | (0.0 when masked) |
    | 3   | sheep y      | -0.95  | 1.5    | (1.5 when masked) |
    | 4   | cage x       | -0.975 | 0.975  | observation units |
    | 5   | cage y       | -0.95  | -0.05  | observation units |
    | 6   | wall height  | 0.35   | 0.65   | arena units       |

    An occluded sheep reads as the mask (0.0, 1.5), outside the range of real coordinates and
    above the gate. The space is ``Box(-1, 1)`` except index 3, whose upper bound is 1.5.

    ## Rewards
    1.0 on every step the sheep is caught, else 0.0.

    ## Starting State
    Agent and cage uniform in the field, cage not carried; sheep at x ~ U[1.5, 2.5), y = 0.95;
    wall height ~ U[0.35, 0.65); sheep speed ~ U[0.015, 0.035) (``constant_speed=True``: 0.025).
    Planning variant (``planning=True``): the agent starts at x = 2.9 holding the cage, and the
    lever and cage radii are x1.5 (supplement B.4).

    ## Episode End
    Never terminates (the caught sheep stays caught; ``info["caught"]``); registered with a
    100-step time limit.

    >>> import gymnasium as gym, environments
    >>> env = gym.make("Shepherd-v0")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, info["gate_open"]
    ((7,), False)

    ## Version History
    * v0: initial version (a sheep waiting behind the just-opened gate is caught only once it
      has reappeared below the gate).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        render_mode: str | None = None,
        planning: bool = False,
        lever_radius: float | None = None,
        cage_radius: float | None = None,
        constant_speed: bool = False,
    ):
        scale = PLANNING_SCALE if planning else 1.0
        self.planning = planning
        self.lever_radius = LEVER_RADIUS * scale if lever_radius is None else lever_radius
        self.cage_radius = CAGE_RADIUS * scale if cage_radius is None else cage_radius
        self.constant_speed = constant_speed
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.action_space = spaces.Box(-1.0, 1.0, (ACT_DIM,), dtype=np.float32)
        high = np.ones(OBS_DIM, dtype=np.float32)
        high[3] = MASK[1]
        self.observation_space = spaces.Box(-np.ones(OBS_DIM, dtype=np.float32), high)
        self._s: dict[str, Any] | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; draws only from ``self.np_random``."""
        super().reset(seed=seed)
        r = self.np_random
        (fx0, fx1), (fy0, fy1) = FIELD
        agent = r.uniform([fx0, fy0], [fx1, fy1]).astype(DTYPE)
        cage = r.uniform([fx0, fy0], [fx1, fy1]).astype(DTYPE)
        sheep = np.array([r.uniform(*SHEEP_X), SHEEP_START_Y], dtype=DTYPE)
        wall = DTYPE(r.uniform(*WALL_HEIGHT))
        speed = DTYPE(CONSTANT_SHEEP_SPEED if self.constant_speed else r.uniform(*SHEEP_SPEED))
        carried = False
        if self.planning:
            agent[0] = DTYPE(PLANNING_START_X)
            cage = agent.copy()
            carried = True
        self._s = dict(
            agent=agent, cage=cage, sheep=sheep, speed=speed, wall=wall,
            gate_open=False, carried=carried, caught=False,
        )  # fmt: skip
        return self._obs(), self._info()

    def step(self, action):
        """Advance the world by one step; see the class docstring for the order."""
        if self._s is None:
            raise RuntimeError("ShepherdEnv: call reset() before step()")
        a = validate_action("ShepherdEnv", action, ACT_DIM)
        s = self._s
        move = DTYPE(STEP_SIZE) * a[:2]
        s["agent"] = clip_box_np(s["agent"] + move, FIELD)
        if s["carried"]:
            s["cage"] = clip_box_np(s["cage"] + move, FIELD)
        s["sheep"] = self._move_sheep(s)
        if within_np(s["agent"], np.array(LEVER, dtype=DTYPE), self.lever_radius):
            s["gate_open"] = True
        grasp = bool(a[2] > 0)
        s["carried"] = grasp and (
            s["carried"] or within_np(s["agent"], s["cage"], self.cage_radius)
        )
        released = s["sheep"][1] < 0.0
        near = within_np(s["cage"], s["sheep"], self.cage_radius)
        if not s["carried"] and s["gate_open"] and released and near:
            s["caught"] = True
        return self._obs(), float(s["caught"]), False, False, self._info()

    @staticmethod
    def _move_sheep(s: dict[str, Any]) -> np.ndarray:
        x, y = s["sheep"]
        if s["caught"]:
            return np.array([x, y], dtype=DTYPE)
        fallen = y - s["speed"]
        if y < 0.0:  # released: fall to the bottom border
            return np.array([x, max(fallen, DTYPE(BOTTOM_Y))], dtype=DTYPE)
        in_stable = max(fallen, DTYPE(0.0))  # waits at the gate while it is closed
        if in_stable < s["wall"] and s["gate_open"]:
            return np.array([x, RELEASE_Y], dtype=DTYPE)
        return np.array([x, in_stable], dtype=DTYPE)

    def render(self):
        """Return an RGB array of field, stable, wall, gate, lever, agent, cage and sheep."""
        if self.render_mode != "rgb_array":
            gym.logger.warn("ShepherdEnv.render: render_mode is not 'rgb_array'")
            return None
        c = _render.Canvas((-1.0, 3.0), (-1.0, 1.0), pixels_per_unit=100)
        c.rect(-1.0, -1.0, 3.0, 1.0, _render.DARK)
        c.rect(*(FIELD[0][0], FIELD[1][0]), *(FIELD[0][1], FIELD[1][1]), _render.WHITE)
        c.rect(GATE_X[0], 0.0, GATE_X[1], 0.95, _render.WHITE)  # the stable
        if self._s is None:
            return c.image
        s = self._s
        # green: where the planning cost is not clipped (below the gate)
        c.rect(GATE_X[0], FIELD[1][0], GATE_X[1], FIELD[1][1], _render.LIGHT_GREEN)
        c.rect(GATE_X[0], 0.0, GATE_X[1], float(s["wall"]), _render.ORANGE)  # the wall
        gate_color = _render.WHITE if s["gate_open"] else _render.BROWN
        c.rect(GATE_X[0], -0.05, GATE_X[1], 0.0, gate_color)
        c.disc(*LEVER, self.lever_radius, _render.YELLOW if not s["gate_open"] else _render.ORANGE)
        c.cross(*LEVER, 0.05, _render.DARK)
        c.cross(float(s["sheep"][0]), RELEASE_Y, 0.04, _render.GREY)  # reappearance point
        c.ring(*s["cage"], self.cage_radius, _render.PURPLE, width=0.02)
        c.disc(*s["agent"], 0.05, _render.PINK)
        visible = s["sheep"][1] >= s["wall"] or s["sheep"][1] < 0.0
        c.disc(*s["sheep"], 0.045, _render.CYAN if visible else _render.BLUE)
        return c.image

    def get_state(self) -> ShepherdState:
        """The full state as a batch-1 :class:`ShepherdState` (for the ground-truth simulator)."""
        if self._s is None:
            raise RuntimeError("ShepherdEnv: call reset() before get_state()")
        s = self._s
        return ShepherdState(
            torch.from_numpy(s["agent"].copy())[None],
            torch.from_numpy(s["cage"].copy())[None],
            torch.from_numpy(s["sheep"].copy())[None],
            torch.tensor([s["speed"]], dtype=torch.float32),
            torch.tensor([s["wall"]], dtype=torch.float32),
            torch.tensor([s["gate_open"]]),
            torch.tensor([s["carried"]]),
            torch.tensor([s["caught"]]),
        )

    def set_state(self, state: ShepherdState) -> None:
        """Overwrite the full state from a batch-1 :class:`ShepherdState` (scenarios, tests)."""

        def vec(t):
            return t[0].numpy().astype(DTYPE).copy()

        self._s = dict(
            agent=vec(state.agent), cage=vec(state.cage), sheep=vec(state.sheep),
            speed=DTYPE(state.speed[0]), wall=DTYPE(state.wall[0]),
            gate_open=bool(state.gate_open[0]), carried=bool(state.carried[0]),
            caught=bool(state.caught[0]),
        )  # fmt: skip

    def simulator(self) -> ShepherdSimulator:
        """A batched simulator with this env's thresholds."""
        return ShepherdSimulator(self.lever_radius, self.cage_radius)

    def _visible(self) -> bool:
        y = self._s["sheep"][1]
        return bool(y >= self._s["wall"] or y < 0.0)

    def _obs(self) -> np.ndarray:
        s = self._s
        sheep = _to_obs_np(s["sheep"]) if self._visible() else np.array(MASK, dtype=DTYPE)
        return np.concatenate(
            [_to_obs_np(s["agent"]), sheep, _to_obs_np(s["cage"]), np.array([s["wall"]], DTYPE)]
        )

    def _info(self) -> dict[str, Any]:
        s = self._s
        return {
            "gate_open": bool(s["gate_open"]),
            "cage_carried": bool(s["carried"]),
            "caught": bool(s["caught"]),
            "sheep_visible": self._visible(),
            "success": bool(s["caught"]),
        }
