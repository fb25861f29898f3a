"""``gatelord rl train | evaluate | plot``: PPO agents in MiniGrid (:mod:`rl`).

:func:`train_rl` (job :class:`RLTrainJob`) trains the actor-critic of :mod:`rl.model` with the
PPO of :mod:`rl.ppo` and writes into the output folder ``policy.pt`` (the weights-only
checkpoint of :mod:`rl.checkpoint`, written atomically every ``checkpoint_every`` updates and at
the end) and ``log.json`` (one row per update). A folder that already holds a checkpoint of the
same settings (all but ``frames``) is resumed from it; other settings are refused. With a
``zero_shot_env``, every ``zero_shot_every``-th row also holds a zero-shot evaluation of the
current policy on that environment (:func:`zero_shot_row`), without changing the training.

:func:`evaluate_rl` (job :class:`RLEvaluateJob`) runs a trained policy for a number of
episodes, on the environment it was trained on or on another one (zero-shot transfer, e.g.
DoorKey-8x8 -> DoorKey-16x16): success rate (return > 0, as in the paper), mean reward, mean
episode length and, for GateL0RD, the mean number of gate openings per episode (units with
Lambda_t > 0, summed over the steps). The model runs in eval mode (no gate noise) and samples
its actions (``argmax=True``: the most likely one); episode k is seeded ``seed + k``.

:func:`learning_curves` and :func:`plot_learning_curves` turn the ``log.json`` of several runs
into success and reward curves against frames (mean and std over seeds, per env and cell), and
the zero-shot evaluations during training (:class:`RLTrainJob`'s ``zero_shot_env``) into
zero-shot curves.
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import os
import time
import warnings
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.files import read_json, write_json
from core.rng import isolated_rng
from rl.checkpoint import model_from, read_policy, save_policy
from rl.envs import make_env
from rl.ppo import PPO, PPOConfig

POLICY_FILE, LOG_FILE = "policy.pt", "log.json"
ARCHIVED_LOG = "log.json.gz"
"""A run's log kept gzipped (the sweep cells in ``archive/sweeps/minigrid``)."""
ZERO_SHOT_SEED = 1_000_000_000
"""Default first episode seed of the zero-shot evaluations during training.

The training environments are seeded ``seed + i`` (i < ``num_envs``) and, after a resume at
update u, ``seed + 100_003 u + i`` (:meth:`rl.ppo.PPO.restore`); ``rl evaluate`` and the sweep's
evaluation stage use ``1_000_000 + k``. Episode seeds from 10^9 on are disjoint from all of
them for any training seed below 10^8 and runs below 9,000 updates (18M frames at 2048 frames
per update).
"""


@dataclass(frozen=True, kw_only=True)
class RLTrainJob:
    """A training run.

    Attributes:
        out: output folder (``policy.pt``, ``log.json``).
        ppo: the run's settings.
        checkpoint_every: updates between checkpoints.
        window: episodes the reported return and success rate average over.
        zero_shot_env: an environment id the current policy is also evaluated on during
            training (zero-shot transfer over training, supplement D.10, Fig. 27), every
            ``zero_shot_every`` updates; ``None``: no such evaluation.
        zero_shot_every: updates between those evaluations (at updates N, 2N, ...).
        zero_shot_episodes: episodes per evaluation.
        zero_shot_seed: episode k of every evaluation is seeded ``zero_shot_seed + k`` (the
            same episodes each time; :data:`ZERO_SHOT_SEED`).
    """

    out: Path
    ppo: PPOConfig = field(default_factory=PPOConfig)
    checkpoint_every: int = 10
    window: int = 100
    zero_shot_env: str | None = None
    zero_shot_every: int = 10
    zero_shot_episodes: int = 20
    zero_shot_seed: int = ZERO_SHOT_SEED

    def __post_init__(self) -> None:
        if self.zero_shot_every < 1 or self.zero_shot_episodes < 1:
            raise ValueError("RLTrainJob: zero_shot_every and zero_shot_episodes must be >= 1, "
                             f"got {self.zero_shot_every} and {self.zero_shot_episodes}")

    def zero_shot_options(self) -> dict | None:
        """The zero-shot evaluation during training as a JSON-able dict; None without it."""
        if self.zero_shot_env is None:
            return None
        return {"env": self.zero_shot_env, "every": self.zero_shot_every,
                "episodes": self.zero_shot_episodes, "seed": self.zero_shot_seed}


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


