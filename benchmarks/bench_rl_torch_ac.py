"""Frames per second of our PPO loop (rl/ppo.py) against torch-ac 1.4.0's ``PPOAlgo``.

Both train the same model (:class:`rl.model.ACModel`, the LSTM agent with rl-starter-files'
``ACModel`` architecture, behind torch-ac's ``RecurrentACModel`` interface) with the same
settings (16 envs x 128 steps per update, 4 epochs, batch 256, recurrence 32, gamma and GAE
lambda 0.99, Adam lr 1e-3 eps 1e-4, grad-norm clip 0.1) on the same environment, in one
process with one torch thread. They are timed in turns (ours LSTM, ours GateL0RD, torch-ac
LSTM, ...) after one warm-up update each, so load changes on the machine hit all alike.

torch-ac steps its environments in forked worker processes (``ParallelEnv``: one per
environment but the first). With ``--cores 1`` (the default) the process and its workers are
pinned to one CPU (``os.sched_setaffinity``), so both loops get one core; ``--cores 0`` leaves
the affinity as it is. The workers are terminated in a ``finally`` and are made to die with the
benchmark (``PR_SET_PDEATHSIG``) if it is killed. The observations are preprocessed as
rl-starter-files does (one ``numpy.array`` of the views, then ``torch.tensor``).

``--crosscheck`` compares instead one update of both from the same initial weights, the same
torch generator state and the same environment seeds (so the same first rollout): the
rollouts, the per-batch losses and gradient norms (same chunk order) and the parameters after
the update.

Without torch-ac installed (``pip install -e '.[bench]'``) only our loops are timed.

All environments observe through :func:`rl.envs.fast_view` (what our trainer uses), or with
``--view minigrid`` through MiniGrid's own ``gen_obs`` (the same observations, slower).

Usage: OMP_NUM_THREADS=1 python benchmarks/bench_rl_torch_ac.py [--updates 3]
    [--env MiniGrid-DoorKey-5x5-v0] [--cores 1] [--view fast|minigrid] [--crosscheck]
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import ctypes
import dataclasses
import os
import signal
import sys
import time
from collections.abc import Iterator

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from rl.envs import make_env, make_vector_env
from rl.model import ACModel
from rl.ppo import PPO, PPOConfig, Rollout

try:  # sets the multiprocessing start method to "fork" at import
    import torch_ac
    from torch_ac.utils import penv
except ImportError:  # the `bench` extra is not installed
    torch_ac = None


class TorchACModel(nn.Module):
    """:class:`rl.model.ACModel` behind torch-ac's ``RecurrentACModel`` interface."""

    recurrent = True

    def __init__(self, model: ACModel) -> None:
        super().__init__()
        self.model = model

    @property
    def memory_size(self) -> int:
        """M."""
        return self.model.memory_size

    def forward(self, obs: torch.Tensor, memory: torch.Tensor):
        """``(Categorical, value, memory)`` as torch-ac expects."""
        logits, value, memory, _ = self.model(obs, memory)
        return torch.distributions.Categorical(logits=logits), value, memory


def preprocess_obss(obss, device=None) -> torch.Tensor:
    """rl-starter-files' preprocessing of the views: one array, then one tensor."""
    return torch.tensor(np.array(obss), device=device)


class SeededFirstReset(gym.Wrapper):
    """Seeds the first ``reset`` (torch-ac's ``ParallelEnv`` resets without a seed)."""

    def __init__(self, env: gym.Env, seed: int) -> None:
        super().__init__(env)
        self._seed: int | None = seed

    def reset(self, **kwargs):
        """``env.reset``, with ``seed`` the first time."""
        if self._seed is not None:
            kwargs.setdefault("seed", self._seed)
            self._seed = None
        return self.env.reset(**kwargs)


