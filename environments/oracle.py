"""The ground-truth world model: an environment's batched simulator behind the rollout protocol.

``OracleModel`` implements the rollout protocol like any learned model, so the planner (and every
planner test) can run on the true dynamics. Its state is the environment's full hidden state,
read from the live env in :meth:`OracleModel.observe` - the oracle knows what a learned model
has to infer (whether the robot is controlled, where the occluded sheep waits).

Symbols: N = candidate action sequences, H = horizon.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import gymnasium as gym
import torch


class OracleRollout(NamedTuple):
    """Predicted future of N candidates.

    Attributes:
        obs: [N, H, obs_dim] observations o_{t+1} .. o_{t+H}.
        latent: None (the oracle has no latent state).
        gates: None.
    """

    obs: torch.Tensor
    latent: None = None
    gates: None = None


class OracleModel:
    """Roll out action sequences with the exact simulator of ``env``.

    Args:
        env: a ``RobotRemoteControl-v0`` or ``Shepherd-v0`` env (wrappers allowed); its
            ``unwrapped`` must offer ``simulator()`` and ``get_state()``.
    """

    model_type = "oracle"

    def __init__(self, env: gym.Env):
        base = env.unwrapped
        if not (hasattr(base, "simulator") and hasattr(base, "get_state")):
            raise TypeError(
                f"OracleModel: env {type(base).__name__} has no batched simulator "
                "(expected RobotRemoteControl-v0 or Shepherd-v0)"
            )
        self._env = base
        self.sim = base.simulator()
        self.obs_dim, self.act_dim = self.sim.obs_dim, self.sim.act_dim

    def observe(self, obs_hist: torch.Tensor, act_hist: torch.Tensor) -> Any:
        """Return the env's current full state (batch 1); the history itself is not needed."""
        return self._env.get_state()

    @torch.inference_mode()
    def rollout(
        self, o_t: torch.Tensor, action_seqs: torch.Tensor, state: Any = None
    ) -> OracleRollout:
        """Simulate every candidate from ``state``.

        Args:
            o_t: [obs_dim] or [N, obs_dim] current observation (only used when ``state`` is None).
            action_seqs: [N, H, act_dim] candidate action sequences.
            state: from :meth:`observe`, batch 1 (broadcast over N). ``None`` is only possible
                for Robot Remote Control, where it means "episode start, no control yet".

        Returns:
            :class:`OracleRollout` with ``obs`` [N, H, obs_dim].
        """
        if action_seqs.dim() != 3 or action_seqs.shape[-1] != self.act_dim:
            raise ValueError(
                f"OracleModel.rollout: action_seqs must be [N, H, act_dim={self.act_dim}], "
                f"got {tuple(action_seqs.shape)}"
            )
        if state is None:
            state = self._state_from_obs(torch.as_tensor(o_t, dtype=torch.float32))
        actions = action_seqs.to(torch.float32)
        preds = []
        for t in range(actions.shape[1]):
            state = self.sim.step(state, actions[:, t])
            preds.append(self.sim.observe(state))
        return OracleRollout(torch.stack(preds, dim=1))  # [N, H, obs_dim]

    def _state_from_obs(self, o_t: torch.Tensor):
        from environments.robot_remote_control import RRCSimulator, RRCState

        if not isinstance(self.sim, RRCSimulator):
            raise ValueError(
                "OracleModel.rollout: state=None is only defined for Robot Remote Control; "
                "for Shepherd pass the state from observe() (the sheep may be hidden)"
            )
        o = o_t.reshape(-1, self.obs_dim)[:1]
        robot = o[:, 2:] + o.new_tensor([2.0, 0.0])
        return RRCState(o[:, :2].clone(), robot, torch.zeros(1, dtype=torch.bool))


def make_oracle(env: gym.Env, workers: int | None = None):
    """The ground-truth world model of ``env``.

    That is the env's own ``oracle()`` (MuJoCo worlds such as Fetch) or an
    :class:`OracleModel` on its batched torch simulator (RRC, Shepherd).

    Args:
        env: the env (wrappers allowed).
        workers: rollout threads of a MuJoCo oracle (``oracle(workers=...)``; None: its
            default). The torch simulators are batched and take no threads.

    Raises:
        ValueError: ``workers`` given for an env without a MuJoCo oracle.
    """
    base = env.unwrapped
    if hasattr(base, "oracle"):
        return base.oracle() if workers is None else base.oracle(workers=workers)
    if workers is not None:
        raise ValueError(
            f"simulator workers apply to MuJoCo oracles (fetch); {type(base).__name__} "
            "rolls out as one torch batch"
        )
    return OracleModel(env)