def zero_shot_row(job: RLTrainJob, model: torch.nn.Module) -> dict:
    """The zero-shot evaluation of ``job`` with the current ``model`` (a history row's part).

    The model runs in eval mode (no gate noise; its mode is restored after), the actions are
    sampled (as ``rl evaluate`` does), the environments have the training's time limit
    (``max_steps``; ``None``: MiniGrid's own) and the global generators are left as they were
    (:func:`isolated_rng`), so the training goes on as without the evaluation. The numbers are
    those of :func:`evaluate_rl` of a checkpoint of ``model`` with ``episodes`` and ``seed``
    of the options.

    Returns:
        ``{"env", "episodes", "seed", "success", "reward", "length", "gate_openings",
        "seconds"}``: success rate (return > 0), mean reward, mean episode length and, for
        GateL0RD, mean gate openings per episode (``None`` for the LSTM and the GRU) over the
        episodes, and the seconds taken.
    """
    options = job.zero_shot_options()
    start = time.perf_counter()
    training = model.training
    with isolated_rng():
        model.eval()
        try:
            results = run_episodes(model, options["env"], episodes=options["episodes"],
                                   seed=options["seed"], max_steps=job.ppo.max_steps)
        finally:
            model.train(training)
    returns = np.array([r["return"] for r in results])
    return {**{k: options[k] for k in ("env", "episodes", "seed")},
            "success": float((returns > 0).mean()), "reward": float(returns.mean()),
            "length": float(np.mean([r["length"] for r in results])),
            "gate_openings": (float(np.mean([r["gate_openings"] for r in results]))
                              if job.ppo.cell == "gatelord" else None),
            "seconds": time.perf_counter() - start}


def train_rl(job: RLTrainJob, on_update: Callable[[dict], None] | None = None) -> dict:
    """Trains (or resumes) the agent of ``job``; returns the run's summary.

    With ``job.zero_shot_env``, the rows of updates ``zero_shot_every``, 2 ``zero_shot_every``,
    ... also hold ``"zero_shot"``: :func:`zero_shot_row` (and ``log.json`` the options under
    ``"zero_shot"``); the training is the same as without (the same draws, bit-identical).

    Args:
        job: the run.
        on_update: called after every update with that update's log row (frames, fps, return
            and success over the last ``window`` episodes, losses; ``zero_shot``).

    Returns:
        ``{"out", "checkpoint", "frames", "updates", "return", "success", "episodes",
        "fps", "resumed"}`` (return/success over the last ``window`` episodes).
    """
    cfg, out = job.ppo, Path(job.out)
    ckpt, log_path = out / POLICY_FILE, out / LOG_FILE
    if job.zero_shot_env is not None:
        make_env(job.zero_shot_env).close()  # a bad id fails before the training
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
        extra = {} if job.zero_shot_env is None else {"zero_shot": job.zero_shot_options()}
        write_json(log_path, {"config": cfg.to_dict(), "history": history,
                              "recent_returns": [e["return"] for e in recent], **extra})

    try:
        while trainer.frames < cfg.frames:
            logs = trainer.train_step()
            episodes, trainer.episodes = trainer.episodes, []
            recent = (recent + episodes)[-job.window:]
            row = {"frames": trainer.frames, **logs, **_stats(recent),
                   "new_episodes": len(episodes)}
            if job.zero_shot_env is not None and trainer.updates % job.zero_shot_every == 0:
                row["zero_shot"] = zero_shot_row(job, trainer.model)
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
def run_episodes(model: torch.nn.Module, env_id: str, *, episodes: int, seed: int,
                 parallel: int = 16, argmax: bool = False, max_steps: int | None = None
                 ) -> list[dict]:
    """Runs ``model`` as it is (``eval()`` it first: no gate noise) for ``episodes`` episodes.

    Episode k is seeded ``seed + k``; the actions are sampled from a generator of their own
    seeded ``seed`` (the global torch generator is not used), ``parallel`` episodes side by
    side (batched through the model).

    Returns:
        Per episode ``{"return", "length", "gate_openings"}`` (gate openings: the gate units
        > 0 summed over the steps; 0 without gates), in episode order.
    """
    n = max(1, min(parallel, episodes))
    envs = [make_env(env_id, max_steps=max_steps) for _ in range(n)]
    gen = torch.Generator().manual_seed(seed)
    results: list[dict | None] = [None] * episodes
    slot_ep, obs = [-1] * n, [None] * n
    memory = torch.zeros(n, model.memory_size)
    acc = np.zeros((n, 3))  # return, length, gate openings
    next_ep = 0

    def start(i: int) -> None:
        nonlocal next_ep
        slot_ep[i] = next_ep
        if next_ep < episodes:
            obs[i], _ = envs[i].reset(seed=seed + next_ep)
            next_ep += 1
        memory[i] = 0.0
        acc[i] = 0.0

    try:
        for i in range(n):
            start(i)
        while True:
            active = [i for i in range(n) if slot_ep[i] < episodes]
            if not active:
                break
            image = torch.as_tensor(np.stack([obs[i] for i in active]))
            logits, _, new_memory, gates = model(image, memory[active])
            if argmax:
                actions = logits.argmax(1)
            else:
                actions = torch.multinomial(logits.exp(), 1, generator=gen)[:, 0]
            for k, i in enumerate(active):
                obs[i], reward, term, trunc, _ = envs[i].step(int(actions[k]))
                memory[i] = new_memory[k]
                acc[i] += (reward, 1, 0 if gates is None else float((gates[k] > 0).sum()))
                if term or trunc:
                    results[slot_ep[i]] = {"return": float(acc[i, 0]),
                                           "length": int(acc[i, 1]),
                                           "gate_openings": float(acc[i, 2])}
                    start(i)
    finally:
        for env in envs:
            env.close()
    return results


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
    results = run_episodes(model, env_id, episodes=job.episodes, seed=job.seed,
                           parallel=job.parallel, argmax=job.argmax, max_steps=job.max_steps)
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


