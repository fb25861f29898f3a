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

Labels (:func:`plan_labels`): the expert *executes* the first action of its best candidate, but
the pairs are labelled (default ``label="mean"``) with the first action of iCEM's final sampling
mean ``mu`` (``PlanResult.mean[0]``, ~ the mean of the elites' first actions): the best candidate
of a 32-sample budget is one colored-noise draw, and cloning such draws averages noise into
sloppy behaviour. ``"best"`` and ``"elites"`` (the elites' mean first action) are recorded too.
Aggregation (:func:`aggregate`): the scripted bootstrap pairs stay in every later training set
with total sampling weight ``boot_weight`` (default 1) relative to the expert pairs; they only
anchor the policy, the expert pairs are what the planner adds. Selection (:func:`select_stage`):
every stage is evaluated on the validation seeds ``VAL_SEED_BASE + i`` (900_000 + i); the
checkpoint is the planner-derived stage (never the bootstrap) with the best (success_any,
success_end, clean_grasp) there, ties to the later stage; only that policy is evaluated on the
untouched test seeds ``TEST_SEED_BASE + i`` (950_000 + i), the reported number. Training seeds
are ``100_000 (seed + 1) + 10_000 stage + i``, below both for seed <= 7. Policy success is
reported both ways: ``info["is_success"]`` at any of the 50 steps (``success_any``) and at the
last step (``success_end``); ``clean_grasp`` counts episodes whose first (lifted contact) grasp
comes with the object unmoved before it (:func:`clean_first_grasp`, the rule of the grasp
datasets' windows in :mod:`environments.fetch_data`). The pairs go to ``DEFAULT_PAIRS_PATH``
(``data/fetch-policy/pairs-seed{seed}.npz``, :func:`save_pairs`) so retraining needs no expert.

Small-budget comparison (seed 0, bootstrap + 10 expert episodes = 239 pairs, 3000 BC steps from
the bootstrap weights; validation seeds, success_any / clean_grasp of 50; the bootstrap clone
itself 48 / 20): expert pairs alone, labels best 22 / 9, mean 20 / 9, elites 21 / 12; with the
bootstrap pairs at weight 0.5: best 33 / 18, mean 41 / 19, elites 40 / 18; weight 1: mean
43 / 19, elites 41 / 18; mean at weight 0.25: 36 / 17.

Measured (``build_policy`` defaults: label ``mean``, boot_weight 1, 40 expert + 3 x 10 DAgger
episodes; seed 0, one core of a shared 2-core machine, 19.6 min): expert 640 ms per step, 40/40
expert episodes successful (968 pairs). Validation seeds 900_000..900_049, success_any /
success_end / moved > 5 cm / grasped / clean_grasp: bootstrap 48/48/49/20/20, expert BC
42/42/42/18/18, DAgger 1-3 (255, 302, 329 pairs): 35/35/38/17/17, 34/34/37/21/17,
28/28/32/18/17. Selected: the expert stage. Test seeds 950_000..950_049 (the checkpoint):
44/44/42/25/25, i.e. success 0.88, clean first grasp 0.50 per episode. The same pairs offline
(cached npz, 3000 BC steps from the bootstrap weights, validation seeds, success_any /
clean_grasp): expert pairs labelled best 38/17, mean 42/18, elites 43/20; mean on expert +
all DAgger pairs 26/14. So the smoothed labels and the kept bootstrap pairs recover most of
the loss, but DAgger's relabels of the policy's own states still degrade it (the short-horizon
expert's answer there is often a push), and no planner stage beats the scripted clone on
validation; the stage selection keeps the best planner stage.

Previous version (labels = best first action, bootstrap pairs dropped, last stage kept, 40
expert + 4 x 16 DAgger episodes, 35.9 min): 798 ms per expert step, 40/40 expert episodes
successful; policy on the 50 seeds 900_000.. (success_any / success_end / moved > 5 cm):
bootstrap 48/48/49, expert BC 35/32/42, DAgger 1-4: 30/25/47, 19/16/43, 24/20/48, 19/12/46.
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
from environments.fetch import ACT_DIM, STATE_DIM

GOAL_DIM = 3
IN_DIM = STATE_DIM + 2 * GOAL_DIM  # state, goal, goal - object
GRIPPER_WEIGHT = 0.1  # the planning cost's weight on |gripper - object| (tasks.fetch)
EPISODE_STEPS = 50
HOLD_STEPS = 5
VAL_SEED_BASE = 900_000  # stage selection
TEST_SEED_BASE = 950_000  # the reported number, never used for selection
EVAL_SEED_BASE = VAL_SEED_BASE
CHECKPOINT_KIND = "fetch-policy"
CHECKPOINT_VERSION = 1
DEFAULT_PAIRS_PATH = "data/fetch-policy/pairs-seed{seed}.npz"  # data/ is git-ignored

__all__ = [
    "ExpertConfig",
    "FetchPolicy",
    "GuidedExpert",
    "build_policy",
    "clean_first_grasp",
    "evaluate_policy",
    "load_policy",
    "save_policy",
    "plan_labels",
    "scripted_action",
    "select_stage",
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
        os.chmod(tmp, 0o644)  # mkstemp makes it 0600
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


LABELS = ("best", "mean", "elites")


def plan_labels(result) -> dict[str, np.ndarray]:
    """The candidate expert labels ``[4]`` (float32, in [-1, 1]) of one iCEM ``PlanResult``.

    ``best``: the first action of the lowest-cost sequence (the one executed); ``mean``: the
    first action of iCEM's final sampling mean ``mu``; ``elites``: the mean of the last
    iteration's elites' first actions.
    """
    out = {
        "best": result.action,
        "mean": result.mean[0],
        "elites": result.elites[:, 0].mean(0),
    }
    return {k: np.clip(v.numpy(), -1.0, 1.0).astype(np.float32) for k, v in out.items()}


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
            fetch.step(m, d, ids, acts[t])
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
            "labels": plan_labels(result),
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


def expert_episode(
    env: gym.Env, expert: GuidedExpert, seed: int, *, execute: str, label: str = "mean"
) -> dict:
    """One episode labelled by the expert.

    Args:
        env: The env the expert plans on.
        expert: The guided expert.
        seed: Env seed (and planner seed).
        execute: ``"expert"`` (execute the plans' best first action) or ``"policy"`` (DAgger:
            execute the expert's policy, label the visited states with the plans).
        label: Which of :data:`LABELS` becomes ``actions`` (:func:`plan_labels`).

    Returns:
        ``states [T, 25]``, ``goals [T, 3]``, ``actions [T, 4]`` (the expert's ``label``),
        ``success`` (of the executed controller), ``weights`` (guidance weight per step) and
        ``labels`` (every label of :data:`LABELS`, ``[T, 4]`` each).
    """
    if label not in LABELS:
        raise ValueError(f"label must be one of {LABELS}, got {label!r}")
    env = env.unwrapped
    _, info = env.reset(seed=seed)
    expert.reset(seed)
    goal = info["goal"]
    states, weights, success, since = [], [], False, None
    labels: dict[str, list] = {k: [] for k in LABELS}
    for t in range(EPISODE_STEPS):
        a = expert.plan()
        states.append(info["state"])
        for k in LABELS:
            labels[k].append(expert.last["labels"][k])
        weights.append(expert.last["weight"])
        run = a if execute == "expert" else expert.policy.act(info["state"], goal)
        _, _, _, _, info = env.step(run)
        if info["is_success"] and since is None:
            since = t
        success |= info["is_success"]
        if since is not None and t - since >= HOLD_STEPS:
            break
    out = _pairs(states, goal, labels[label], success)
    out["weights"] = np.asarray(weights)
    out["labels"] = {k: np.asarray(v, np.float32) for k, v in labels.items()}
    return out


def clean_first_grasp(states: np.ndarray, contacts: np.ndarray) -> tuple[bool, bool]:
    """``(grasped, clean)`` of one episode: any grasp; the first with the object unmoved before.

    Args:
        states: ``[T+1, 25]`` states (o_0 .. o_T; only the observation part is read).
        contacts: ``[T+1, 2]`` right / left finger contacts.

    The grasp and the move are :func:`environments.fetch_data.episode_flags`'s (contact grasp
    confirmed by a lift, object moved > 2 mm), as the grasp datasets' windows use them.
    """
    from environments.fetch_data import episode_flags, first_true

    flags = episode_flags(np.asarray(states)[None, :, :11], np.asarray(contacts, bool)[None])
    t = int(first_true(flags["grasped"])[0])
    if t < 0:
        return False, False
    return True, bool(t >= 1 and not flags["object_moved"][0, t - 1])


def evaluate_policy(
    policy: FetchPolicy,
    env: gym.Env | None = None,
    *,
    episodes: int = 50,
    seed_base: int = VAL_SEED_BASE,
    progress: bool = False,
) -> dict:
    """Success of the policy alone on the held-out seeds ``seed_base + i``.

    Returns:
        ``episodes``, ``success_any`` (is_success at any of the 50 steps), ``success_end`` (at
        the last step), ``moved`` (object more than 5 cm from its start at the end),
        ``grasped`` (a lifted contact grasp at some step), ``clean_grasp`` (the first grasp
        with the object unmoved before it, :func:`clean_first_grasp`) as counts, their rates,
        ``mean_final_distance`` (object to goal, metres) and the seed range.
    """
    from tqdm import tqdm

    env = (env or gym.make("FetchPickAndPlacePO-v0")).unwrapped
    any_, end, moved, grasped, clean, dist = 0, 0, 0, 0, 0, []
    for i in tqdm(range(episodes), desc="evaluate", disable=not progress, leave=False):
        _, info = env.reset(seed=seed_base + i)
        start, goal, hit = info["state"][3:6].copy(), info["goal"], False
        states, contacts = [info["state"]], [info["contacts"]]
        for _ in range(EPISODE_STEPS):
            _, _, _, _, info = env.step(policy.act(info["state"], goal))
            hit |= info["is_success"]
            states.append(info["state"])
            contacts.append(info["contacts"])
        any_ += hit
        end += info["is_success"]
        moved += _moved(start, info["state"][3:6])
        g, c = clean_first_grasp(np.asarray(states), np.asarray(contacts))
        grasped += g
        clean += c
        dist.append(float(np.linalg.norm(info["state"][3:6] - goal)))
    return {
        "episodes": episodes,
        "success_any": any_,
        "success_end": end,
        "moved": moved,
        "grasped": grasped,
        "clean_grasp": clean,
        "success_any_rate": any_ / episodes,
        "success_end_rate": end / episodes,
        "moved_rate": moved / episodes,
        "grasped_rate": grasped / episodes,
        "clean_grasp_rate": clean / episodes,
        "mean_final_distance": float(np.mean(dist)),
        "seeds": f"{seed_base}..{seed_base + episodes - 1}",
    }


def stage_score(ev: dict) -> tuple:
    """Selection key of a validation result: (success_any, success_end, clean_grasp)."""
    return (ev["success_any"], ev["success_end"], ev["clean_grasp"])


def select_stage(stages: list[dict]) -> int:
    """Index of the stage to keep (the best validation result among the planner stages).

    The best :func:`stage_score` of ``stage["val"]`` among the planner-derived stages (every
    stage but ``"bootstrap"``); ties go to the later stage.

    Raises:
        ValueError: If no stage is planner-derived.
    """
    best = None
    for i, st in enumerate(stages):
        if st["stage"] == "bootstrap":
            continue
        if best is None or stage_score(st["val"]) >= stage_score(stages[best]["val"]):
            best = i
    if best is None:
        raise ValueError("no planner-derived stage to select")
    return best


def train_bc(
    policy: FetchPolicy,
    data: dict,
    *,
    steps: int,
    batch_size: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
) -> float:
    """Behaviour cloning (MSE on actions, Adam) for ``steps`` minibatches; returns the last loss.

    Minibatches are drawn with replacement, uniformly, or proportionally to ``data["weight"]``
    ``[M]`` where given (e.g. down-weighted bootstrap pairs).
    """
    g = torch.Generator().manual_seed(seed)
    s = torch.from_numpy(data["states"])
    go = torch.from_numpy(data["goals"])
    a = torch.from_numpy(data["actions"]).clamp(-1, 1)
    w = data.get("weight")
    w = None if w is None else torch.as_tensor(w, dtype=torch.float64)
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    policy.train()
    loss = torch.tensor(math.nan)
    n = min(batch_size, len(s))
    for k in range(steps):
        if w is None:
            idx = torch.randint(len(s), (n,), generator=g)
        else:
            idx = torch.multinomial(w, n, replacement=True, generator=g)
        for group in opt.param_groups:  # cosine decay to 10 %
            group["lr"] = lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * k / steps)))
        loss = ((policy(s[idx], go[idx]) - a[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    return float(loss.detach())


def aggregate(boot: dict, parts: list[dict], boot_weight: float) -> dict:
    """Bootstrap pairs and expert pairs in one training set, with per-pair sampling weights.

    The expert pairs weigh 1 each, the bootstrap pairs ``boot_weight`` in total relative to
    them: each bootstrap pair weighs ``boot_weight * n_expert / n_boot`` (0: left out).
    """
    agg = _concat(parts)
    n = len(agg["states"])
    if boot_weight <= 0 or boot is None:
        agg["weight"] = np.ones(n)
        return agg
    m = len(boot["states"])
    out = _concat([boot, agg])
    out["weight"] = np.concatenate([np.full(m, boot_weight * n / m), np.ones(n)])
    return out


def _concat(parts: list[dict]) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in ("states", "goals", "actions")}


def save_pairs(path: str | os.PathLike, boot: dict, episodes: list[dict], stages: list[int]):
    """Write the bootstrap pairs and the expert-labelled episodes to an ``.npz`` (atomically).

    Keys: ``boot_states/goals/actions``; per expert pair ``states``, ``goals``, ``label_<name>``
    for each of :data:`LABELS`, ``stage`` (1 expert, 2.. DAgger rounds) and ``episode``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"boot_{k}": boot[k] for k in ("states", "goals", "actions")}
    if episodes:
        arrays["states"] = np.concatenate([e["states"] for e in episodes])
        arrays["goals"] = np.concatenate([e["goals"] for e in episodes])
        for k in LABELS:
            arrays[f"label_{k}"] = np.concatenate([e["labels"][k] for e in episodes])
        arrays["stage"] = np.concatenate(
            [np.full(len(e["states"]), st) for e, st in zip(episodes, stages, strict=True)]
        )
        arrays["episode"] = np.concatenate(
            [np.full(len(e["states"]), i) for i, e in enumerate(episodes)]
        )
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp.npz", dir=path.parent)
    os.close(fd)
    try:
        np.savez_compressed(tmp, **arrays)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def build_policy(
    out_path: str | os.PathLike,
    *,
    seed: int = 0,
    scripted_episodes: int = 100,
    scripted_noise: float = 0.2,
    expert_episodes: int = 40,
    dagger_rounds: int = 3,
    dagger_episodes: int = 10,
    val_episodes: int = 50,
    test_episodes: int = 50,
    train_steps: int = 3000,
    label: str = "mean",
    boot_weight: float = 1.0,
    expert: ExpertConfig | None = None,
    pairs_path: str | os.PathLike | None = DEFAULT_PAIRS_PATH,
    progress: bool = True,
) -> dict:
    """Bootstrap, distil and DAgger-refine a :class:`FetchPolicy`; save the best stage.

    Args:
        out_path: The checkpoint to write (:func:`save_policy`, with the report).
        seed: Master seed (torch init, training seeds; must be <= 7).
        scripted_episodes: Bootstrap episodes of the scripted controller.
        scripted_noise: Std of the Gaussian action noise while executing them.
        expert_episodes: Guided-expert episodes (stage 2).
        dagger_rounds: DAgger rounds (stage 3).
        dagger_episodes: Policy episodes relabelled by the expert per round.
        val_episodes: Validation episodes (seeds ``VAL_SEED_BASE + i``) of the policy alone
            after each stage; they select the stage that is saved (:func:`select_stage`).
        test_episodes: Test episodes (seeds ``TEST_SEED_BASE + i``) of the selected policy
            only: the reported number.
        train_steps: Minibatches per behaviour-cloning stage.
        label: Which expert action labels the pairs (:data:`LABELS`).
        boot_weight: Total sampling weight of the bootstrap pairs relative to the expert pairs
            in every planner stage (0: they are dropped after the bootstrap).
        expert: Budget and guidance of the expert.
        pairs_path: ``.npz`` for the collected pairs (:func:`save_pairs`), rewritten after
            every stage, so that retraining needs no expert; ``{seed}`` is filled in; relative
            paths are relative to the working directory; None: not saved.
        progress: Show tqdm bars.

    Returns:
        The report: settings, per stage pair counts, wall time, expert / policy success on the
        validation seeds, the selected stage and its test result (``summary``).
    """
    from tqdm import tqdm

    if label not in LABELS:
        raise ValueError(f"label must be one of {LABELS}, got {label!r}")
    if pairs_path is not None:
        pairs_path = Path(str(pairs_path).format(seed=seed))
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
            "val_episodes": val_episodes,
            "test_episodes": test_episodes,
            "val_seeds": f"{VAL_SEED_BASE}..{VAL_SEED_BASE + val_episodes - 1}",
            "test_seeds": f"{TEST_SEED_BASE}..{TEST_SEED_BASE + test_episodes - 1}",
            "train_steps": train_steps,
            "label": label,
            "boot_weight": boot_weight,
            "pairs_path": None if pairs_path is None else str(pairs_path),
            "hold_steps": HOLD_STEPS,
            "expert": dataclasses.asdict(cfg),
            "policy_hidden": list(policy.hidden),
            "success": "policy: info['is_success'] at any of 50 steps (success_any) and at the "
            "last step (success_end); expert: is_success at any step of its episode",
            "selection": "best (success_any, success_end, clean_grasp) on the validation seeds "
            "among the planner stages (not the bootstrap), ties to the later stage; the test "
            "seeds evaluate the selected policy only",
        },
        "stages": [],
    }
    snapshots: list[dict] = []

    def stage(name: str, t0: float, pairs: int, total: int, **extra) -> dict:
        t1 = time.perf_counter()
        ev = evaluate_policy(policy, env, episodes=val_episodes, progress=progress)
        entry = {
            "stage": name,
            "pairs": pairs,
            "total_pairs": total,
            "wall_s": round(t1 - t0, 1),
            "eval_wall_s": round(time.perf_counter() - t1, 1),
            "val": ev,
            **extra,
        }
        report["stages"].append(entry)
        snapshots.append({k: v.detach().clone() for k, v in policy.state_dict().items()})
        if progress:
            print(json.dumps(entry), flush=True)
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
        ep = expert_episode(env, guide, _seed(seed, 2, i), execute="expert", label=label)
        step_times.append((time.perf_counter() - ts) / len(ep["states"]))
        expert_eps.append(ep)
    data, data_stage = list(expert_eps), [1] * len(expert_eps)
    agg = aggregate(boot, data, boot_weight)
    loss = train_bc(policy, agg, steps=train_steps, seed=seed + 1)
    if pairs_path is not None:
        save_pairs(pairs_path, boot, data, data_stage)
    stage(
        "expert",
        t0,
        sum(len(e["states"]) for e in data),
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
            expert_episode(env, guide, _seed(seed, 3 + r, i), execute="policy", label=label)
            for i in tqdm(range(dagger_episodes), desc=f"dagger {r + 1}", disable=not progress)
        ]
        data += new
        data_stage += [2 + r] * len(new)
        agg = aggregate(boot, data, boot_weight)
        loss = train_bc(policy, agg, steps=train_steps, seed=seed + 2 + r)
        if pairs_path is not None:
            save_pairs(pairs_path, boot, data, data_stage)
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

    # 4. keep the best planner stage (validation seeds), report it on the test seeds
    best = select_stage(report["stages"])
    policy.load_state_dict(snapshots[best])
    policy.eval()
    test = evaluate_policy(
        policy, env, episodes=test_episodes, seed_base=TEST_SEED_BASE, progress=progress
    )
    chosen = report["stages"][best]
    expert_stage = next(s for s in report["stages"] if s["stage"] == "expert")
    report["test"] = test
    report["summary"] = {
        "expert_episodes": expert_episodes,
        "expert_successes": expert_stage["expert_success"],
        "ms_per_expert_step": expert_stage["ms_per_expert_step"],
        "label": label,
        "boot_weight": boot_weight,
        "selected_stage": chosen["stage"],
        "val_seeds": chosen["val"]["seeds"],
        "test_seeds": test["seeds"],
        "val_success_any": chosen["val"]["success_any"],
        "val_clean_grasp": chosen["val"]["clean_grasp"],
        "policy_eval_episodes": test["episodes"],
        "policy_success_any": test["success_any"],
        "policy_success_end": test["success_end"],
        "policy_moved": test["moved"],
        "policy_grasped": test["grasped"],
        "policy_clean_grasp": test["clean_grasp"],
        "policy_clean_grasp_rate": test["clean_grasp_rate"],
        "stages_val_success_any": {s["stage"]: s["val"]["success_any"] for s in report["stages"]},
        "wall_s": round(time.perf_counter() - t_all, 1),
    }
    save_policy(policy, out_path, report)
    env.close()
    return report
