"""The picture of Billiard Ball in the docs: ``python scripts/billiard_picture.py``.

Writes docs/figures/billiard.png.

Left: the MuJoCo scene from the top camera (``BilliardBall-v0``, ``render()``). Right: five shots
of the dataset's distribution (``billiard.simulate``, seed 3) in observation units, with the
steps that touch a cushion (the ``collision`` flag) marked and the last position of a pocketed
ball circled.
"""

from pathlib import Path

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import environments  # noqa: E402, F401
from environments import billiard as bb  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "docs" / "figures" / "billiard.png"


def main() -> None:
    env = gym.make("BilliardBall-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    env.close()
    position, velocity = bb.sample_shots(np.random.default_rng(3), 5)
    shots = bb.simulate(position, velocity, threads=1)
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 3.4), layout="constrained")
    left.imshow(frame)
    left.set_axis_off()
    left.set_title("BilliardBall-v0 (MuJoCo, top camera)", fontsize=9)
    right.add_patch(plt.Rectangle((-1, -1), 2, 2, fill=False, color="0.3", lw=1.5))
    for i, obs in enumerate(shots["obs"]):
        (line,) = right.plot(obs[:, 0], obs[:, 1], ".-", ms=3, lw=0.8)
        hit = shots["collision"][i]
        right.plot(obs[hit, 0], obs[hit, 1], "x", color="red", ms=7)
        if shots["pocketed"][i, -1]:
            right.plot(*obs[-1], "o", mfc="none", mec="k", ms=10)
        right.plot(*obs[0], "o", color=line.get_color(), ms=6)
    right.set_xlim(-1.1, 1.1)
    right.set_ylim(-1.15, 1.15)
    right.set_title("five shots, 50 steps (big dot: start, x: cushion contact, ring: pocketed)",
                    fontsize=9)
    fig.savefig(OUT, dpi=100)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
