"""Reinforcement learning in MiniGrid: a recurrent actor-critic and a compact recurrent PPO.

``rl`` imports only ``core`` and ``world_models`` of the project; ``minigrid`` is imported when
an environment is made.
"""

from rl.model import CELLS, ACModel
from rl.ppo import PPO, PPOConfig, Rollout, chunk_starts, gae, policy_loss, value_loss

__all__ = ["CELLS", "PPO", "ACModel", "PPOConfig", "Rollout", "chunk_starts", "gae",
           "policy_loss", "value_loss"]
