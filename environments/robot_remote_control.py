"""Robot Remote Control (GateL0RD supplement B.3).

An agent moves in its room; once it has touched the computer it also remote-controls a robot
in the room next door. Whether the robot is controlled is *hidden*: the observation shows only
the two positions, so a world model must infer and remember the control event.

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

AGENT_ROOM = ((-0.95, 0.95), (-0.95, 0.95))  # (x range, y range), arena units
ROBOT_ROOM = ((1.05, 2.95), (-0.95, 0.95))
COMPUTER = (0.5, 0.5)
GOAL = (2.5, -0.5)
STEP_SIZE = 0.1  # displacement per unit action, arena units per step
CONTROL_RADIUS = 0.1  # agent-computer distance that starts control
GOAL_RADIUS = 0.1
PLANNING_SCALE = 1.5  # planning variant: both radii x1.5 (supplement B.3)
OBS_DIM, ACT_DIM = get_world("rrc").obs_dim, get_world("rrc").act_dim  # core.worlds


class RRCState(NamedTuple):
    """Full (partly hidden) state of N worlds, float32 tensors.

    Attributes:
        agent: [N, 2] agent position.
        robot: [N, 2] robot position.
        controlled: [N] bool, whether the agent controls the robot (hidden).
    """

    agent: torch.Tensor
    robot: torch.Tensor
    controlled: torch.Tensor


class RRCSimulator:
    """Batched torch twin of :class:`RobotRemoteControlEnv` (the ground-truth ``oracle``).

    Args:
        control_radius: agent-computer distance below which control starts.
        goal_radius: robot-goal distance that counts as success.
    """

    obs_dim = OBS_DIM
    act_dim = ACT_DIM

    def __init__(self, control_radius: float = CONTROL_RADIUS, goal_radius: float = GOAL_RADIUS):
        self.control_radius = control_radius
        self.goal_radius = goal_radius

    def step(self, state: RRCState, action: torch.Tensor) -> RRCState:
        """Advance every world by one step.

        Args:
            state: current state, batch N (or 1, broadcast over the actions).
            action: [N, 2] actions in [-1, 1].

        Returns:
            The next state, batch N.
        """
        move = STEP_SIZE * action.clamp(-1.0, 1.0).to(state.agent.dtype)
        agent = clip_box_torch(state.agent + move, AGENT_ROOM)
        computer = agent.new_tensor(COMPUTER)
        controlled = state.controlled | within_torch(agent, computer, self.control_radius)
        moved_robot = clip_box_torch(state.robot + move, ROBOT_ROOM)
        robot = torch.where(controlled[:, None], moved_robot, state.robot.expand_as(moved_robot))
        return RRCState(agent, robot, controlled)

    @staticmethod
    def observe(state: RRCState) -> torch.Tensor:
        """Observation ``[N, 4]``: agent x, agent y, robot x - 2, robot y."""
        offset = state.robot.new_tensor([2.0, 0.0])
        return torch.cat([state.agent, state.robot - offset], dim=-1)

    def sample_initial(self, n: int, generator: torch.Generator) -> RRCState:
        """Random start states: agent in its room, robot in its room, no control."""
        u = torch.rand(n, 4, generator=generator) * 2.0 - 1.0  # [N, 4] in [-1, 1)
        agent = clip_box_torch(u[:, :2], AGENT_ROOM)
        robot = clip_box_torch(u[:, 2:] + u.new_tensor([2.0, 0.0]), ROBOT_ROOM)
        return RRCState(agent, robot, torch.zeros(n, dtype=torch.bool))

    def goal_distance(self, state: RRCState) -> torch.Tensor:
        """Robot-goal distance ``[N]``."""
        return (state.robot - state.robot.new_tensor(GOAL)).norm(dim=-1)


class RobotRemoteControlEnv(gym.Env):
    """Robot Remote Control: reach the computer to steer a robot in the next room.

    ## Description
    The agent moves through its room by ``0.1 * a`` per step. When it comes closer than
    ``control_radius`` to the computer at (0.5, 0.5), it starts to control the robot in the room
    to the right: from then on (for the rest of the episode, including the step of onset) the
    robot moves by the same commanded displacement ``0.1 * a`` - also when the agent itself is
    stopped by a wall - clipped to the robot's room. The goal area is centred at (2.5, -0.5).

    ## Hidden state
    ``controlled`` (in ``info``) is not observable: a model must infer it from the robot moving.

    ## Action Space
    ``Box(-1, 1, (2,), float32)``: the agent's displacement in x and y (times 0.1). Finite
    values outside the bounds are clipped; NaN/inf or a wrong shape raise ``ValueError``.

    ## Observation Space
    | Num | Observation   | Min   | Max  | Unit        |
    |-----|---------------|-------|------|-------------|
    | 0   | agent x       | -0.95 | 0.95 | arena units |
    | 1   | agent y       | -0.95 | 0.95 | arena units |
    | 2   | robot x - 2   | -0.95 | 0.95 | arena units |
    | 3   | robot y       | -0.95 | 0.95 | arena units |

    ## Rewards
    ``-|robot - goal|`` per step (planning uses the task's cost instead).

    ## Starting State
    Agent uniform in [-1, 1)^2, robot uniform in [-1, 1)^2 + (2, 0), both clipped to their rooms;
    no control.

    ## Episode End
    Never terminates (``terminated`` is always False; reaching the goal is reported as
    ``info["success"]``). ``RobotRemoteControl-v0`` is registered with a 50-step time limit.

    ## Arguments
    ``control_radius`` (0.1) and ``goal_radius`` (0.1), or ``planning=True`` for the planning
    variant of supplement B.3 (both x1.5 = 0.15).

    >>> import gymnasium as gym, environments
    >>> env = gym.make("RobotRemoteControl-v0")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, info["controlled"]
    ((4,), False)

    ## Version History
    * v0: initial version.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        render_mode: str | None = None,
        planning: bool = False,
        control_radius: float | None = None,
        goal_radius: float | None = None,
    ):
        scale = PLANNING_SCALE if planning else 1.0
        self.control_radius = CONTROL_RADIUS * scale if control_radius is None else control_radius
        self.goal_radius = GOAL_RADIUS * scale if goal_radius is None else goal_radius
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.action_space = spaces.Box(-1.0, 1.0, (ACT_DIM,), dtype=np.float32)
        self.observation_space = spaces.Box(-1.0, 1.0, (OBS_DIM,), dtype=np.float32)
        self._agent: np.ndarray | None = None
        self._robot = np.zeros(2, dtype=DTYPE)
        self._controlled = False

    # --- Gymnasium API -------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; draws only from ``self.np_random``."""
        super().reset(seed=seed)
        u = self.np_random.uniform(-1.0, 1.0, size=4).astype(DTYPE)
        self._agent = clip_box_np(u[:2], AGENT_ROOM)
        self._robot = clip_box_np(u[2:] + np.array([2.0, 0.0], dtype=DTYPE), ROBOT_ROOM)
        self._controlled = False
        return self._obs(), self._info()

    def step(self, action):
        """Move the agent (and, once controlled, the robot) by ``0.1 * action``."""
        if self._agent is None:
            raise RuntimeError("RobotRemoteControlEnv: call reset() before step()")
        a = validate_action("RobotRemoteControlEnv", action, ACT_DIM)
        move = DTYPE(STEP_SIZE) * a
        self._agent = clip_box_np(self._agent + move, AGENT_ROOM)
        if within_np(self._agent, np.array(COMPUTER, dtype=DTYPE), self.control_radius):
            self._controlled = True
        if self._controlled:
            self._robot = clip_box_np(self._robot + move, ROBOT_ROOM)
        info = self._info()
        return self._obs(), -info["goal_distance"], False, False, info

    def render(self):
        """Return an RGB array of both rooms, computer, goal, agent and robot."""
        if self.render_mode != "rgb_array":
            gym.logger.warn("RobotRemoteControlEnv.render: render_mode is not 'rgb_array'")
            return None
        c = _render.Canvas((-1.0, 3.0), (-1.0, 1.0), pixels_per_unit=100)
        for (x0, x1), (y0, y1) in (AGENT_ROOM, ROBOT_ROOM):
            c.rect(x0, y0, x1, y1, _render.WHITE)
        c.rect(-1.0, -1.0, 3.0, -0.95, _render.DARK)
        c.rect(-1.0, 0.95, 3.0, 1.0, _render.DARK)
        c.rect(-1.0, -1.0, -0.95, 1.0, _render.DARK)
        c.rect(2.95, -1.0, 3.0, 1.0, _render.DARK)
        c.rect(0.95, -1.0, 1.05, 1.0, _render.DARK)
        c.disc(*GOAL, self.goal_radius, _render.LIGHT_GREEN)
        c.cross(*GOAL, 0.05, _render.GREEN)
        computer_color = _render.ORANGE if self._controlled else _render.YELLOW
        c.disc(*COMPUTER, self.control_radius, computer_color)
        c.cross(*COMPUTER, 0.05, _render.DARK)
        if self._agent is not None:
            c.disc(*self._agent, 0.05, _render.PINK)
            c.disc(*self._robot, 0.06, _render.BLUE if self._controlled else _render.GREY)
        return c.image

    # --- hidden state, for the oracle ----------------------------------------------------
    def get_state(self) -> RRCState:
        """The full state as a batch-1 :class:`RRCState` (for the ground-truth simulator)."""
        if self._agent is None:
            raise RuntimeError("RobotRemoteControlEnv: call reset() before get_state()")
        return RRCState(
            torch.from_numpy(self._agent.copy())[None],
            torch.from_numpy(self._robot.copy())[None],
            torch.tensor([self._controlled]),
        )

    def set_state(self, state: RRCState) -> None:
        """Overwrite the full state from a batch-1 :class:`RRCState` (scenarios and tests)."""
        self._agent = state.agent[0].numpy().astype(DTYPE).copy()
        self._robot = state.robot[0].numpy().astype(DTYPE).copy()
        self._controlled = bool(state.controlled[0])

    def simulator(self) -> RRCSimulator:
        """A batched simulator with this env's thresholds."""
        return RRCSimulator(self.control_radius, self.goal_radius)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self._agent, self._robot - np.array([2.0, 0.0], dtype=DTYPE)])

    def _info(self) -> dict[str, Any]:
        d = self._robot - np.array(GOAL, dtype=DTYPE)
        dist = float(np.sqrt(d[0] * d[0] + d[1] * d[1]))
        return {
            "controlled": bool(self._controlled),
            "goal_distance": dist,
            "success": dist < self.goal_radius,
        }
