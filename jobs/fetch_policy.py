"""``gatelord fetch-policy``: distil the Fetch data policy from the guided expert (APEX-style).

:func:`build_fetch_policy` (config :class:`FetchPolicyConfig`) writes the
:class:`environments.fetch_mlp.FetchPolicy` checkpoint that ``gatelord generate --task fetch``
runs, with its build report. APEX (Pinneri et al., ICLR 2021) distils the policy-guided iCEM
planner (:class:`jobs.fetch_expert.GuidedExpert`) into the policy by behaviour cloning with
DAgger relabelling; its code is not released, and this module's choices are:

Scripted controller (:func:`scripted_action`): stateless, from state and goal: above the object
with the fingers open, down, close, then carry the object to the goal. It only bootstraps the
policy (behaviour cloning on its episodes, executed with Gaussian action noise and labelled with
its clean actions); it is never the source of the world-model datasets.

Distillation (:func:`build_fetch_policy`): (1) behaviour cloning on scripted episodes; (2)
guided-expert episodes towards the env's own random goals, behaviour cloning on the expert's
(state, goal, action) pairs; (3) DAgger rounds: run the current policy alone, relabel every
visited state with the expert's action (a plan from that state, guided by the current policy),
aggregate with all expert pairs, retrain. Each training stage continues from the previous
weights (the normalisation is fixed after the bootstrap). Expert and DAgger episodes end
``HOLD_STEPS`` = 5 steps after the first success (the rest of a 50-step episode only holds the
object), else after 50 steps.

Labels (:func:`jobs.fetch_expert.plan_labels`): the expert *executes* the first action of its
best candidate, but the pairs are labelled (default ``label="mean"``) with the first action of
iCEM's final sampling mean ``mu`` (``PlanResult.mean[0]``, ~ the mean of the elites' first
actions): the best candidate of a 32-sample budget is one colored-noise draw, and cloning such
draws averages noise into sloppy behaviour. ``"best"`` and ``"elites"`` (the elites' mean first
action) are recorded too. Aggregation (:func:`aggregate`): the scripted bootstrap pairs stay in
every later training set with total sampling weight ``boot_weight`` (default 1) relative to the
expert pairs; they only anchor the policy, the expert pairs are what the planner adds.

Selection (:func:`select_stage`): every stage is evaluated on the validation seeds
``VAL_SEED_BASE + i`` (900_000 + i); the checkpoint is the planner-derived stage (never the
bootstrap) with the best (success_any, success_end, clean_grasp) there, ties to the later
stage; only that policy is evaluated on the untouched test seeds ``TEST_SEED_BASE + i``
(950_000 + i), the reported number. Training seeds are ``100_000 (seed + 1) + 10_000 stage +
i``, below both for seed <= 7. Policy success is reported both ways: ``info["is_success"]`` at
any of the 50 steps (``success_any``) and at the last step (``success_end``); ``clean_grasp``
counts episodes whose first (lifted contact) grasp comes with the object unmoved before it
(:func:`clean_first_grasp`, the rule of the grasp datasets' windows in
:mod:`environments.fetch_data`). The pairs go to ``DEFAULT_PAIRS_PATH``
(``data/fetch-policy/pairs-seed{seed}.npz``, :func:`save_pairs`) so retraining needs no expert.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from core.files import atomic_write
from environments.fetch import ACT_DIM
from environments.fetch_data import episode_flags, first_true
from environments.fetch_mlp import FetchPolicy, save_policy
from jobs.fetch_expert import LABELS, ExpertConfig, GuidedExpert

EPISODE_STEPS = 50
HOLD_STEPS = 5
VAL_SEED_BASE = 900_000  # stage selection
TEST_SEED_BASE = 950_000  # the reported number, never used for selection
EVAL_SEED_BASE = VAL_SEED_BASE
DEFAULT_PAIRS_PATH = "data/fetch-policy/pairs-seed{seed}.npz"  # data/ is git-ignored

__all__ = [
    "DEFAULT_PAIRS_PATH",
    "FetchPolicyConfig",
    "aggregate",
    "build_fetch_policy",
    "clean_first_grasp",
    "evaluate_policy",
    "expert_episode",
    "save_pairs",
    "scripted_action",
    "scripted_episode",
    "select_stage",
    "train_bc",
]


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

    def write(tmp: Path) -> None:
        with tmp.open("wb") as handle:  # a file object: savez adds no ".npz" to the name
            np.savez_compressed(handle, **arrays)

    atomic_write(path, write)


@dataclasses.dataclass(frozen=True, kw_only=True)
class FetchPolicyConfig:
    """Settings of :func:`build_fetch_policy` (the defaults built ``checkpoints/fetch-policy.pt``).

    Attributes:
        out: The checkpoint to write (:func:`environments.fetch_mlp.save_policy`, with the
            report).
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
        label: Which expert action labels the pairs (:data:`jobs.fetch_expert.LABELS`).
        boot_weight: Total sampling weight of the bootstrap pairs relative to the expert pairs
            in every planner stage (0: they are dropped after the bootstrap).
        expert: Budget and guidance of the expert (None: ``ExpertConfig()``).
        pairs_path: ``.npz`` for the collected pairs (:func:`save_pairs`), rewritten after
            every stage, so that retraining needs no expert; ``{seed}`` is filled in; relative
            paths are relative to the working directory; None: not saved.
        progress: Show tqdm bars and print each stage's entry as a JSON line.
    """

    out: str | os.PathLike
    seed: int = 0
    scripted_episodes: int = 100
    scripted_noise: float = 0.2
    expert_episodes: int = 40
    dagger_rounds: int = 3
    dagger_episodes: int = 10
    val_episodes: int = 50
    test_episodes: int = 50
    train_steps: int = 3000
    label: str = "mean"
    boot_weight: float = 1.0
    expert: ExpertConfig | None = None
    pairs_path: str | os.PathLike | None = DEFAULT_PAIRS_PATH
    progress: bool = False


def build_fetch_policy(config: FetchPolicyConfig) -> dict:
    """Bootstrap, distil and DAgger-refine a :class:`FetchPolicy`; save the best stage.

    The job of ``gatelord fetch-policy`` (and of ``generate --task fetch --rebuild-policy``):
    writes ``config.out``; torch's thread count is the caller's.

    Returns:
        The report (also stored in the checkpoint): settings, per stage pair counts, wall time,
        expert / policy success on the validation seeds, the selected stage and its test result
        (``summary``).

    Raises:
        ValueError: If ``config.label`` is not one of :data:`jobs.fetch_expert.LABELS`, or the
            seed would make the training seeds overlap the evaluation seeds (seed > 7).
    """
    from tqdm import tqdm

    seed, label, progress = config.seed, config.label, config.progress
    scripted_episodes, scripted_noise = config.scripted_episodes, config.scripted_noise
    expert_episodes, train_steps = config.expert_episodes, config.train_steps
    dagger_rounds, dagger_episodes = config.dagger_rounds, config.dagger_episodes
    val_episodes, test_episodes = config.val_episodes, config.test_episodes
    boot_weight, pairs_path = config.boot_weight, config.pairs_path

    if label not in LABELS:
        raise ValueError(f"label must be one of {LABELS}, got {label!r}")
    if pairs_path is not None:
        pairs_path = Path(str(pairs_path).format(seed=seed))
    cfg = config.expert or ExpertConfig()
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
    save_policy(policy, config.out, report)
    env.close()
    return report
