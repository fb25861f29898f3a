"""Where a Shepherd model believes a dropped cage stays, against the ground truth.

Usage: python scripts/cage_drift.py [--starts N] CHECKPOINT.pt ...

From N planning starts (the planning env, env seeds 777000 + i: the agent at the right holding
the cage), the model and the ground truth (``environments.datasets.replay``) roll out the
planner's basic manoeuvre: walk left at full speed carrying the cage for k steps (k = 3, 6, 9,
12), drop it and walk on. A dropped cage never moves again, so every change of its predicted x
after the drop is model error - error the planner exploits when it decides where to drop the
cage under the hidden sheep. Printed per model, in arena units and averaged over starts and k:
the cage's predicted minus true x one step after the drop and 20 steps after it, and the mean
absolute error 20 steps after it.
"""

import argparse
from pathlib import Path

import torch

from environments.datasets import replay
from jobs.planning import load_planning_model
from tasks.base import get_task

CARRY_STEPS = (3, 6, 9, 12)
AFTER = 20  # steps after the drop at which the drift is read


def drift(checkpoint: Path, starts: int) -> dict[str, float]:
    task = get_task("shepherd")
    env = task.make_env(planning=True)
    model = load_planning_model(str(checkpoint), task, env)[0]
    seqs = torch.zeros(len(CARRY_STEPS), task.horizon, 3)
    seqs[..., 0], seqs[..., 2] = -1.0, -1.0  # left, not grasping
    for j, k in enumerate(CARRY_STEPS):
        seqs[j, :k, 2] = 1.0  # grasp (carry) for the first k steps
    first, later = [], []
    for i in range(starts):
        obs, _ = env.reset(seed=777000 + i)
        o0 = torch.as_tensor(obs)
        with torch.no_grad():
            pred = model.rollout(o0, seqs, model.observe(o0[None], torch.zeros(0, 3))).obs
        true = replay("shepherd", env.unwrapped.get_state(), seqs)["obs"][:, 1:]
        for j, k in enumerate(CARRY_STEPS):  # obs index k - 1 is the state after step k
            dx = (pred[j, :, 4] - true[j, :, 4]) * 2.0  # observation x = (x - 1) / 2
            first.append(float(dx[k]))
            later.append(float(dx[k + AFTER]))
    later_t = torch.tensor(later)
    return {"after_drop": sum(first) / len(first), "later": float(later_t.mean()),
            "later_abs": float(later_t.abs().mean())}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--starts", type=int, default=20, help="planning starts (default 20)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"| checkpoint | cage x error 1 step after the drop | {AFTER} steps after | "
          f"mean abs, {AFTER} steps after |")  # fmt: skip
    print("|---|---|---|---|")
    for ckpt in args.checkpoints:
        d = drift(ckpt, args.starts)
        print(f"| {ckpt} | {d['after_drop']:+.3f} | {d['later']:+.3f} | {d['later_abs']:.3f} |")


if __name__ == "__main__":
    main()
