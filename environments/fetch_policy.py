"""An APEX-style expert for Fetch Pick&Place and the policy distilled from it (DESIGN.md 4).

APEX (Pinneri et al., ICLR 2021, "Extracting strong policies for robotics tasks from zero-order
trajectory optimizers") plans with iCEM on the ground-truth simulator, lets a policy propose
candidates to the planner, pulls the planner towards the policy with a guidance cost of adaptive
weight, and distils the planner into the policy by behaviour cloning with DAgger relabelling.
Its code is not released; this module's choices are:

Policy (:class:`FetchPolicy`): an MLP (2 x 256, ReLU, tanh output in [-1, 1]^4) on the full
25-dim state (``info["state"]``), the goal (``info["goal"]``) and ``goal - object``, the 31
inputs normalised by mean/std buffers fitted on the bootstrap data.

Scripted controller (:func:`scripted_action`): stateless, from state and goal: above the object
with the fingers open, down, close, then carry the object to the goal. It only bootstraps the
policy (behaviour cloning on its episodes, executed with Gaussian action noise and labelled with
its clean actions); it is never the source of the world-model datasets.

Guided expert (:class:`GuidedExpert`): each step snapshots the live env's MuJoCo data and runs
iCEM (:class:`planner.icem.ICEM`, colored noise beta 3) on
:class:`environments.fetch.FetchSimulator` with the planning cost of :mod:`tasks.fetch`
(``|object - goal| + 0.1 |gripper - object|`` per step, summed over the horizon) plus the
guidance cost ``lambda * sum_t ||a_t - pi(s_t)||^2`` along the *whole* candidate: the simulator
returns the exact 25-dim state of every step (:func:`environments.fetch.full_state`), so
``pi(s_t)`` is the policy at the state that the candidate itself reaches. Proposals join the
first iteration's population (the optional ``proposals`` hook of ``ICEM.plan``): the policy's
own sequence, rolled out closed-loop in the simulator for the horizon (its guidance cost is 0),
and ``num_noisy_proposals`` copies with Gaussian noise (std ``proposal_noise``). iCEM's warm
start (the shifted elites) runs on, so consecutive steps of one trajectory share a plan. Default
budget: N = 32, H = 12, 2 iterations, 8 elites (``ExpertConfig``); the full 40/30/3 costs ~2.5 s
per step here.

Adaptive guidance weight (:func:`update_guidance_weight`), after every plan, on the task costs
(guidance excluded): if the policy's proposal is nearly as good as the best candidate,
``c_pi <= c_best + tolerance * |c_best|`` (tolerance 0.1), ``lambda <- min(factor * lambda,
lambda_max)``, else ``lambda <- max(lambda / factor, lambda_min)``; factor 2, lambda in
[3e-3, 0.3], start 0.05. It carries over from step to step and episode to episode.

Distillation (:func:`build_policy`): (1) behaviour cloning on scripted episodes; (2) guided-expert
episodes towards the env's own random goals, behaviour cloning on the expert's (state, goal,
action) pairs; (3) DAgger rounds: run the current policy alone, relabel every visited state with
the expert's action (a plan from that state, guided by the current policy), aggregate with all
expert pairs, retrain. Each training stage continues from the previous weights (the normalisation
is fixed after the bootstrap). Expert and DAgger episodes end ``HOLD_STEPS`` = 5 steps after the
first success (the rest of a 50-step episode only holds the object), else after 50 steps.
Training seeds are ``100_000 (seed + 1) + 10_000 stage + i``; the evaluation seeds are
``EVAL_SEED_BASE + i`` = 900_000 + i, disjoint for seed <= 7. Policy success on held-out seeds is
reported both ways: ``info["is_success"]`` at any of the 50 steps (``success_any``) and at the
last step (``success_end``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import torch
from torch import nn

from environments import fetch
from environments.fetch import ACT_DIM, STATE_DIM, SUBSTEPS

GOAL_DIM = 3
IN_DIM = STATE_DIM + 2 * GOAL_DIM  # state, goal, goal - object
GRIPPER_WEIGHT = 0.1  # the planning cost's weight on |gripper - object| (tasks.fetch)
EPISODE_STEPS = 50
HOLD_STEPS = 5
EVAL_SEED_BASE = 900_000
CHECKPOINT_KIND = "fetch-policy"
CHECKPOINT_VERSION = 1

__all__ = [
    "ExpertConfig",
    "FetchPolicy",
    "GuidedExpert",
    "build_policy",
    "evaluate_policy",
    "load_policy",
    "save_policy",
    "scripted_action",
    "update_guidance_weight",
]


# --------------------------------------------------------------------------------- the policy


class FetchPolicy(nn.Module):
    """MLP policy ``(state [25], goal [3]) -> action [4]`` in [-1, 1] (tanh output).

    Args:
        hidden: Widths of the hidden layers (ReLU).
    """

    def __init__(self, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        self.hidden = tuple(int(h) for h in hidden)
        layers: list[nn.Module] = []
        width = IN_DIM
        for h in self.hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, ACT_DIM))
        self.net = nn.Sequential(*layers)
        self.register_buffer("in_mean", torch.zeros(IN_DIM))
        self.register_buffer("in_std", torch.ones(IN_DIM))

    @staticmethod
    def features(state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """``[B, 31]`` raw inputs: state, goal, goal - object."""
        return torch.cat([state, goal, goal - state[..., 3:6]], dim=-1)

    def set_normalization(self, states: np.ndarray, goals: np.ndarray) -> None:
        """Fit the input mean/std buffers on ``states [M, 25]`` and ``goals [M, 3]``."""
        x = self.features(torch.as_tensor(states).float(), torch.as_tensor(goals).float())
        self.in_mean.copy_(x.mean(0))
        self.in_std.copy_(x.std(0, correction=0).clamp_min(1e-3))

    def forward(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Actions ``[B, 4]`` of ``state [B, 25]`` and ``goal [B, 3]``."""
        x = (self.features(state, goal) - self.in_mean) / self.in_std
        return torch.tanh(self.net(x))

    @torch.inference_mode()
    def act(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Numpy float32 actions ``[4]``/``[B, 4]`` of ``state [25]/[B, 25]``, ``goal [3]/[B, 3]``.

        One goal ``[3]`` may serve a batch of states. No gradients.
        """
        state, goal = np.asarray(state), np.asarray(goal)
        single = state.ndim == 1
        s = torch.as_tensor(state, dtype=torch.float32).reshape(-1, STATE_DIM)
        g = torch.as_tensor(goal, dtype=torch.float32).reshape(-1, GOAL_DIM)
        if g.shape[0] == 1 and s.shape[0] > 1:
            g = g.expand(s.shape[0], GOAL_DIM)
        out = self(s, g).numpy()
        return out[0] if single else out


def save_policy(policy: FetchPolicy, path: str | os.PathLike, report: dict | None = None) -> None:
    """Write ``policy`` and a JSON-able ``report`` to ``path`` atomically (temp file + replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "kind": CHECKPOINT_KIND,
        "version": CHECKPOINT_VERSION,
        "hidden": list(policy.hidden),
        "state_dict": {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()},
        "report": json.loads(json.dumps(report or {})),
    }
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_policy(path: str | os.PathLike) -> tuple[FetchPolicy, dict]:
    """Load ``(policy, report)`` written by :func:`save_policy`.

    Raises:
        ValueError: If ``path`` is not a Fetch policy checkpoint.
    """
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: not a Fetch policy checkpoint ({exc})") from exc
    if not isinstance(payload, dict) or payload.get("kind") != CHECKPOINT_KIND:
        raise ValueError(f"{path}: not a Fetch policy checkpoint (no kind={CHECKPOINT_KIND!r})")
    try:
        policy = FetchPolicy(tuple(payload["hidden"]))
        policy.load_state_dict(payload["state_dict"])
    except Exception as exc:
        raise ValueError(f"{path}: broken Fetch policy checkpoint ({exc})") from exc
    policy.eval()
    return policy, dict(payload.get("report", {}))


# ---------------------------------------------------------------------- the scripted controller

APPROACH_HEIGHT = 0.05  # metres above the object before descending
GAIN = 10.0  # action per metre of error (saturates at 0.1 m)


def scripted_action(state: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Pick-and-place action ``[4]`` (float32) of a stateless scripted controller.

    Phases, from the state alone: the object is held (gripper centred on it, fingers closed on
    it: total width 0.03-0.06 m) -> carry it to the goal, fingers closed; the gripper is
    centred on the object (xy within 12 mm, z within 10 mm) -> close; above it (xy within
    12 mm) -> descend, fingers open; else -> go to 5 cm above the object, fingers open.
    Only for bootstrapping the policy.
    """
    grip, obj, rel = state[0:3], state[3:6], state[6:9]
    width = state[9] + state[10]
    a = np.zeros(ACT_DIM)
    near_xy = float(np.hypot(rel[0], rel[1])) < 0.012
    if near_xy and abs(rel[2]) < 0.02 and 0.03 < width < 0.06:
        a[:3] = GAIN * (np.asarray(goal) - obj)
        a[3] = -1.0
    elif near_xy and abs(rel[2]) < 0.01:
        a[3] = -1.0
    elif near_xy:
        a[:3] = GAIN * rel
        a[3] = 1.0
    else:
        a[:3] = GAIN * (obj + np.array([0.0, 0.0, APPROACH_HEIGHT]) - grip)
        a[3] = 1.0
    return np.clip(a, -1.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------- the guided expert


def update_guidance_weight(
    weight: float,
    policy_cost: float,
    best_cost: float,
    *,
    tolerance: float = 0.1,
    factor: float = 2.0,
    low: float = 3e-3,
    high: float = 0.3,
) -> float:
    """The adaptive guidance weight after one plan (see the module docstring).

    Args:
        weight: lambda before the plan.
        policy_cost: Task cost of the policy's own proposal.
        best_cost: Lowest task cost of any evaluated candidate.
        tolerance: Relative margin within which the proposal counts as nearly as good.
        factor: Multiplicative step.
        low: Lower bound of lambda.
        high: Upper bound of lambda.

    Returns:
        ``min(factor * weight, high)`` if ``policy_cost <= best_cost + tolerance * |best_cost|``,
        else ``max(weight / factor, low)``.
    """
    if math.isfinite(policy_cost) and policy_cost <= best_cost + tolerance * abs(best_cost):
        return min(weight * factor, high)
    return max(weight / factor, low)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExpertConfig:
    """Budget and guidance settings of :class:`GuidedExpert`."""

    num_samples: int = 32
    horizon: int = 12
    num_iterations: int = 2
    num_elites: int = 8
    noise_beta: float = 3.0
    num_noisy_proposals: int = 3
    proposal_noise: float = 0.1
    guidance_init: float = 0.05
    guidance_min: float = 3e-3
    guidance_max: float = 0.3
    guidance_factor: float = 2.0
    guidance_tolerance: float = 0.1

    def icem(self):
        """The :class:`planner.icem.ICEMConfig` of this budget."""
        from planner.icem import ICEMConfig

        return ICEMConfig(
            horizon=self.horizon,
            num_samples=self.num_samples,
            num_iterations=self.num_iterations,
            num_elites=self.num_elites,
            noise_beta=self.noise_beta,
            noise_backend="torch",
        )


def task_costs(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """``[N]`` planning cost of observations ``[N, H, 11]`` (tasks.fetch's, summed over H)."""
    to_goal = np.linalg.norm(obs[..., 3:6] - goal, axis=-1)
    to_object = np.linalg.norm(obs[..., 6:9], axis=-1)
    return (to_goal + GRIPPER_WEIGHT * to_object).sum(-1)


class GuidedExpert:
    """Policy-guided iCEM on the ground truth of a live ``FetchPickAndPlacePO-v0`` env.

    Args:
        env: The env (wrapped or not); the expert reads its MuJoCo data and goal, never steps it.
        policy: The guiding policy, or None for plain iCEM (no proposals, no guidance).
        config: Budget and guidance settings.
        seed: Seed of the planner's generator.
    """

    def __init__(
        self,
        env: gym.Env,
        policy: FetchPolicy | None = None,
        config: ExpertConfig | None = None,
        seed: int = 0,
    ):
        from planner.icem import ICEM

        self.env = env.unwrapped
        self.policy = policy
        self.config = config or ExpertConfig()
        self.sim = fetch.FetchSimulator(self.env.mj_model)
        self._scratch = mujoco.MjData(self.env.mj_model)
        low = torch.as_tensor(self.env.action_space.low, dtype=torch.float32)
        high = torch.as_tensor(self.env.action_space.high, dtype=torch.float32)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.optimizer = ICEM(self.config.icem(), low, high, self.generator)
        self.weight = self.config.guidance_init
        self.last: dict[str, Any] = {}

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (forget iCEM's warm start; the guidance weight carries over)."""
        self.optimizer.reset(seed)

    def policy_rollout(
        self, snapshot: mujoco.MjData, goal: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The policy's closed-loop actions ``[H, 4]`` from ``snapshot``, and obs ``[H, 11]``."""
        m, d, ids, h = self.sim.model, self._scratch, self.sim.ids, self.config.horizon
        mujoco.mj_copyData(d, m, snapshot)
        acts = np.empty((h, ACT_DIM), np.float32)
        obs = np.empty((h, fetch.OBS_DIM))
        state = np.empty(STATE_DIM)
        for t in range(h):
            fetch.full_state(m, d, ids, state)
            acts[t] = self.policy.act(state, goal)
            fetch.apply_action(d, ids, fetch.position_deltas(acts[t]), float(acts[t, 3]))
            mujoco.mj_step(m, d, nstep=SUBSTEPS)
            fetch.observe(d, ids, obs[t])
        return acts, obs

    def plan(self) -> np.ndarray:
        """Plan from the env's present; returns the action ``[4]`` (float32) to execute now.

        ``self.last`` holds the step's diagnostics: task costs of the plan, the best candidate
        and the policy proposal, the guidance weight used, and the number of evaluated sequences.
        """
        cfg = self.config
        snapshot = self.sim.snapshot(self.env.mj_data)
        goal = self.env.goal
        state0 = fetch.full_state(self.sim.model, snapshot, self.sim.ids)
        weight = self.weight if self.policy is not None else 0.0
        record = {"best_task": math.inf, "plan_task": math.inf, "plan_total": math.inf}

        def cost_fn(seqs: torch.Tensor) -> torch.Tensor:
            actions = seqs.numpy()
            obs, states = self.sim.rollout(snapshot, actions, return_states=True)
            task = task_costs(obs, goal)
            total = task.copy()
            if weight > 0.0:
                before = np.concatenate(
                    [np.broadcast_to(state0, (len(actions), 1, STATE_DIM)), states[:, :-1]], 1
                )
                pi = self.policy.act(before.reshape(-1, STATE_DIM), goal)
                pi = pi.reshape(actions.shape)
                total += weight * ((np.clip(actions, -1, 1) - pi) ** 2).sum((1, 2))
            i = int(np.argmin(total))
            if total[i] < record["plan_total"]:
                record.update(plan_total=float(total[i]), plan_task=float(task[i]))
            record["best_task"] = min(record["best_task"], float(task.min()))
            return torch.from_numpy(total)

        proposals = None
        policy_task = math.nan
        if self.policy is not None:
            acts, obs = self.policy_rollout(snapshot, goal)
            policy_task = float(task_costs(obs[None], goal)[0])
            noisy = acts + cfg.proposal_noise * self.rng_normal(
                (cfg.num_noisy_proposals, *acts.shape)
            )
            proposals = torch.from_numpy(np.concatenate([acts[None], noisy]).astype(np.float32))
        result = self.optimizer.plan(cost_fn, proposals=proposals)
        if self.policy is not None:
            self.weight = update_guidance_weight(
                self.weight,
                policy_task,
                record["best_task"],
                tolerance=cfg.guidance_tolerance,
                factor=cfg.guidance_factor,
                low=cfg.guidance_min,
                high=cfg.guidance_max,
            )
        self.last = {
            "plan_task": record["plan_task"],
            "best_task": record["best_task"],
            "policy_task": policy_task,
            "plan_total": float(result.best_cost),
            "weight": weight,
            "num_evaluated": int(result.num_evaluated),
            "best_seq": result.best_seq.numpy().copy(),
        }
        return result.action.numpy().astype(np.float32)

    def rng_normal(self, shape: tuple[int, ...]) -> np.ndarray:
        """Standard normal samples from the planner's generator."""
        return torch.randn(shape, generator=self.generator, dtype=torch.float64).numpy()


# ------------------------------------------------------------------------------ distillation


def _seed(seed: int, stage: int, i: int) -> int:
    s = 100_000 * (seed + 1) + 10_000 * stage + i
    if s >= EVAL_SEED_BASE:
        raise ValueError(f"training seed {s} would overlap the evaluation seeds (seed <= 7)")
    return s


def _moved(start: np.ndarray, obj: np.ndarray) -> bool:
    return bool(np.linalg.norm(obj - start) > 0.05)


def scripted_episode(env: gym.Env, seed: int, noise: float, rng: np.random.Generator) -> dict:
    """One scripted episode executed with action noise; labels are the clean actions."""
    env = env.unwrapped
    _, info = env.reset(seed=seed)
    goal = info["goal"]
    states, labels, success = [], [], False
    for _ in range(EPISODE_STEPS):
        a = scripted_action(info["state"], goal)
        states.append(info["state"])
        labels.append(a)
        noisy = np.clip(a + noise * rng.standard_normal(ACT_DIM), -1, 1).astype(np.float32)
        _, _, _, _, info = env.step(noisy)
        success |= info["is_success"]
    return _pairs(states, goal, labels, success)


def _pairs(states, goal, labels, success) -> dict:
    states = np.asarray(states, np.float32)
    return {
        "states": states,
        "goals": np.repeat(np.asarray(goal, np.float32)[None], len(states), 0),
        "actions": np.asarray(labels, np.float32),
        "success": bool(success),
    }


def expert_episode(env: gym.Env, expert: GuidedExpert, seed: int, *, execute: str) -> dict:
    """One episode labelled by the expert.

    Args:
        env: The env the expert plans on.
        expert: The guided expert.
        seed: Env seed (and planner seed).
        execute: ``"expert"`` (execute the plans) or ``"policy"`` (DAgger: execute the expert's
            policy, label the visited states with the plans).

    Returns:
        ``states [T, 25]``, ``goals [T, 3]``, ``actions [T, 4]`` (the expert's), ``success`` (of
        the executed controller), ``weights`` (guidance weight per step).
    """
    env = env.unwrapped
    _, info = env.reset(seed=seed)
    expert.reset(seed)
    goal = info["goal"]
    states, labels, weights, success, since = [], [], [], False, None
    for t in range(EPISODE_STEPS):
        a = expert.plan()
        states.append(info["state"])
        labels.append(a)
        weights.append(expert.last["weight"])
        run = a if execute == "expert" else expert.policy.act(info["state"], goal)
        _, _, _, _, info = env.step(run)
        if info["is_success"] and since is None:
            since = t
        success |= info["is_success"]
        if since is not None and t - since >= HOLD_STEPS:
            break
    out = _pairs(states, goal, labels, success)
    out["weights"] = np.asarray(weights)
    return out


def evaluate_policy(
    policy: FetchPolicy, env: gym.Env | None = None, *, episodes: int = 50, progress: bool = False
) -> dict:
    """Success of the policy alone on the held-out seeds ``EVAL_SEED_BASE + i``.

    Returns:
        ``episodes``, ``success_any`` (is_success at any of the 50 steps), ``success_end`` (at
        the last step), ``moved`` (object more than 5 cm from its start at the end) as counts,
        their rates, and ``mean_final_distance`` (object to goal, metres).
    """
    from tqdm import tqdm

    env = (env or gym.make("FetchPickAndPlacePO-v0")).unwrapped
    any_, end, moved, dist = 0, 0, 0, []
    for i in tqdm(range(episodes), desc="evaluate", disable=not progress, leave=False):
        _, info = env.reset(seed=EVAL_SEED_BASE + i)
        start, goal, hit = info["state"][3:6].copy(), info["goal"], False
        for _ in range(EPISODE_STEPS):
            _, _, _, _, info = env.step(policy.act(info["state"], goal))
            hit |= info["is_success"]
        any_ += hit
        end += info["is_success"]
        moved += _moved(start, info["state"][3:6])
        dist.append(float(np.linalg.norm(info["state"][3:6] - goal)))
    return {
        "episodes": episodes,
        "success_any": any_,
        "success_end": end,
        "moved": moved,
        "success_any_rate": any_ / episodes,
        "success_end_rate": end / episodes,
        "moved_rate": moved / episodes,
        "mean_final_distance": float(np.mean(dist)),
        "seeds": f"{EVAL_SEED_BASE}..{EVAL_SEED_BASE + episodes - 1}",
    }


def train_bc(
    policy: FetchPolicy,
    data: dict,
    *,
    steps: int,
    batch_size: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
) -> float:
    """Behaviour cloning (MSE on actions, Adam) for ``steps`` minibatches; returns the last loss."""
    g = torch.Generator().manual_seed(seed)
    s = torch.from_numpy(data["states"])
    go = torch.from_numpy(data["goals"])
    a = torch.from_numpy(data["actions"]).clamp(-1, 1)
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    policy.train()
    loss = torch.tensor(math.nan)
    for k in range(steps):
        idx = torch.randint(len(s), (min(batch_size, len(s)),), generator=g)
        for group in opt.param_groups:  # cosine decay to 10 %
            group["lr"] = lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * k / steps)))
        loss = ((policy(s[idx], go[idx]) - a[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    return float(loss.detach())


def _concat(parts: list[dict]) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in ("states", "goals", "actions")}


def build_policy(
    out_path: str | os.PathLike,
    *,
    seed: int = 0,
    scripted_episodes: int = 100,
    scripted_noise: float = 0.2,
    expert_episodes: int = 40,
    dagger_rounds: int = 4,
    dagger_episodes: int = 16,
    eval_episodes: int = 50,
    train_steps: int = 3000,
    expert: ExpertConfig | None = None,
    progress: bool = True,
) -> dict:
    """Bootstrap, distil and DAgger-refine a :class:`FetchPolicy`; save it to ``out_path``.

    Args:
        out_path: The checkpoint to write (:func:`save_policy`, with the report).
        seed: Master seed (torch init, training seeds; must be <= 7).
        scripted_episodes: Bootstrap episodes of the scripted controller.
        scripted_noise: Std of the Gaussian action noise while executing them.
        expert_episodes: Guided-expert episodes (stage 2).
        dagger_rounds: DAgger rounds (stage 3).
        dagger_episodes: Policy episodes relabelled by the expert per round.
        eval_episodes: Held-out episodes of the policy alone after each stage.
        train_steps: Minibatches per behaviour-cloning stage.
        expert: Budget and guidance of the expert.
        progress: Show tqdm bars.

    Returns:
        The report: settings, per stage pair counts, wall time, expert / policy success.
    """
    from tqdm import tqdm

    cfg = expert or ExpertConfig()
    torch.manual_seed(seed)
    env = gym.make("FetchPickAndPlacePO-v0").unwrapped
    policy = FetchPolicy()
    report: dict[str, Any] = {
        "settings": {
            "seed": seed,
            "scripted_episodes": scripted_episodes,
            "scripted_noise": scripted_noise,
            "expert_episodes": expert_episodes,
            "dagger_rounds": dagger_rounds,
            "dagger_episodes": dagger_episodes,
            "eval_episodes": eval_episodes,
            "train_steps": train_steps,
            "hold_steps": HOLD_STEPS,
            "expert": dataclasses.asdict(cfg),
            "policy_hidden": list(policy.hidden),
            "success": "policy: info['is_success'] at any of 50 steps (success_any) and at the "
            "last step (success_end); expert: is_success at any step of its episode",
        },
        "stages": [],
    }

    def stage(name: str, t0: float, pairs: int, total: int, **extra) -> dict:
        t1 = time.perf_counter()
        ev = evaluate_policy(policy, env, episodes=eval_episodes, progress=progress)
        entry = {
            "stage": name,
            "pairs": pairs,
            "total_pairs": total,
            "wall_s": round(t1 - t0, 1),
            "eval_wall_s": round(time.perf_counter() - t1, 1),
            "policy": ev,
            **extra,
        }
        report["stages"].append(entry)
        if progress:
            print(json.dumps({k: v for k, v in entry.items()}), flush=True)
        return entry

    t_all = time.perf_counter()
    # 1. bootstrap on scripted episodes
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    eps = [
        scripted_episode(env, _seed(seed, 1, i), scripted_noise, rng)
        for i in tqdm(range(scripted_episodes), desc="scripted", disable=not progress)
    ]
    boot = _concat(eps)
    policy.set_normalization(boot["states"], boot["goals"])
    loss = train_bc(policy, boot, steps=train_steps, seed=seed)
    stage(
        "bootstrap",
        t0,
        len(boot["states"]),
        len(boot["states"]),
        scripted_success=sum(e["success"] for e in eps),
        scripted_episodes=scripted_episodes,
        loss=loss,
    )

    # 2. guided-expert episodes
    t0 = time.perf_counter()
    guide = GuidedExpert(env, policy, cfg, seed=seed)
    expert_eps, step_times = [], []
    for i in tqdm(range(expert_episodes), desc="expert", disable=not progress):
        ts = time.perf_counter()
        ep = expert_episode(env, guide, _seed(seed, 2, i), execute="expert")
        step_times.append((time.perf_counter() - ts) / len(ep["states"]))
        expert_eps.append(ep)
    data = [e for e in expert_eps]
    agg = _concat(data)
    loss = train_bc(policy, agg, steps=train_steps, seed=seed + 1)
    stage(
        "expert",
        t0,
        len(agg["states"]),
        len(agg["states"]),
        expert_success=sum(e["success"] for e in expert_eps),
        expert_episodes=expert_episodes,
        ms_per_expert_step=round(1000 * float(np.mean(step_times)), 1),
        mean_guidance_weight=float(np.mean(np.concatenate([e["weights"] for e in expert_eps]))),
        loss=loss,
    )

    # 3. DAgger
    for r in range(dagger_rounds):
        t0 = time.perf_counter()
        guide.policy = policy
        new = [
            expert_episode(env, guide, _seed(seed, 3 + r, i), execute="policy")
            for i in tqdm(range(dagger_episodes), desc=f"dagger {r + 1}", disable=not progress)
        ]
        data += new
        agg = _concat(data)
        loss = train_bc(policy, agg, steps=train_steps, seed=seed + 2 + r)
        stage(
            f"dagger-{r + 1}",
            t0,
            sum(len(e["states"]) for e in new),
            len(agg["states"]),
            policy_success_in_round=sum(e["success"] for e in new),
            dagger_episodes=dagger_episodes,
            mean_guidance_weight=float(np.mean(np.concatenate([e["weights"] for e in new]))),
            loss=loss,
        )
    last = report["stages"][-1]["policy"]
    expert_stage = next(s for s in report["stages"] if s["stage"] == "expert")
    report["summary"] = {
        "expert_episodes": expert_episodes,
        "expert_successes": expert_stage["expert_success"],
        "ms_per_expert_step": expert_stage["ms_per_expert_step"],
        "policy_eval_episodes": last["episodes"],
        "policy_success_any": last["success_any"],
        "policy_success_end": last["success_end"],
        "policy_moved": last["moved"],
        "wall_s": round(time.perf_counter() - t_all, 1),
    }
    save_policy(policy, out_path, report)
    env.close()
    return report
