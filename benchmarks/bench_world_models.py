"""Training-step and rollout speed of the world models, in one process on one thread.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_world_models.py [--repeats 15]
        [--rounds 3] [--compile]

Training step = forward + backward + grad-norm clipping (0.1) + Adam step (eps 1e-4; the same
``make_optimizer`` / ``clip_and_step`` as ``gatelord train``: fused Adam, foreach norm) with RRC
sizes, B=128, T=49, teacher_prob 0.5, training mode (gate noise on), gate_reg weight 1e-3.
Each configuration is timed in ``--rounds`` interleaved rounds of ``--repeats`` steps after
warm-up, as process CPU time (time spent waiting for a busy neighbour on the shared cores does
not count), and the median step is printed. The baselines have one path (PyTorch's fused cells
stepped in Python, their fastest eager form): ``impl`` only selects GateL0RD's. Rollout
throughput: N=256, H=100 from an observed state, in rollouts (candidate sequences) per second.

``--compile`` also times ``torch.compile`` of the whole unrolled training forward for GateL0RD
(reference cell) and GRU; compilation takes minutes and is reported separately.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

from world_models import MODEL_TYPES, build_model, default_model_config, fused_steps
from world_models.train import clip_and_step, default_train_config, make_optimizer

B, T, N, H = 128, 49, 256, 100
TRAIN_CONFIG = default_train_config("rrc", "gatelord", lr=1e-3)  # Adam eps 1e-4, clip 0.1


def _data(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(B, T + 1, 4, generator=g) * 2 - 1
    act = torch.rand(B, T, 2, generator=g) * 2 - 1
    return obs, act


def _train_step_fn(model, forward=None, loops="auto"):
    obs, act = _data()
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


def _bench_train(configs: dict[str, tuple[object, str]], repeats: int,
                 rounds: int) -> dict[str, float]:
    steps = {}
    for name, (cfg, loops) in configs.items():
        torch.manual_seed(0)
        steps[name] = _train_step_fn(build_model(cfg).train(), loops=loops)
        _time(steps[name], 3)  # warm-up
    samples: dict[str, list[float]] = {name: [] for name in configs}
    for _ in range(rounds):
        for name, step in steps.items():
            samples[name] += _time(step, repeats)
    return {name: statistics.median(s) * 1e3 for name, s in samples.items()}


def _bench_rollout(model_type: str, repeats: int) -> float:
    torch.manual_seed(0)
    model = build_model(default_model_config("rrc", model_type)).eval()
    obs, act = _data()
    state = model.observe(obs[0, :6], act[0, :5])
    seqs = torch.rand(N, H, 2) * 2 - 1
    model.rollout(obs[0, 5], seqs, state)
    times = _time(lambda: model.rollout(obs[0, 5], seqs, state), repeats)
    return N / statistics.median(times)


def _bench_compile(repeats: int) -> None:
    """``torch.compile`` of the whole unrolled sequence (T fixed), GateL0RD reference and GRU."""
    for model_type in ("gatelord", "gru"):
        torch.manual_seed(0)
        model = build_model(default_model_config("rrc", model_type, impl="reference")).train()
        model._unroll = torch.compile(model._unroll, dynamic=False)
        step = _train_step_fn(model)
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument(
        "--compile",
        action="store_true",
        help="also time torch.compile of the unrolled sequence (minutes)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(
        f"torch {torch.__version__}, threads {torch.get_num_threads()}, "
        f"B={B} T={T} RRC sizes, teacher_prob 0.5"
    )
    loops = fused_steps.backend()
    print(f"fast path's time loops: {loops}")
    configs = {"gatelord/reference": (default_model_config("rrc", "gatelord", impl="reference"),
                                      loops)}
    configs["gatelord/fused"] = (default_model_config("rrc", "gatelord"), loops)
    if loops == "native":
        configs["gatelord/fused-python"] = (default_model_config("rrc", "gatelord"), "python")
    for model_type in MODEL_TYPES[1:]:
        configs[model_type] = (default_model_config("rrc", model_type), loops)
    ms = _bench_train(configs, args.repeats, args.rounds)
    print("training step (forward + backward + clip + Adam), median ms:")
    for name, value in ms.items():
        print(f"  {name:20s} {value:7.2f} ms")
    print(f"ratio GateL0RD(fused) / GRU          = {ms['gatelord/fused'] / ms['gru']:.2f}")
    print(
        f"ratio GateL0RD(reference) / (fused)  = "
        f"{ms['gatelord/reference'] / ms['gatelord/fused']:.2f}"
    )
    if "gatelord/fused-python" in ms:
        print(f"ratio GateL0RD(fused, Python loops) / (fused, compiled loops) = "
              f"{ms['gatelord/fused-python'] / ms['gatelord/fused']:.2f}")
    print(f"rollout throughput, N={N} H={H}, eval, rollouts/s:")
    for model_type in MODEL_TYPES:
        print(f"  {model_type:9s} {_bench_rollout(model_type, args.repeats):9.0f}")
    if args.compile:
        print("torch.compile of the unrolled training forward (reference cell / GRUCell):")
        _bench_compile(args.repeats)


if __name__ == "__main__":
    main()
