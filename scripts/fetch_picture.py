"""Render FetchPickAndPlacePO-v0 headless (MUJOCO_GL=egl): docs/figures/fetch.png.

Three episodes of the bundled distilled data policy (``checkpoints/fetch-policy.pt``, if
present; else the start scenes only), each shown at steps 0, 15 and 35; the red sphere is the
goal. Usage: python scripts/fetch_picture.py [--out docs/figures/fetch.png] [--seeds 0 1 2]
"""

import argparse
from pathlib import Path

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import environments  # noqa: E402,F401

STEPS = (0, 15, 35)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("docs/figures/fetch.png"))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--policy", type=Path, default=Path("checkpoints/fetch-policy.pt"))
    args = p.parse_args()
    policy = None
    if args.policy.exists():
        from environments.fetch_mlp import load_policy

        policy, _ = load_policy(args.policy)
    env = gym.make("FetchPickAndPlacePO-v0", render_mode="rgb_array", width=320, height=320)
    steps = STEPS if policy is not None else (0,)
    fig, axes = plt.subplots(
        len(args.seeds), len(steps), figsize=(3 * len(steps), 3 * len(args.seeds)), squeeze=False
    )
    for row, seed in enumerate(args.seeds):
        obs, info = env.reset(seed=seed)
        t = 0
        for col, step in enumerate(steps):
            while t < step:
                obs, _, _, _, info = env.step(policy.act(info["state"], info["goal"]))
                t += 1
            ax = axes[row, col]
            ax.imshow(env.render())
            ax.set_axis_off()
            flag = " grasped" if info["grasped"] else ""
            ax.set_title(f"seed {seed}, t = {t}{flag}", fontsize=9)
    env.close()
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