def _worker_dying_with_parent(conn, env) -> None:
    """torch-ac's worker loop, asked to receive SIGTERM when the benchmark dies."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    with contextlib.suppress(EOFError, KeyboardInterrupt):
        _TORCH_AC_WORKER(conn, env)


if torch_ac is not None:
    _TORCH_AC_WORKER = penv.worker
    penv.worker = _worker_dying_with_parent  # looked up by ParallelEnv.__init__


def make_torch_ac(cfg: PPOConfig, model: ACModel, fast: bool = True) -> torch_ac.PPOAlgo:
    """torch-ac's ``PPOAlgo`` with ``cfg``'s settings; environment i seeded ``cfg.seed + i``.

    ``fast``: the environments observe through :func:`rl.envs.fast_view`, as ours do.
    """
    envs = [SeededFirstReset(make_env(cfg.env_id, max_steps=cfg.max_steps, fast=fast),
                             cfg.seed + i) for i in range(cfg.num_envs)]
    return torch_ac.PPOAlgo(
        envs, TorchACModel(model), torch.device("cpu"), cfg.steps_per_env, cfg.gamma, cfg.lr,
        cfg.gae_lambda, cfg.entropy_coef, cfg.value_loss_coef, cfg.max_grad_norm,
        cfg.recurrence, cfg.adam_eps, cfg.clip_eps, cfg.epochs, cfg.batch_size,
        preprocess_obss)


@contextlib.contextmanager
def reaped_children() -> Iterator[None]:
    """Terminates every child process (torch-ac's workers) on the way out, also on SIGTERM."""
    import multiprocessing

    previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        yield
    finally:
        for child in multiprocessing.active_children():
            child.terminate()
        for child in multiprocessing.active_children():
            child.join(5)
        signal.signal(signal.SIGTERM, previous)


def pin_cores(cores: int) -> None:
    """Pins this process (and the workers it forks later) to its first ``cores`` CPUs."""
    if cores > 0 and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:cores])


def ppo(cfg: PPOConfig, fast: bool = True) -> PPO:
    """Our trainer; ``fast=False``: its environments observe through MiniGrid's own code."""
    trainer = PPO(cfg)
    if not fast:
        trainer.envs.close()
        trainer.envs = make_vector_env(cfg.env_id, cfg.num_envs, cfg.max_steps, fast=False)
        trainer.reset_envs(cfg.seed)
    return trainer


def time_loops(cfg: PPOConfig, cells: list[str], updates: int, with_torch_ac: bool,
               fast: bool = True) -> None:
    """Times collect + update of each loop in turns and prints frames/s and the ratios."""
    loops = {}
    for cell in cells:
        torch.manual_seed(cfg.seed)
        trainer = ppo(dataclasses.replace(cfg, cell=cell), fast)
        loops[f"ours {cell}"] = (trainer.collect, trainer.update, trainer.close)
    if with_torch_ac:
        torch.manual_seed(cfg.seed)
        algo = make_torch_ac(cfg, ACModel(7, "lstm", cfg.hidden_size), fast)
        loops["torch-ac lstm"] = (lambda: algo.collect_experiences()[0],
                                  algo.update_parameters, lambda: None)
    times = {name: [0.0, 0.0] for name in loops}
    for collect, update, _ in loops.values():  # warm-up
        update(collect())
    for _ in range(updates):
        for name, (collect, update, _) in loops.items():
            start = time.perf_counter()
            exps = collect()
            mid = time.perf_counter()
            update(exps)
            times[name][0] += mid - start
            times[name][1] += time.perf_counter() - mid
    for _, _, close in loops.values():
        close()
    frames = updates * cfg.frames_per_update
    print(f"{cfg.env_id} ({'fast' if fast else 'MiniGrid'} views), {updates} updates of "
          f"{cfg.frames_per_update} frames per loop, {len(os.sched_getaffinity(0))} core(s), "
          f"{torch.get_num_threads()} torch thread(s)")
    print(f"{'loop':16s} {'loop f/s':>9s} {'collect f/s':>12s} {'update f/s':>11s}")
    fps = {}
    for name, (collect, update) in times.items():
        fps[name] = frames / (collect + update)
        print(f"{name:16s} {fps[name]:9.0f} {frames / collect:12.0f} {frames / update:11.0f}")
    if "ours lstm" in fps and "ours gatelord" in fps:
        print(f"GateL0RD / LSTM loop time (ours): {fps['ours lstm'] / fps['ours gatelord']:.2f}x")
    if "torch-ac lstm" in fps:
        for cell in cells:
            print(f"ours {cell} / torch-ac lstm frames/s: "
                  f"{fps[f'ours {cell}'] / fps['torch-ac lstm']:.2f}x")


