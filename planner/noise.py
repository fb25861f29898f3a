"""Colored (power-law) noise of the planner's samplers: :mod:`core.noise` (the implementation)."""

from core.noise import NOISE_BACKENDS, colored_noise

__all__ = ["NOISE_BACKENDS", "colored_noise"]
