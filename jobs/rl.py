"""``gatelord rl train | evaluate | plot``: PPO agents in MiniGrid (:mod:`rl`).

:func:`train_rl` (job :class:`RLTrainJob`) trains the actor-critic of :mod:`rl.model` with the
PPO of :mod:`rl.ppo` and writes into the output folder ``policy.pt`` (the weights-only
checkpoint of :mod:`rl.checkpoint`, written atomically every ``checkpoint_every`` updates and at
the end) and ``log.json`` (one row per update). A folder that already holds a checkpoint of the
same settings (all but ``frames``) is resumed from it; other settings are refused.

:func:`evaluate_rl` (job :class:`RLEvaluateJob`) runs a trained policy for a number of
episodes, on the environment it was trained on or on another one (zero-shot transfer, e.g.
DoorKey-8x8 -> DoorKey-16x16): success rate (return > 0, as in the paper), mean reward, mean
episode length and, for GateL0RD, the mean number of gate openings per episode (units with
Lambda_t > 0, summed over the steps). The model runs in eval mode (no gate noise) and samples
its actions (``argmax=True``: the most likely one); episode k is seeded ``seed + k``.

:func:`learning_curves` and :func:`plot_learning_curves` turn the ``log.json`` of several runs
into success and reward curves against frames (mean and std over seeds, per env and cell).
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from core.files import read_json, write_json
from rl.checkpoint import model_from, read_policy, save_policy
from rl.envs import make_env
from rl.ppo import PPO, PPOConfig

POLICY_FILE, LOG_FILE = "policy.pt", "log.json"


@dataclass(frozen=True, kw_only=True)
class RLTrainJob:
    """A training run.

    Attributes:
        out: output folder (``policy.pt``, ``log.json``).
        ppo: the run's settings.
        checkpoint_every: updates between checkpoints.
        window: episodes the reported return and success rate average over.
    """

    out: Path
    ppo: PPOConfig = field(default_factory=PPOConfig)
    checkpoint_every: int = 10
    window: int = 100


def _same_run(stored: dict, config: PPOConfig) -> bool:
    wanted = config.to_dict()
    return {k: v for k, v in stored.items() if k != "frames"} == {
        k: v for k, v in wanted.items() if k != "frames"}


def _stats(episodes: list[dict]) -> dict:
    if not episodes:
        return {"episodes": 0, "return": float("nan"), "success": float("nan")}
    returns = np.array([e["return"] for e in episodes])
    return {"episodes": len(episodes), "return": float(returns.mean()),
            "success": float((returns > 0).mean())}


def train_rl(job: RLTrainJob, on_update: Callable[[dict], None] | None = None) -> dict:
    """Trains (or resumes) the agent of ``job``; returns the run's summary.

    Args:
        job: the run.
        on_update: called after every update with that update's log row (frames, fps, return
            and success over the last ``window`` episodes, losses).

    Returns:
        ``{"out", "checkpoint", "frames", "updates", "return", "success", "episodes",
        "fps", "resumed"}`` (return/success over the last ``window`` episodes).
    """
    cfg, out = job.ppo, Path(job.out)
    ckpt, log_path = out / POLICY_FILE, out / LOG_FILE
    torch.manual_seed(cfg.seed)
    trainer = PPO(cfg)
    history: list[dict] = []
    recent: list[dict] = []
    resumed = ckpt.exists()
    if resumed:
        data = read_policy(ckpt)
        if not _same_run(data["config"], cfg):
            raise ValueError(f"{ckpt} holds a run with other settings; use another --out")
        trainer.restore(data)
        log = read_json(log_path) or {}
        history = log.get("history", [])
        recent = [{"return": r} for r in log.get("recent_returns", [])]
    start = time.perf_counter()
    frames_at_start = trainer.frames

    def save() -> None:
        summary = {**_stats(recent), "frames": trainer.frames}
        save_policy(ckpt, trainer.model, cfg.to_dict(), optimizer=trainer.optimizer,
                    progress=trainer.progress(), summary=summary)
        write_json(log_path, {"config": cfg.to_dict(), "history": history,
                              "recent_returns": [e["return"] for e in recent]})

    try:
        while trainer.frames < cfg.frames:
            logs = trainer.train_step()
            episodes, trainer.episodes = trainer.episodes, []
            recent = (recent + episodes)[-job.window:]
            row = {"frames": trainer.frames, **logs, **_stats(recent),
                   "new_episodes": len(episodes)}
            history.append(row)
            if on_update is not None:
                on_update(row)
            if trainer.updates % job.checkpoint_every == 0:
                save()
        save()
    finally:
        trainer.close()
    elapsed = time.perf_counter() - start
    trained = trainer.frames - frames_at_start
    return {"out": str(out), "checkpoint": str(ckpt), "frames": trainer.frames,
            "updates": trainer.updates, **_stats(recent),
            "fps": trained / elapsed if trained else None, "resumed": resumed}


@dataclass(frozen=True, kw_only=True)
class RLEvaluateJob:
    """An evaluation of a trained policy.

    Attributes:
        policy: a training folder or its ``policy.pt``.
        env_id: environment to evaluate on; ``None``: the one it was trained on.
        episodes: number of episodes.
        seed: episode k is seeded ``seed + k``; the action sampling is seeded ``seed``.
        parallel: episodes run side by side (batched through the model).
        argmax: take the most likely action instead of sampling.
        max_steps: time limit; ``None``: MiniGrid's own.
    """

    policy: Path
    env_id: str | None = None
    episodes: int = 100
    seed: int = 1_000_000
    parallel: int = 16
    argmax: bool = False
    max_steps: int | None = None


def _policy_file(path: Path) -> Path:
    return path / POLICY_FILE if path.is_dir() else path


@torch.no_grad()
def evaluate_rl(job: RLEvaluateJob) -> dict:
    """Runs the policy of ``job`` for ``job.episodes`` episodes; returns the statistics.

    Returns:
        ``{"env_id", "trained_on", "cell", "frames_trained", "episodes", "success_rate",
        "mean_reward", "mean_length", "mean_gate_openings", "returns"}``
        (``mean_gate_openings`` is ``None`` for the LSTM and the GRU).
    """
    data = read_policy(_policy_file(Path(job.policy)))
    model = model_from(data)
    env_id = job.env_id or data["config"]["env_id"]
    n = max(1, min(job.parallel, job.episodes))
    envs = [make_env(env_id, max_steps=job.max_steps) for _ in range(n)]
    gen = torch.Generator().manual_seed(job.seed)
    results: list[dict | None] = [None] * job.episodes
    slot_ep, obs = [-1] * n, [None] * n
    memory = torch.zeros(n, model.memory_size)
    acc = np.zeros((n, 3))  # return, length, gate openings
    next_ep = 0

    def start(i: int) -> None:
        nonlocal next_ep
        slot_ep[i] = next_ep
        if next_ep < job.episodes:
            obs[i], _ = envs[i].reset(seed=job.seed + next_ep)
            next_ep += 1
        memory[i] = 0.0
        acc[i] = 0.0

    for i in range(n):
        start(i)
    while True:
        active = [i for i in range(n) if slot_ep[i] < job.episodes]
        if not active:
            break
        image = torch.as_tensor(np.stack([obs[i] for i in active]))
        logits, _, new_memory, gates = model(image, memory[active])
        if job.argmax:
            actions = logits.argmax(1)
        else:
            actions = torch.multinomial(logits.exp(), 1, generator=gen)[:, 0]
        for k, i in enumerate(active):
            obs[i], reward, term, trunc, _ = envs[i].step(int(actions[k]))
            memory[i] = new_memory[k]
            acc[i] += (reward, 1, 0 if gates is None else float((gates[k] > 0).sum()))
            if term or trunc:
                results[slot_ep[i]] = {"return": float(acc[i, 0]), "length": int(acc[i, 1]),
                                       "gate_openings": float(acc[i, 2])}
                start(i)
    for env in envs:
        env.close()
    returns = np.array([r["return"] for r in results])
    gated = data["config"]["cell"] == "gatelord"
    return {
        "env_id": env_id, "trained_on": data["config"]["env_id"], "cell": data["config"]["cell"],
        "frames_trained": data["progress"].get("frames"), "episodes": job.episodes,
        "success_rate": float((returns > 0).mean()), "mean_reward": float(returns.mean()),
        "mean_length": float(np.mean([r["length"] for r in results])),
        "mean_gate_openings": (float(np.mean([r["gate_openings"] for r in results]))
                               if gated else None),
        "returns": returns.tolist(),
    }


def ppo_config(**overrides) -> PPOConfig:
    """A :class:`PPOConfig` with the given fields changed (``None`` values are ignored)."""
    return dataclasses.replace(PPOConfig(), **{k: v for k, v in overrides.items()
                                               if v is not None})


def learning_curves(runs: list[Path]) -> dict[str, dict]:
    """Success rate and return against frames per (env, cell), mean and std over the runs.

    Args:
        runs: training folders (each with ``log.json``).

    Returns:
        ``{"ENV cell": {"frames": [...], "success_mean", "success_std", "return_mean",
        "return_std", "seeds": [...]}}``; the curves of one group are cut to its shortest run.
        The values at each update are those over the last 100 episodes (``log.json``).
    """
    groups: dict[str, list[tuple[int, list[dict]]]] = {}
    for run in runs:
        log = read_json(Path(run) / LOG_FILE)
        if not log or not log.get("history"):
            raise ValueError(f"{run} holds no training log ({LOG_FILE})")
        cfg = log["config"]
        groups.setdefault(f"{cfg['env_id']} {cfg['cell']}", []).append((cfg["seed"],
                                                                       log["history"]))
    out = {}
    for name, members in sorted(groups.items()):
        steps = min(len(history) for _, history in members)
        curves = {key: np.array([[row[key] for row in history[:steps]] for _, history in members])
                  for key in ("success", "return")}
        out[name] = {"frames": [row["frames"] for row in members[0][1][:steps]],
                     "seeds": [seed for seed, _ in members]}
        with warnings.catch_warnings():  # updates before any episode ended: NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            for key, values in curves.items():
                out[name][f"{key}_mean"] = np.nanmean(values, 0).tolist()
                out[name][f"{key}_std"] = np.nanstd(values, 0).tolist()
    return out


def plot_learning_curves(curves: dict[str, dict], path: Path) -> Path:
    """Writes the curves of :func:`learning_curves` as a PNG (success rate and mean reward)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, curve in curves.items():
        frames = np.array(curve["frames"])
        for ax, key in zip(axes, ("success", "return"), strict=True):
            mean, std = np.array(curve[f"{key}_mean"]), np.array(curve[f"{key}_std"])
            ax.plot(frames, mean, label=f"{name} ({len(curve['seeds'])} seeds)")
            ax.fill_between(frames, mean - std, mean + std, alpha=0.25)
    for ax, label in zip(axes, ("success rate", "mean reward"), strict=True):
        ax.set_xlabel("frames")
        ax.set_ylabel(f"{label} (last 100 episodes)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    from jobs.tables import save_figure

    return save_figure(fig, path)


@torch.no_grad()
def record_episodes(policy: Path, path: Path, *, env_id: str | None = None, episodes: int = 3,
                    seed: int = 1_000_000, argmax: bool = False, fps: int = 8,
                    max_steps: int | None = None) -> dict:
    """Writes ``episodes`` episodes of the policy as one animated GIF (full-grid renders).

    Episode k is seeded ``seed + k`` and the actions are drawn as in :func:`evaluate_rl` with
    one environment (so the episodes match ``evaluate_rl(..., parallel=1)``).

    Returns:
        ``{"path", "env_id", "frames", "returns", "lengths"}``.
    """
    from PIL import Image

    data = read_policy(_policy_file(Path(policy)))
    model = model_from(data)
    env_id = env_id or data["config"]["env_id"]
    env = make_env(env_id, render_mode="rgb_array", max_steps=max_steps)
    gen = torch.Generator().manual_seed(seed)
    images, returns, lengths = [], [], []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        memory, total, done = torch.zeros(1, model.memory_size), 0.0, False
        images.append(env.render())
        while not done:
            logits, _, memory, _ = model(torch.as_tensor(obs[None]), memory)
            action = (logits.argmax(1) if argmax
                      else torch.multinomial(logits.exp(), 1, generator=gen)[:, 0])
            obs, reward, term, trunc, _ = env.step(int(action[0]))
            total += float(reward)
            done = term or trunc
            images.append(env.render())
        returns.append(total)
        lengths.append(len(images) - sum(lengths) - k - 1)
    env.close()
    frames = [Image.fromarray(image) for image in images]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=1000 // fps, loop=0)
    return {"path": str(path), "env_id": env_id, "frames": len(frames), "returns": returns,
            "lengths": lengths}
