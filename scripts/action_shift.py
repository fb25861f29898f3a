"""How well Shepherd checkpoints predict under the planner's actions, not only the data's.

Usage: python scripts/action_shift.py CHECKPOINT.pt ... [--episodes 5] [--samples 64]

From the start states of planning episodes (planning env, seeds 7000 + i), each model and the
ground-truth simulator roll out the same action sequences for 60 steps:
    iid       a ~ U[-1, 1]^3 per step (the released generator's moves)
    colored   what iCEM samples first: 0.5 x colored noise (beta = 3) clipped to [-1, 1]
    carried   colored, with the grasp held positive (the cage carried all along)
and the table gives the mean over sequences of the largest |predicted - real| of the agent,
sheep and cage observation (observation units) at plan steps 10, 30 and 60.
"""

import argparse
from pathlib import Path

import torch

from environments.oracle import OracleModel
from planner.noise import colored_noise
from tasks.base import get_task
from world_models.checkpoint import load_checkpoint

PARTS = {"agent": slice(0, 2), "sheep": slice(2, 4), "cage": slice(4, 6)}
STEPS = (10, 30, 60)


def action_sets(n: int, horizon: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    iid = torch.rand(n, horizon, 3, generator=g) * 2 - 1
    colored = (0.5 * colored_noise(3.0, n, horizon, 3, g)).clamp(-1, 1)
    carried = colored.clone()
    carried[..., 2] = carried[..., 2].abs() + 0.01
    return {"iid": iid, "colored": colored, "carried": carried}


@torch.no_grad()
def errors(checkpoint: Path, episodes: int, samples: int, horizon: int = 60) -> dict:
    model, _ = load_checkpoint(checkpoint, task="shepherd")
    model.eval()
    task = get_task("shepherd")
    env = task.make_env(planning=True)
    out: dict[str, list[torch.Tensor]] = {}
    for i in range(episodes):
        obs, _ = env.reset(seed=7000 + i)
        oracle = OracleModel(env)
        o_t = torch.as_tensor(obs, dtype=torch.float32)
        no_actions = torch.zeros(0, 3)
        for name, actions in action_sets(samples, horizon, seed=i).items():
            pred = model.rollout(o_t, actions, state=model.observe(o_t[None], no_actions)).obs
            real = oracle.rollout(o_t, actions, state=oracle.observe(o_t[None], no_actions)).obs
            diff = (pred - real).abs()
            per_part = torch.stack([diff[..., p].amax(-1) for p in PARTS.values()], -1)
            out.setdefault(name, []).append(per_part.mean(0))  # [H, 3]
    return {name: torch.stack(v).mean(0) for name, v in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--samples", type=int, default=64)
    args = parser.parse_args()
    torch.set_num_threads(1)
    head = " | ".join(f"{part} @{h}" for part in PARTS for h in STEPS)
    print(f"| checkpoint | actions | {head} |")
    print("|---|---|" + "---|" * (len(PARTS) * len(STEPS)))
    for ckpt in args.checkpoints:
        for name, err in errors(ckpt, args.episodes, args.samples).items():
            cells = " | ".join(
                f"{float(err[h - 1, k]):.3f}" for k in range(len(PARTS)) for h in STEPS
            )
            print(f"| {ckpt} | {name} | {cells} |")


if __name__ == "__main__":
    main()
