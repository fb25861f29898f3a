"""A compact recurrent PPO for the actor-critic of :mod:`rl.model`.

Symbols: N = ``num_envs``, T = ``steps_per_env`` (frames per environment and update), F = N T
(frames per update), R = ``recurrence`` (BPTT length), M = memory size.

The algorithm is the PPO of lcswillems/torch-ac (the one rl-starter-files, and the GateL0RD
paper, train with), re-written for one process on ``gymnasium.vector.SyncVectorEnv``:

- Rollouts: N environments x T steps with the model in training mode under ``no_grad`` (so
  GateL0RD draws its gate noise while acting, as the paper's code did). The memory fed at step t
  is the stored memory times the mask, mask = 0 after an episode ended.
- Advantages: GAE(gamma, lambda) without normalisation, returns = values + advantages.
- Truncation: an episode cut by the time limit is bootstrapped: its last reward gets
  ``gamma * V(final observation)`` added (the value of the observation the step returned, with
  the memory after that step), then the episode is treated as ended. torch-ac instead treats a
  truncation as a termination (no bootstrap); ``bootstrap_truncation=False`` does that.
- Update: ``epochs`` passes over the F frames, in batches of ``batch_size // R`` chunks of R
  consecutive steps of one environment. Chunk starts are 0, R, 2R, ... in random order; every
  second pass (counted over the whole run) they are shifted by R // 2, dropping the chunks that
  would cross into the next environment's frames (torch-ac's ``_get_batches_starting_indexes``).
  Each chunk starts from its stored memory and is unrolled with the masks; the memories computed
  on the way replace the stored ones for the later passes (as torch-ac does).
- Loss per step, averaged over the chunk: clipped policy loss - ``entropy_coef`` * entropy +
  ``value_loss_coef`` * clipped value loss, plus ``gate_penalty * mean(Theta(Lambda_t))`` for
  GateL0RD at every step (the paper's L0 term). Adam, gradient-norm clipping.

The convolutional embedding and the heads run batched over all steps of a batch; only the cell
runs step by step. All randomness comes from the global torch generator (seeded by the caller)
and the environments' seeds, so a run is reproducible from its seed.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from rl.envs import make_vector_env
from rl.model import CELLS, ACModel
from world_models.cell import mean_gate_penalty


@dataclass(frozen=True)
class PPOConfig:
    """Settings of a run; the defaults are the paper's (B.6) and, where it is silent, torch-ac's.

    Attributes:
        env_id: gymnasium id of the MiniGrid environment.
        cell: "gatelord", "lstm" or "gru".
        frames: environment frames to train for (rounded up to whole updates).
        seed: seeds the model, the sampling and the environments.
        num_envs: N, environments stepped together (rl-starter-files: 16).
        steps_per_env: T, frames per environment and update (torch-ac with recurrence: 128).
        epochs: PPO epochs per update (4).
        batch_size: frames per gradient step (256).
        recurrence: R, steps backpropagated through (32).
        gamma: discount (0.99).
        gae_lambda: GAE lambda (0.99).
        lr: Adam learning rate (1e-3; the paper's tuned LSTM setting for KeyCorridor is 5e-4).
        adam_eps: Adam epsilon (1e-4).
        max_grad_norm: gradient-norm clip (0.1).
        entropy_coef: entropy bonus (0.01, torch-ac).
        value_loss_coef: value loss weight (0.5, torch-ac).
        clip_eps: PPO clip range, for the ratio and the value (0.2, torch-ac).
        gate_penalty: lambda of the L0 term, GateL0RD only (0.01).
        hidden_size: H of the cell (64).
        gate_noise_std: GateL0RD's gate noise sigma (0.1).
        bootstrap_truncation: bootstrap time-limit truncations with V(s_final) (module doc).
        max_steps: the environments' time limit; ``None``: MiniGrid's own.
    """

    env_id: str = "MiniGrid-DoorKey-5x5-v0"
    cell: str = "gatelord"
    frames: int = 200_000
    seed: int = 0
    num_envs: int = 16
    steps_per_env: int = 128
    epochs: int = 4
    batch_size: int = 256
    recurrence: int = 32
    gamma: float = 0.99
    gae_lambda: float = 0.99
    lr: float = 1e-3
    adam_eps: float = 1e-4
    max_grad_norm: float = 0.1
    entropy_coef: float = 0.01
    value_loss_coef: float = 0.5
    clip_eps: float = 0.2
    gate_penalty: float = 0.01
    hidden_size: int = 64
    gate_noise_std: float = 0.1
    bootstrap_truncation: bool = True
    max_steps: int | None = None

    def __post_init__(self) -> None:
        if self.cell not in CELLS:
            raise ValueError(f"PPOConfig: cell must be one of {CELLS}, got {self.cell!r}")
        if self.steps_per_env % self.recurrence:
            raise ValueError("PPOConfig: steps_per_env must be a multiple of recurrence")
        if self.batch_size % self.recurrence or self.batch_size < self.recurrence:
            raise ValueError("PPOConfig: batch_size must be a positive multiple of recurrence")
        if self.frames < 1:
            raise ValueError(f"PPOConfig: frames must be positive, got {self.frames}")

    @property
    def frames_per_update(self) -> int:
        """F = N T."""
        return self.num_envs * self.steps_per_env

    def to_dict(self) -> dict:
        """The settings as a JSON-able dict."""
        return dataclasses.asdict(self)


def gae(rewards: Tensor, values: Tensor, dones: Tensor, last_value: Tensor, gamma: float,
        lam: float) -> Tensor:
    """Generalised advantage estimates, time-major.

    Args:
        rewards: ``[T, N]`` r_t.
        values: ``[T, N]`` V(s_t).
        dones: ``[T, N]`` 1.0 where the episode ended with step t (then nothing after t counts).
        last_value: ``[N]`` V(s_T) of the observation after the last step.
        gamma: discount.
        lam: GAE lambda.

    Returns:
        ``[T, N]`` A_t = delta_t + gamma lam (1 - done_t) A_{t+1}, with
        delta_t = r_t + gamma (1 - done_t) V(s_{t+1}) - V(s_t).
    """
    adv = torch.zeros_like(rewards)
    next_adv, next_value = torch.zeros_like(last_value), last_value
    for t in range(rewards.shape[0] - 1, -1, -1):
        keep = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_value * keep - values[t]
        next_adv = adv[t] = delta + gamma * lam * next_adv * keep
        next_value = values[t]
    return adv


def policy_loss(log_prob: Tensor, old_log_prob: Tensor, advantage: Tensor, clip: float) -> Tensor:
    """PPO's clipped surrogate: ``-mean(min(rho A, clip(rho, 1 - eps, 1 + eps) A))``."""
    ratio = torch.exp(log_prob - old_log_prob)
    clipped = torch.clamp(ratio, 1.0 - clip, 1.0 + clip)
    return -torch.min(ratio * advantage, clipped * advantage).mean()


def value_loss(value: Tensor, old_value: Tensor, returns: Tensor, clip: float) -> Tensor:
    """Clipped value loss: ``mean(max((V - G)^2, (V_old + clip(V - V_old, -eps, eps) - G)^2))``."""
    clipped = old_value + torch.clamp(value - old_value, -clip, clip)
    return torch.max((value - returns).square(), (clipped - returns).square()).mean()


def normalized_logits(logits: Tensor) -> Tensor:
    """``torch.distributions.Categorical(logits=logits).logits``: ``logits - logsumexp``."""
    return logits - logits.logsumexp(dim=-1, keepdim=True)


def sample_actions(logits: Tensor) -> Tensor:
    """``Categorical(logits=logits).sample()`` for ``[B, A]`` logits: the same draws."""
    return torch.multinomial(torch.softmax(normalized_logits(logits), dim=-1), 1, True)[:, 0]


def entropy_and_log_prob(logits: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
    """``Categorical(logits=logits)``'s ``entropy()`` and ``log_prob(action)``, ``[B]`` each.

    The distribution's operations in its order (so the same numbers and the same gradients,
    summed in the same order), without building it.
    """
    log_p = normalized_logits(logits)
    clamped = torch.clamp(log_p, min=torch.finfo(log_p.dtype).min)
    entropy = -(clamped * torch.softmax(log_p, dim=-1)).sum(-1)
    return entropy, log_p.gather(-1, action.long()[:, None])[:, 0]


def chunk_starts(frames: int, steps_per_env: int, recurrence: int, shifted: bool,
                 generator: torch.Generator | None = None) -> Tensor:
    """Start indexes of the BPTT chunks in the environment-major frame order, shuffled.

    Frame ``n T + t`` is step t of environment n. The starts are 0, R, 2R, ... (``frames / R``
    of them) in random order; ``shifted``: those of each environment's last chunk dropped and the
    rest moved by R // 2, so that no chunk crosses from one environment into the next.
    """
    starts = torch.arange(0, frames, recurrence)
    starts = starts[torch.randperm(len(starts), generator=generator)]
    if shifted:
        starts = starts[(starts + recurrence) % steps_per_env != 0] + recurrence // 2
    return starts


@dataclass
class Rollout:
    """One update's experience, environment-major (frame ``n T + t``), F rows each.

    Attributes:
        obs: ``[F, 7, 7, 3]`` uint8 views.
        memory: ``[F, M]`` memory before the step (not yet masked).
        mask: ``[F]`` 0.0 where the step starts a new episode (the memory is reset).
        action, log_prob, value, advantage, returns: ``[F]``.
        reward: ``[F]`` the reward of the step (with the truncation bootstrap added).
        done: ``[F]`` 1.0 where the episode ended with the step.
    """

    obs: Tensor
    memory: Tensor
    mask: Tensor
    action: Tensor
    log_prob: Tensor
    value: Tensor
    advantage: Tensor
    returns: Tensor
    reward: Tensor
    done: Tensor


class PPO:
    """Collects rollouts from N MiniGrid environments and updates the model on them.

    Args:
        config: the run's settings.
        model: the actor-critic; built from ``config`` (after ``torch.manual_seed(seed)`` by
            the caller, for a reproducible run) when ``None``.

    Attributes:
        model, optimizer, envs, config.
        updates: updates done; frames = updates F.
        passes: epochs done over the whole run (every second one uses shifted chunks).
        episodes: per finished episode a dict (return, frames, gate_openings: the number of
            gate units > 0 summed over the steps; 0 without gates); emptied by the caller.
    """

    def __init__(self, config: PPOConfig, model: ACModel | None = None) -> None:
        self.config = config
        self.envs = make_vector_env(config.env_id, config.num_envs, config.max_steps)
        n_actions = int(self.envs.single_action_space.n)
        if model is None:
            model = ACModel(n_actions, config.cell, config.hidden_size,
                            gate_noise_std=config.gate_noise_std)
        self.model = model
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.lr,
                                          eps=config.adam_eps)
        self.updates = self.passes = 0
        self.episodes: list[dict] = []
        self.reset_envs(config.seed)

    def reset_envs(self, seed: int) -> None:
        """Starts fresh episodes in every environment (environment i seeded ``seed + i``)."""
        obs, _ = self.envs.reset(seed=seed)
        n = self.config.num_envs
        self.obs = torch.as_tensor(obs)
        self.memory = torch.zeros(n, self.model.memory_size)
        self.mask = torch.ones(n)
        self._ep_return = np.zeros(n, np.float32)  # accumulated in float32, as the rewards
        self._ep_frames, self._ep_gates = np.zeros(n, np.int64), np.zeros(n, np.int64)

    @property
    def frames(self) -> int:
        """Frames trained on so far."""
        return self.updates * self.config.frames_per_update

    def _final_values(self, info: dict, memory: Tensor, cut: np.ndarray) -> Tensor:
        """V(final observation) of the environments in ``cut``, with their memory after the step."""
        idx = np.flatnonzero(cut)
        final = torch.as_tensor(np.stack([info["final_obs"][i] for i in idx]))
        _, value, _, _ = self.model(final, memory[idx])
        return value

    @torch.no_grad()
    def collect(self) -> Rollout:
        """N x T steps of experience with advantages (the model in training mode)."""
        cfg, model = self.config, self.model
        model.train()
        steps, n = cfg.steps_per_env, cfg.num_envs
        obs = torch.empty(steps, *self.obs.shape, dtype=self.obs.dtype)
        memory = torch.empty(steps, n, model.memory_size)
        mask, action, log_prob, value, reward, done = (torch.empty(steps, n) for _ in range(6))
        for t in range(steps):
            logits, value[t], new_memory, gates = model(self.obs, self.memory * self.mask[:, None])
            action[t] = sample_actions(logits)
            log_prob[t] = logits.gather(1, action[t, :, None].long())[:, 0]
            obs[t], memory[t], mask[t] = self.obs, self.memory, self.mask
            next_obs, rew, term, trunc, info = self.envs.step(action[t].long().numpy())
            reward[t] = torch.as_tensor(rew, dtype=torch.float32)
            ended = term | trunc
            cut = trunc & ~term
            if cfg.bootstrap_truncation and cut.any():
                reward[t, cut] += cfg.gamma * self._final_values(info, new_memory, cut)
            done[t] = torch.as_tensor(ended, dtype=torch.float32)
            self._log(rew, ended, gates)
            self.obs, self.memory, self.mask = torch.as_tensor(next_obs), new_memory, 1 - done[t]
        _, last_value, _, _ = model(self.obs, self.memory * self.mask[:, None])
        adv = gae(reward, value, done, last_value, cfg.gamma, cfg.gae_lambda)

        def flat(x: Tensor) -> Tensor:  # [T, N, ...] -> [N T, ...], environment-major
            return x.transpose(0, 1).reshape(n * steps, *x.shape[2:])

        return Rollout(flat(obs), flat(memory), flat(mask), flat(action).long(), flat(log_prob),
                       flat(value), flat(adv), flat(value + adv), flat(reward), flat(done))

    def _log(self, reward: np.ndarray, ended: np.ndarray, gates: Tensor | None) -> None:
        self._ep_return += reward.astype(np.float32)
        self._ep_frames += 1
        if gates is not None:
            self._ep_gates += (gates > 0).sum(1).numpy()
        for i in np.flatnonzero(ended):
            self.episodes.append({"return": float(self._ep_return[i]),
                                  "frames": int(self._ep_frames[i]),
                                  "gate_openings": float(self._ep_gates[i])})
        self._ep_return[ended] = 0.0
        self._ep_frames[ended] = 0
        self._ep_gates[ended] = 0

    def loss(self, exps: Rollout, starts: Tensor) -> tuple[Tensor, dict]:
        """The loss of one batch of chunks starting at ``starts`` (module doc); updates memories.

        Returns:
            The loss (averaged over the R steps) and its parts as floats.
        """
        cfg, model, rec = self.config, self.model, self.config.recurrence
        idx = starts[None, :] + torch.arange(rec)[:, None]  # [R, chunks]
        emb = model.embed(exps.obs[idx.flatten()]).view(rec, len(starts), -1)
        ys, memories, gates = model.unroll(emb, exps.memory[starts], exps.mask[idx])
        exps.memory[idx[1:]] = memories[:-1].detach()  # for the later passes
        logits, value = model.heads(ys.flatten(0, 1))
        flat = idx.flatten()
        entropy, log_prob = entropy_and_log_prob(logits, exps.action[flat])
        entropy = entropy.mean()
        p_loss = policy_loss(log_prob, exps.log_prob[flat], exps.advantage[flat], cfg.clip_eps)
        v_loss = value_loss(value, exps.value[flat], exps.returns[flat], cfg.clip_eps)
        loss = p_loss - cfg.entropy_coef * entropy + cfg.value_loss_coef * v_loss
        parts = {"policy_loss": p_loss.item(), "value_loss": v_loss.item(),
                 "entropy": entropy.item()}
        if gates is not None:
            gate_reg = mean_gate_penalty(gates)
            loss = loss + cfg.gate_penalty * gate_reg
            parts["gate_reg"] = gate_reg.item()
        return loss, parts

    def update(self, exps: Rollout) -> dict:
        """``epochs`` passes of PPO over ``exps``; returns the mean loss parts and grad norm."""
        cfg = self.config
        self.model.train()
        per_batch = cfg.batch_size // cfg.recurrence
        logs: dict[str, list[float]] = {}
        for _ in range(cfg.epochs):
            starts = chunk_starts(cfg.frames_per_update, cfg.steps_per_env, cfg.recurrence,
                                  self.passes % 2 == 1)
            self.passes += 1
            for inds in starts.split(per_batch):
                loss, parts = self.loss(exps, inds)
                self.optimizer.zero_grad()
                loss.backward()
                norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(),
                                                      cfg.max_grad_norm)
                self.optimizer.step()
                for key, value in {**parts, "grad_norm": float(norm)}.items():
                    logs.setdefault(key, []).append(value)
        self.updates += 1
        return {key: float(np.mean(values)) for key, values in logs.items()}

    def train_step(self) -> dict:
        """One collect + update; returns the update's logs with ``fps`` (frames per second)."""
        start = time.perf_counter()
        logs = self.update(self.collect())
        logs["fps"] = self.config.frames_per_update / (time.perf_counter() - start)
        return logs

    def progress(self) -> dict:
        """The counters a checkpoint stores: updates, passes, frames."""
        return {"updates": self.updates, "passes": self.passes, "frames": self.frames}

    def restore(self, data: dict) -> None:
        """Continues from a checkpoint dict (:func:`rl.checkpoint.read_policy`).

        Restores the weights, Adam's state, the counters and the global torch generator; the
        environments start fresh episodes seeded ``seed + 100_003 * updates`` (their mid-episode
        state is not stored), so a resumed run is reproducible but not bit-identical to an
        uninterrupted one.
        """
        self.model.load_state_dict(data["state_dict"])
        if data["optimizer"] is not None:
            self.optimizer.load_state_dict(data["optimizer"])
        self.updates, self.passes = data["progress"]["updates"], data["progress"]["passes"]
        torch.set_rng_state(data["rng"])
        self.reset_envs(self.config.seed + 100_003 * self.updates)

    def close(self) -> None:
        """Closes the environments."""
        self.envs.close()