def read_log(run: str | Path) -> dict[str, Any] | None:
    """A training folder's ``log.json`` (where it has none, its gzipped ``log.json.gz``).

    None if neither is there or readable.
    """
    run = Path(run)
    if (run / LOG_FILE).is_file() or not (run / ARCHIVED_LOG).is_file():
        return read_json(run / LOG_FILE)
    data = gunzip_or_none(run / ARCHIVED_LOG)
    try:
        return None if data is None else json.loads(data)
    except ValueError:
        return None


def gunzip_or_none(path: str | Path) -> bytes | None:
    """The gunzipped bytes of ``path``; None if it is missing, not gzip or cut short."""
    try:
        return gzip.decompress(Path(path).read_bytes())
    except (OSError, EOFError, zlib.error):
        return None


def learning_curves(runs: list[Path]) -> dict[str, dict]:
    """Success rate and return against frames per (env, cell), mean and std over the runs.

    Args:
        runs: training folders (each with ``log.json``).

    Returns:
        ``{"ENV cell": {"frames": [...], "success_mean", "success_std", "return_mean",
        "return_std", "seeds": [...]}}``; the curves of one group are cut to its shortest run.
        The values at each update are those over the last 100 episodes (``log.json``); an
        update whose window is not full yet (its ``episodes`` below the most the run's rows
        have) is NaN, as the tables count it: the first updates of a run hold only the
        episodes that ended early, which in a goal-reaching task are mostly the successes.
        Where runs of a group have zero-shot rows (:class:`RLTrainJob`'s ``zero_shot_env``),
        the group also has ``"zero_shot": {ZERO_SHOT_ENV: {"frames", "success_mean",
        "success_std", "reward_mean", "reward_std", "episodes", "seeds"}}``: over the runs with
        rows on that environment, at the frames where all of them have one.
    """
    groups: dict[str, list[tuple[int, list[dict]]]] = {}
    for run in runs:
        log = read_log(run)
        if not log or not log.get("history"):
            raise ValueError(f"{run} holds no training log ({LOG_FILE})")
        cfg = log["config"]
        groups.setdefault(f"{cfg['env_id']} {cfg['cell']}", []).append((cfg["seed"],
                                                                       log["history"]))
    out = {}
    for name, members in sorted(groups.items()):
        steps = min(len(history) for _, history in members)
        curves = {key: np.array([_full_windows(history, key)[:steps] for _, history in members],
                                dtype=float)
                  for key in ("success", "return")}
        out[name] = {"frames": [row["frames"] for row in members[0][1][:steps]],
                     "seeds": [seed for seed, _ in members]}
        with warnings.catch_warnings():  # updates before any episode ended: NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            for key, values in curves.items():
                out[name][f"{key}_mean"] = np.nanmean(values, 0).tolist()
                out[name][f"{key}_std"] = np.nanstd(values, 0).tolist()
        zero_shot = _zero_shot_curves(members)
        if zero_shot:
            out[name]["zero_shot"] = zero_shot
    return out