def _largest(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max())


ROLLOUT_FIELDS = {"obs": "obs", "action": "action", "reward": "reward", "value": "value",
                  "log_prob": "log_prob", "memory": "memory", "advantage": "advantage",
                  "returns": "returnn"}


def crosscheck(cfg: PPOConfig, updates: int = 1) -> list[dict]:
    """``updates`` collects + updates of ours and of torch-ac from the same state (module doc).

    Before every collect torch-ac's model gets our model's weights and the global torch
    generator our generator's state, so both start each update from the same state; torch-ac
    then updates on its own rollout with the chunks our update used.

    Returns:
        Per update the largest absolute differences (rollout fields, per-batch gradient norms,
        the last epoch's mean losses, parameters after the update) and, for scale, our grad
        norms and the largest parameter change.
    """
    torch.manual_seed(cfg.seed)
    ours = PPO(cfg)
    theirs_model = ACModel(7, cfg.cell, cfg.hidden_size, gate_noise_std=cfg.gate_noise_std)
    algo = make_torch_ac(cfg, theirs_model)
    batches: list[tuple[torch.Tensor, dict]] = []
    original_loss = ours.loss

    def recorded_loss(exps_: Rollout, inds: torch.Tensor):
        loss, parts = original_loss(exps_, inds)
        batches.append((inds.clone(), parts))
        return loss, parts

    ours.loss = recorded_loss
    reports = []
    for _ in range(updates):
        report: dict[str, float] = {}
        before = copy.deepcopy(ours.model.state_dict())
        theirs_model.load_state_dict(before)
        rng = torch.get_rng_state()
        exps = ours.collect()
        after_collect = torch.get_rng_state()
        torch.set_rng_state(rng)
        texps, _ = algo.collect_experiences()
        assert torch.equal(torch.get_rng_state(), after_collect), "the collects drew differently"
        for field, theirs in ROLLOUT_FIELDS.items():
            report[f"rollout {field}"] = _largest(getattr(exps, field), getattr(texps, theirs))
        report["rollout mask"] = _largest(exps.mask, texps.mask[:, 0])
        report["episodes ended in the rollout"] = float(exps.done.sum())
        batches.clear()
        ours_grad = _grad_norms(ours.model, lambda exps=exps: ours.update(exps))
        per_epoch = _batches_per_epoch(cfg, ours.passes - cfg.epochs)
        inds = [b.numpy() for b, _ in batches]
        groups = iter([inds[sum(per_epoch[:e]):sum(per_epoch[:e + 1])]
                       for e in range(cfg.epochs)])
        algo._get_batches_starting_indexes = lambda groups=groups: next(groups)
        theirs_logs: list[dict] = []
        theirs_grad = _grad_norms(theirs_model, lambda logs=theirs_logs, texps=texps: logs.append(
            algo.update_parameters(texps)))
        report["grad norm per batch"] = float(np.abs(np.array(ours_grad) - theirs_grad).max())
        report["grad norm (ours, mean)"] = float(np.mean(ours_grad))
        report["batches clipped (ours)"] = float(np.sum(np.array(ours_grad) > cfg.max_grad_norm))
        last = [parts for _, parts in batches[-per_epoch[-1]:]]
        for key in ("policy_loss", "value_loss", "entropy"):
            report[f"{key}, last epoch's mean"] = abs(
                float(np.mean([p[key] for p in last])) - float(theirs_logs[-1][key]))
        after, theirs_after = ours.model.state_dict(), theirs_model.state_dict()
        report["parameters after the update"] = max(_largest(after[k], theirs_after[k])
                                                    for k in after)
        report["parameter change (ours)"] = max(_largest(after[k], before[k]) for k in after)
        reports.append(report)
    ours.close()
    return reports


