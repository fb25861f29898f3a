"""Training-step and rollout speed of the world models, in one process on one thread.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_world_models.py [--repeats 8]
        [--rounds 6] [--tasks rrc shepherd fetch fetch-diverse billiard] [--scaling]
        [--no-rollout]
        [--compile]

Training step = forward + backward + grad-norm clipping (0.1) + Adam step (eps 1e-4; the same
``make_optimizer`` / ``clip_and_step`` as ``gatelord train``: fused Adam, foreach norm), B=128,
teacher_prob 0.5, training mode (gate noise on), gate_reg weight 1e-3, with each task's sizes
from ``default_model_config``: RRC T=49 (f_pre 32-16-8, f_init 16), Shepherd T=99 (f_pre
64-32-16, f_init 64-32-16 on two inputs), Fetch on the grasp sets T=24 (latent 16, one-layer
cells, D.7) and on the diverse set T=49 (3-layer g/r networks, 3 stacked baseline cells, D.8).
Every model type is timed on its fast path (``fused``; the Clockwork RNN has only the reference
path) and its plain per-step reference path
(``reference``: the cell looped in Python; for the baselines PyTorch's ``nn.GRUCell`` etc.),
and ``fused-python`` runs the fast path's time loops in Python instead of compiled. Each
configuration is timed in ``--rounds`` interleaved rounds of ``--repeats`` steps after warm-up,
as process CPU time (time spent waiting for a busy neighbour on the shared cores does not
count); the median step is printed, and each ratio is the median over the rounds of the two
configurations' median steps within one round (robust to a neighbour's load changing).
``--scaling`` also times GateL0RD and GRU with each task's sizes at T=49 and T=99 (linear in T?).
Rollout throughput: N=256, H=100 from an observed state, in rollouts (candidate sequences) per
second, fused and reference.

``--compile`` also times ``torch.compile`` of the whole unrolled training forward for GateL0RD
(reference cell) and GRU; compilation takes minutes and is reported separately.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import torch
import torch.nn.functional as F

from world_models import MODEL_TYPES, build_model, default_model_config, fused_steps
from world_models.train import clip_and_step, default_train_config, make_optimizer

B, N, H = 128, 256, 100
# benchmark name -> (task, dataset, T): the sizes default_model_config gives for that data
SIZES = {"rrc": ("rrc", None, 49), "shepherd": ("shepherd", None, 99),
         "fetch": ("fetch", "grasp", 24), "fetch-diverse": ("fetch", "diverse", 49),
         "billiard": ("billiard", None, 49)}
STEPS = {name: steps for name, (_, _, steps) in SIZES.items()}
SCALING = ("rrc", "shepherd")  # --scaling compares these two tasks' sizes at T=49 and T=99
FUSED = ("gatelord", "lstm", "gru", "elman")  # model types with a fast path
TRAIN_CONFIG = default_train_config("rrc", "gatelord", lr=1e-3)  # Adam eps 1e-4, clip 0.1


def _data(cfg, steps: int, batch: int = B, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(batch, steps + 1, cfg.obs_dim, generator=g) * 2 - 1
    act = torch.rand(batch, steps, cfg.act_dim, generator=g) * 2 - 1
    return obs, act


def _train_step_fn(model, steps: int, forward=None, loops="auto"):
    obs, act = _data(model.config, steps)
    opt = make_optimizer(model.parameters(), TRAIN_CONFIG)
    gen = torch.Generator().manual_seed(1)
    forward = forward or model

    def step() -> None:
        with fused_steps.use(loops):
            out = forward(obs, act, teacher_prob=0.5, generator=gen)
            loss = F.mse_loss(out.pred_obs, obs[:, 1:]) + 1e-3 * out.gate_reg
            opt.zero_grad(set_to_none=True)
            loss.backward()
        clip_and_step(model.parameters(), opt, TRAIN_CONFIG.grad_clip)

    return step


def _time(fn, repeats: int) -> list[float]:
    """CPU seconds of the process per call (a busy neighbour inflates wall time, not this)."""
    out = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        out.append(time.process_time() - t0)
    return out


def _bench_train(configs: dict[str, tuple[object, int, str]], repeats: int,
                 rounds: int) -> dict[str, list[float]]:
    """Per configuration, the median ms of each of ``rounds`` interleaved rounds."""
    steps = {}
    for name, (cfg, length, loops) in configs.items():
        torch.manual_seed(0)
        steps[name] = _train_step_fn(build_model(cfg).train(), length, loops=loops)
        _time(steps[name], 3)  # warm-up
    per_round: dict[str, list[float]] = {name: [] for name in configs}
    for _ in range(rounds):
        for name, step in steps.items():
            per_round[name].append(statistics.median(_time(step, repeats)) * 1e3)
    return per_round


def _ratio(per_round: dict[str, list[float]], name: str, base: str) -> float:
    """Median over the rounds of ``name`` / ``base`` within the same round."""
    return statistics.median(a / b for a, b in zip(per_round[name], per_round[base],
                                                    strict=True))


def _bench_rollout(cfg, repeats: int, rounds: int) -> float:
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    obs, act = _data(cfg, 6, batch=1)
    state = model.observe(obs[0, :6], act[0, :5])
    seqs = torch.rand(N, H, cfg.act_dim) * 2 - 1
    model.rollout(obs[0, 5], seqs, state)
    times = []
    for _ in range(rounds):
        times += _time(lambda: model.rollout(obs[0, 5], seqs, state), repeats)
    return N / statistics.median(times)


def _bench_compile(repeats: int) -> None:
    """``torch.compile`` of the whole unrolled sequence (T fixed), GateL0RD reference and GRU."""
    for model_type in ("gatelord", "gru"):
        torch.manual_seed(0)
        model = build_model(default_model_config("rrc", model_type, impl="reference")).train()
        model._unroll = torch.compile(model._unroll, dynamic=False)
        step = _train_step_fn(model, STEPS["rrc"])
        t0 = time.perf_counter()
        try:
            step()
        except Exception as error:  # no compiler, unsupported op, ...: report and go on
            print(f"  compiled {model_type:9s} failed: {type(error).__name__}: {error}"[:200])
            continue
        compile_s = time.perf_counter() - t0
        _time(step, 3)
        ms = statistics.median(_time(step, repeats)) * 1e3
        print(
            f"  compiled {model_type:9s} {ms:7.2f} ms   (first step, compiling: "
            f"{compile_s:.0f} s wall)"
        )


def _config(name: str, model_type: str):
    task, dataset, _ = SIZES[name]
    return default_model_config(task, model_type, dataset)


def _task_configs(task: str, loops: str) -> dict[str, tuple[object, int, str]]:
    steps, configs = STEPS[task], {}
    for model_type in MODEL_TYPES:
        cfg = _config(task, model_type)
        if model_type in FUSED:
            configs[f"{model_type}/fused"] = (cfg, steps, loops)
            if loops == "native":
                configs[f"{model_type}/fused-python"] = (cfg, steps, "python")
        configs[f"{model_type}/reference"] = (dataclasses.replace(cfg, impl="reference"), steps,
                                              loops)
    return configs


def _report_train(task: str, per_round: dict[str, list[float]]) -> None:
    print(f"== {task}: T={STEPS[task]}, training step (forward + backward + clip + Adam), "
          f"median ms, and / GateL0RD fused (median of the per-round ratios):")
    for name, values in per_round.items():
        print(f"  {name:22s} {statistics.median(values):7.2f} ms   "
              f"{_ratio(per_round, name, 'gatelord/fused'):5.2f}x")
    worst = max(_ratio(per_round, f"{m}/fused", "gatelord/fused") for m in FUSED[1:])
    print(f"  every baseline fused / GateL0RD fused <= {worst:.2f} (goal 1.2)")
    for model_type in FUSED:
        line = (f"  {model_type:9s} reference / fused = "
                f"{_ratio(per_round, f'{model_type}/reference', f'{model_type}/fused'):.2f}")
        if f"{model_type}/fused-python" in per_round:
            python_loops = _ratio(per_round, f"{model_type}/fused-python", f"{model_type}/fused")
            line += f", Python loops / compiled = {python_loops:.2f}"
        print(line)


def _scaling_configs(loops: str) -> dict[str, tuple[object, int, str]]:
    configs = {}
    for task in SCALING:
        for model_type in ("gatelord", "gru"):
            for steps in (49, 99):
                configs[f"{task}/{model_type}/T={steps}"] = (
                    default_model_config(task, model_type), steps, loops)
    return configs


def _report_scaling(per_round: dict[str, list[float]]) -> None:
    print("== like with like: each task's sizes at T=49 and T=99 (fused), median ms per step:")
    for task in SCALING:
        for model_type in ("gatelord", "gru"):
            short, long = f"{task}/{model_type}/T=49", f"{task}/{model_type}/T=99"
            print(f"  {task:8s} {model_type:9s} T=49 {statistics.median(per_round[short]):7.2f} "
                  f"ms, T=99 {statistics.median(per_round[long]):7.2f} ms, ratio "
                  f"{_ratio(per_round, long, short):.2f} (linear: {99 / 49:.2f})")
    for model_type in ("gatelord", "gru"):
        sizes = [_ratio(per_round, f"shepherd/{model_type}/T={t}", f"rrc/{model_type}/T={t}")
                 for t in (49, 99)]
        print(f"  {model_type:9s} Shepherd sizes / RRC sizes at the same T: "
              f"{sizes[0]:.2f} (T=49), {sizes[1]:.2f} (T=99)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--tasks", nargs="+", default=list(STEPS), choices=list(STEPS))
    parser.add_argument("--scaling", action="store_true",
                        help="also time GateL0RD and GRU with both tasks' sizes at T=49, 99")
    parser.add_argument("--no-rollout", action="store_true", help="skip the rollout throughput")
    parser.add_argument(
        "--compile",
        action="store_true",
        help="also time torch.compile of the unrolled sequence (minutes)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    loops = fused_steps.backend()
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, B={B}, "
          f"teacher_prob 0.5; fast path's time loops: {loops}")
    for task in args.tasks:
        _report_train(task, _bench_train(_task_configs(task, loops), args.repeats, args.rounds))
    if args.scaling:
        _report_scaling(_bench_train(_scaling_configs(loops), args.repeats, args.rounds))
    if not args.no_rollout:
        for task in args.tasks:
            print(f"== {task}: rollout throughput, N={N} H={H}, eval, rollouts/s "
                  f"(fused, reference, fused / reference):")
            for model_type in MODEL_TYPES:
                cfg = _config(task, model_type)
                fast = _bench_rollout(cfg, args.repeats, args.rounds)
                ref = _bench_rollout(dataclasses.replace(cfg, impl="reference"), args.repeats,
                                     args.rounds)
                print(f"  {model_type:9s} {fast:9.0f} {ref:9.0f}   {fast / ref:5.2f}x")
    if args.compile:
        print("torch.compile of the unrolled training forward (reference cell / GRUCell):")
        _bench_compile(args.repeats)


if __name__ == "__main__":
    main()