def _full_windows(history: list[dict], key: str) -> list[float]:
    """``row[key]`` of each row, NaN while its episode window is not full (``learning_curves``)."""
    full = max(row.get("episodes", 0) for row in history)
    return [np.nan if row[key] is None or row.get("episodes", full) < full else row[key]
            for row in history]


def _zero_shot_curves(members: list[tuple[int, list[dict]]]) -> dict[str, dict]:
    """The zero-shot curves of one group's runs (``learning_curves``), per environment."""
    by_env: dict[str, list[tuple[int, dict[int, dict]]]] = {}
    for seed, history in members:
        rows: dict[str, dict[int, dict]] = {}
        for row in history:
            if "zero_shot" in row:
                rows.setdefault(row["zero_shot"]["env"], {})[row["frames"]] = row["zero_shot"]
        for env, at in rows.items():
            by_env.setdefault(env, []).append((seed, at))
    out = {}
    for env, runs in sorted(by_env.items()):
        frames = sorted(set.intersection(*(set(at) for _, at in runs)))
        if not frames:
            continue
        curve: dict = {"frames": frames, "seeds": [seed for seed, _ in runs],
                       "episodes": [runs[0][1][f]["episodes"] for f in frames]}
        for key in ("success", "reward"):
            values = np.array([[at[f][key] for f in frames] for _, at in runs])
            curve[f"{key}_mean"] = values.mean(0).tolist()
            curve[f"{key}_std"] = values.std(0).tolist()
        out[env] = curve
    return out


def _band(ax, frames: list, mean: list, std: list, label: str, color: str) -> None:
    mean, std = np.array(mean), np.array(std)
    ax.plot(frames, mean, label=label, color=color)
    ax.fill_between(frames, mean - std, mean + std, alpha=0.25, color=color)


def _seeds(n: int) -> str:
    return f"{n} seed" if n == 1 else f"{n} seeds"


def plot_learning_curves(curves: dict[str, dict], path: Path) -> Path:
    """Writes the curves of :func:`learning_curves` as a PNG (success rate and mean reward).

    Where curves have zero-shot curves, a second row of panels draws those (success rate and
    mean reward on the other environment against the training frames, mean +/- std).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    zero_shot = any(curve.get("zero_shot") for curve in curves.values())
    fig, axes = plt.subplots(2 if zero_shot else 1, 2, figsize=(10, 7.6 if zero_shot else 3.8),
                             squeeze=False)
    for i, (name, curve) in enumerate(curves.items()):
        color = f"C{i % 10}"  # a group's zero-shot curves in its colour
        for ax, key in zip(axes[0], ("success", "return"), strict=True):
            _band(ax, curve["frames"], curve[f"{key}_mean"], curve[f"{key}_std"],
                  f"{name} ({_seeds(len(curve['seeds']))})", color)
        for j, (env, zs) in enumerate((curve.get("zero_shot") or {}).items()):
            for ax, key in zip(axes[1], ("success", "reward"), strict=True):
                _band(ax, zs["frames"], zs[f"{key}_mean"], zs[f"{key}_std"],
                      f"{name} -> {env.removeprefix('MiniGrid-')} ({_seeds(len(zs['seeds']))}, "
                      f"{zs['episodes'][-1]} episodes)", color)
                ax.lines[-1].set_linestyle(("-", "--", ":", "-.")[j % 4])
    for ax, label in zip(axes[0], ("success rate", "mean reward"), strict=True):
        ax.set_ylabel(f"{label} (last 100 episodes)")
    if zero_shot:
        for ax, label in zip(axes[1], ("success rate", "mean reward"), strict=True):
            ax.set_ylabel(f"zero-shot {label}")
        axes[1][0].legend(fontsize=8)
    from matplotlib.ticker import EngFormatter

    for ax in axes.flat:
        ax.set_xlabel("frames")
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 100k, 1.5M
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    from jobs.tables import save_figure

    return save_figure(fig, path)


VIDEO_SUFFIXES = (".gif", ".mp4")


def check_video_path(path: Path) -> Path:
    """``path`` if it names a GIF or an MP4 (and MP4 can be written here); else ValueError."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"a video must be a .gif or an .mp4 file, got {path}")
    if suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ValueError("an MP4 needs imageio-ffmpeg: pip install -e '.[video]'") from None
    return path