def _batches_per_epoch(cfg: PPOConfig, first_pass: int) -> list[int]:
    """Batches in each epoch of an update whose first epoch is pass ``first_pass``."""
    per_batch = cfg.batch_size // cfg.recurrence
    counts = []
    for e in range(cfg.epochs):
        chunks = cfg.frames_per_update // cfg.recurrence
        if (first_pass + e) % 2 == 1:  # shifted: each environment's last chunk dropped
            chunks -= cfg.num_envs
        counts.append(-(-chunks // per_batch))
    return counts


def _grad_norms(model: nn.Module, run) -> list[float]:
    """The total gradient norm before clipping of every optimizer step ``run`` makes."""
    norms: list[float] = []
    original = torch.nn.utils.clip_grad_norm_

    def recording(parameters, max_norm, *args, **kwargs):
        parameters = list(parameters)
        norm = original(parameters, max_norm, *args, **kwargs)
        if parameters and parameters[0] is next(model.parameters()):
            norms.append(float(norm))
        return norm

    torch.nn.utils.clip_grad_norm_ = recording
    try:
        run()
    finally:
        torch.nn.utils.clip_grad_norm_ = original
    return norms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=3, help="timed updates per loop")
    parser.add_argument("--env", default="MiniGrid-DoorKey-5x5-v0")
    parser.add_argument("--cells", default="lstm,gatelord", help="our cells to time")
    parser.add_argument("--cores", type=int, default=1, help="CPUs to pin to (0: no pinning)")
    parser.add_argument("--view", choices=("fast", "minigrid"), default="fast",
                        help="the environments' views for every loop: rl.envs.fast_view or "
                        "MiniGrid's own gen_obs (the same observations)")
    parser.add_argument("--crosscheck", action="store_true",
                        help="compare the updates of both from the same state instead")
    parser.add_argument("--crosscheck-updates", type=int, default=2,
                        help="updates the cross-check compares")
    parser.add_argument("--crosscheck-cell", choices=("lstm", "gatelord"), default="lstm",
                        help="cell of the cross-check (gatelord: no gate noise, no L0 term)")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="the environments' time limit (default: MiniGrid's own)")
    parser.add_argument("--bootstrap-truncation", action="store_true",
                        help="cross-check with our truncation bootstrap (torch-ac has none)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    pin_cores(args.cores)
    cfg = PPOConfig(env_id=args.env, max_steps=args.max_steps)
    if torch_ac is None and args.crosscheck:
        sys.exit("--crosscheck needs torch-ac: pip install -e '.[bench]'")
    if torch_ac is None:
        print("torch-ac is not installed (pip install -e '.[bench]'): timing our loops only")
    with reaped_children():
        if args.crosscheck:
            check = dataclasses.replace(
                cfg, cell=args.crosscheck_cell, bootstrap_truncation=args.bootstrap_truncation)
            if check.cell == "gatelord":  # torch-ac has no L0 term; noise is drawn differently
                check = dataclasses.replace(check, gate_penalty=0.0, gate_noise_std=0.0)
            reports = crosscheck(check, args.crosscheck_updates)
            print(f"{check.env_id}, {check.cell}, max_steps {check.max_steps}, bootstrap "
                  f"truncation {check.bootstrap_truncation}: largest |ours - torch-ac| per update")
            for key in reports[0]:
                print(f"{key:40s} " + " ".join(f"{r[key]:10.3g}" for r in reports))
        else:
            time_loops(cfg, args.cells.split(","), args.updates, torch_ac is not None,
                       args.view == "fast")


if __name__ == "__main__":
    main()
