"""Render the docs pictures of RRC and Shepherd: ``python scripts/render_envs.py``."""

from pathlib import Path

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import environments  # noqa: E402, F401

OUT = Path(__file__).resolve().parents[1] / "docs" / "figures"


def rollout_frame(env_id: str, seed: int, steps: int, action) -> np.ndarray:
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=seed)
    for _ in range(steps):
        env.step(np.asarray(action, np.float32))
    return env.render()


def main() -> None:
    frames = {
        "rrc": rollout_frame("RobotRemoteControl-v0", 3, 0, [0.0, 0.0]),
        "shepherd": rollout_frame("Shepherd-v0", 1, 12, [-0.2, 0.1, -1.0]),
    }
    for name, img in frames.items():
        plt.imsave(OUT / f"{name}.png", img)
        print(f"wrote {OUT / f'{name}.png'} {img.shape}")


if __name__ == "__main__":
    main()