class _Video:
    """Frames to an animated GIF (Pillow, written at the end) or an MP4 (imageio-ffmpeg)."""

    def __init__(self, path: Path, fps: int) -> None:
        self.path, self.fps, self.frames = check_video_path(path), fps, 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._images: list = []
        self._writer = None
        if self.path.suffix.lower() == ".mp4":
            import imageio.v2 as imageio

            # frames are multiples of 32 pixels (MiniGrid's tiles): no resizing to 16
            self._writer = imageio.get_writer(self.path, format="FFMPEG", mode="I", fps=fps,
                                              codec="libx264", macro_block_size=16)

    def add(self, image: np.ndarray) -> None:
        self.frames += 1
        if self._writer is not None:
            self._writer.append_data(image)
        else:
            from PIL import Image

            self._images.append(Image.fromarray(image))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
        elif self._images:
            self._images[0].save(self.path, save_all=True, append_images=self._images[1:],
                                 duration=1000 // self.fps, loop=0)


class RLEpisodeRecorder:
    """Episodes of a MiniGrid policy in a Rerun recording (``.rrd``).

    Per episode ``k``, under ``episode_{k:03d}/`` on the time line ``step`` (the environment
    step in the episode; ``env_step`` counts across episodes):

    * ``env/frame`` - the whole grid as rendered (``render_mode="rgb_array"``, the agent's view
      highlighted), after every step and at the start;
    * ``agent/view`` - the agent's egocentric view as the model sees it, rendered;
    * ``agent/action`` - the action taken at the step (its index, and its name as a text log
      ``agent/action_name``), ``agent/value`` - the critic's V of the observation it acted on;
    * ``env/reward`` and ``env/return`` - the step's reward and the return so far;
    * GateL0RD: ``agent/gates_open`` - the number of gate units with Lambda_t > 0 at the step,
      and ``agent/gates`` - Lambda_t of every unit, as a bar chart;
    * ``outcome`` - the return and length, and ``seed``.

    Args:
        path: the ``.rrd`` file to write.
        application_id: Rerun application id shown in the viewer.
    """

    def __init__(self, path: Path, application_id: str = "gatelord-rl") -> None:
        os.environ.setdefault("RERUN_DISABLE_ANALYTICS", "1")
        import rerun as rr

        self._rr, self.path = rr, Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(application_id)
        self.rec.save(str(self.path))
        self._root, self._env_step = "episode_000", 0

    def _time(self, step: int) -> None:
        self.rec.set_time("step", sequence=step)
        self.rec.set_time("env_step", sequence=self._env_step)

    def start_episode(self, index: int, seed: int, env_id: str, frame: np.ndarray,
                      view: np.ndarray) -> None:
        """The first frame and view of episode ``index``."""
        self._root = f"episode_{index:03d}"
        self.rec.log(f"{self._root}/seed", self._rr.TextDocument(f"{env_id}, seed {seed}"),
                     static=True)
        self._time(0)
        self._images(frame, view)

    def _images(self, frame: np.ndarray, view: np.ndarray) -> None:
        self.rec.log(f"{self._root}/env/frame", self._rr.Image(frame))
        self.rec.log(f"{self._root}/agent/view", self._rr.Image(view))

    def log_step(self, step: int, *, action: int, action_name: str, value: float,
                 reward: float, total: float, gates: np.ndarray | None, frame: np.ndarray,
                 view: np.ndarray) -> None:
        """Step ``step`` (1, 2, ...): the action on the previous observation, its outcome."""
        rr, root = self._rr, self._root
        self._env_step += 1
        self._time(step)
        self.rec.log(f"{root}/agent/action", rr.Scalars(float(action)))
        self.rec.log(f"{root}/agent/action_name", rr.TextLog(action_name))
        self.rec.log(f"{root}/agent/value", rr.Scalars(value))
        self.rec.log(f"{root}/env/reward", rr.Scalars(reward))
        self.rec.log(f"{root}/env/return", rr.Scalars(total))
        if gates is not None:
            self.rec.log(f"{root}/agent/gates_open", rr.Scalars(float((gates > 0).sum())))
            self.rec.log(f"{root}/agent/gates", rr.BarChart(gates.astype(np.float32)))
        self._images(frame, view)

    def end_episode(self, total: float, length: int) -> None:
        """The outcome of the episode."""
        self.rec.log(f"{self._root}/outcome", self._rr.TextDocument(
            f"return {total:.3f} after {length} steps, success {total > 0}"), static=True)

    def close(self) -> None:
        """Flush and close the file."""
        self.rec.flush()
        self.rec.disconnect()


@torch.no_grad()
def record_episodes(policy: Path, path: Path | None = None, *, rerun: Path | None = None,
                    env_id: str | None = None, episodes: int = 3, seed: int = 1_000_000,
                    argmax: bool = False, fps: int = 8, max_steps: int | None = None) -> dict:
    """Writes ``episodes`` episodes of the policy as a video and/or a Rerun recording.

    Args:
        policy: a training folder or its ``policy.pt``.
        path: the video: an animated GIF (``.gif``) or an MP4 (``.mp4``, through imageio's
            ffmpeg plugin, the ``video`` extra) of the full-grid renders; ``None``: none.
        rerun: a Rerun recording (``.rrd``, :class:`RLEpisodeRecorder`); ``None``: none.
        env_id: environment; ``None``: the one the policy was trained on.
        episodes: number of episodes.
        seed: episode k is seeded ``seed + k``; the action sampling is seeded ``seed``.
        argmax: take the most likely action instead of sampling.
        fps: frames per second of the video.
        max_steps: time limit; ``None``: MiniGrid's own.

    Episode k is seeded ``seed + k`` and the actions are drawn as in :func:`evaluate_rl` with
    one environment (so the episodes match ``evaluate_rl(..., parallel=1)``).

    Returns:
        ``{"path", "rerun", "env_id", "frames", "returns", "lengths"}`` (``frames``: images per
        stream, the lengths plus one first image per episode).
    """
    if path is None and rerun is None:
        raise ValueError("record_episodes: give a video path, a Rerun path or both")
    data = read_policy(_policy_file(Path(policy)))
    model = model_from(data)
    env_id = env_id or data["config"]["env_id"]
    video = _Video(Path(path), fps) if path is not None else None
    env = make_env(env_id, render_mode="rgb_array", max_steps=max_steps)
    base = env.unwrapped
    recorder = RLEpisodeRecorder(Path(rerun)) if rerun is not None else None
    gen = torch.Generator().manual_seed(seed)
    returns, lengths, frames = [], [], 0

    def images() -> tuple[np.ndarray, np.ndarray | None]:
        frame = env.render()
        if video is not None:
            video.add(frame)
        return frame, (base.get_pov_render(tile_size=32) if recorder is not None else None)

    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            memory, total, length, done = torch.zeros(1, model.memory_size), 0.0, 0, False
            frame, view = images()
            frames += 1
            if recorder is not None:
                recorder.start_episode(k, seed + k, env_id, frame, view)
            while not done:
                logits, value, memory, gates = model(torch.as_tensor(obs[None]), memory)
                action = (logits.argmax(1) if argmax
                          else torch.multinomial(logits.exp(), 1, generator=gen)[:, 0])
                obs, reward, term, trunc, _ = env.step(int(action[0]))
                total += float(reward)
                length += 1
                done = term or trunc
                frame, view = images()
                frames += 1
                if recorder is not None:
                    recorder.log_step(length, action=int(action[0]),
                                      action_name=base.actions(int(action[0])).name,
                                      value=float(value[0]), reward=float(reward), total=total,
                                      gates=None if gates is None else gates[0].numpy(),
                                      frame=frame, view=view)
            if recorder is not None:
                recorder.end_episode(total, length)
            returns.append(total)
            lengths.append(length)
    finally:
        env.close()
        if video is not None:
            video.close()
        if recorder is not None:
            recorder.close()
    return {"path": None if path is None else str(path),
            "rerun": None if rerun is None else str(rerun), "env_id": env_id, "frames": frames,
            "returns": returns, "lengths": lengths}
