"""Ensemble speed: K members' rollout against one model's, in one process, 1 thread.

Times, at planning sizes (N = 256 candidates, the task's horizon and model sizes, untrained
weights: speed does not depend on them), from a state that ``observe`` filtered from a 10-step
history:

* ``single``: one model's rollout (its fused path);
* ``fused``: the ensemble's rollout, all K members in one fused time loop over their stacked
  weights (``Ensemble.rollout_fused``, what ``Ensemble.rollout`` runs for fused members);
* ``loop``: a Python loop over the members, each on its fused path (``Ensemble.rollout_loop``);
* ``vmap``: all K members in one ``torch.func.vmap`` call of the reference path
  (``Ensemble.rollout_vmap``);
* ``single K*N``: one model's rollout of K * N candidates (its fused path): what any batched
  path costs at least if the rollout's time grows with the candidates times the widths;

and one iCEM MPC step (3 iterations, ``observe`` + ``plan``, mean member cost) with the single
model and the ensemble on each path, and with the ``fixed`` cost (each candidate on its own
member only, ``Ensemble.rollout_assigned``). Calls are interleaved round by round and the
median per call is printed with the ratios to ``single``. ``--fast-tanh`` adds the single
model's and the fused ensemble's rollout and MPC step with ``fast_tanh`` on (copies of the same
members), in the same rounds, with their ratios to the single model with ``fast_tanh`` and to
the exact calls.

Usage: python benchmarks/bench_ensemble.py [--members 3] [--rounds 20] [--cpu-time]
    [--task rrc] [--model gatelord] [--fast-tanh]
"""

import argparse
import copy
import statistics
import time

import torch

from planner import make_optimizer, member_cost
from tasks import get_task
from world_models.config import default_model_config
from world_models.ensemble import Ensemble
from world_models.model import build_model


def _timer(fn, clock):
    def timed():
        start = clock()
        fn()
        return 1e3 * (clock() - start)

    return timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--task", default="rrc")
    parser.add_argument("--model", default="gatelord")
    parser.add_argument("--population", type=int, default=256)
    parser.add_argument("--cpu-time", action="store_true", help="process CPU time, not wall")
    parser.add_argument("--fast-tanh", action="store_true", help="also time fast_tanh on")
    args = parser.parse_args()
    torch.set_num_threads(1)
    clock = time.process_time if args.cpu_time else time.perf_counter
    task = get_task(args.task)
    config = default_model_config(args.task, args.model)
    members = []
    for seed in range(args.members):
        torch.manual_seed(seed)
        members.append(build_model(config).eval())
    ens = Ensemble(members)
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(11, task.obs_dim, generator=g)
    act = torch.rand(10, task.act_dim, generator=g) * 2 - 1
    seqs = torch.rand(args.population, task.horizon, task.act_dim, generator=g) * 2 - 1
    single_state, ens_state = members[0].observe(obs, act), ens.observe(obs, act)
    o_t = obs[-1]
    wide = seqs.repeat(args.members, 1, 1)
    paths = {"fused": ens.rollout_fused, "loop": ens.rollout_loop, "vmap": ens.rollout_vmap}

    def mpc_step(model, rollout=None, fixed=False):
        opt = make_optimizer("icem", horizon=task.horizon, action_low=-torch.ones(task.act_dim),
                             action_high=torch.ones(task.act_dim), num_samples=args.population,
                             generator=torch.Generator().manual_seed(0))
        rollout = rollout or model.rollout

        def step():
            with torch.no_grad():
                state = model.observe(obs, act)
                if fixed:  # one member per candidate (Ensemble.rollout_assigned)
                    opt.plan(lambda s: task.cost(model.rollout_assigned(
                        o_t, s, state, torch.arange(s.shape[0]) % model.size).obs))
                else:
                    opt.plan(lambda s: member_cost(task.cost, rollout(o_t, s, state)))
        return step

    calls = {
        "rollout single": lambda: members[0].rollout(o_t, seqs, single_state),
        **{f"rollout {name}": (lambda f=f: f(o_t, seqs, ens_state)) for name, f in paths.items()},
        "rollout single K*N": lambda: members[0].rollout(o_t, wide, single_state),
        "MPC step single": mpc_step(members[0]),
        **{f"MPC step {name}": mpc_step(ens, f) for name, f in paths.items()},
        "MPC step fixed": mpc_step(ens, fixed=True),
    }
    if args.fast_tanh:  # copies with fast_tanh on: the same weights
        fast_members = [copy.deepcopy(m) for m in members]
        fast_ens = Ensemble(fast_members)
        fast_ens.fast_tanh = True
        calls.update({
            "rollout single fast": lambda: fast_members[0].rollout(o_t, seqs, single_state),
            "rollout fused fast": lambda: fast_ens.rollout_fused(o_t, seqs, ens_state),
            "MPC step single fast": mpc_step(fast_members[0]),
            "MPC step fused fast": mpc_step(fast_ens, fast_ens.rollout_fused),
        })  # fmt: skip
    timers = {name: _timer(fn, clock) for name, fn in calls.items()}
    for t in timers.values():  # warm-up
        t()
    times = {name: [] for name in timers}
    for _ in range(args.rounds):
        for name, t in timers.items():
            times[name].append(t())
    med = {name: statistics.median(v) for name, v in times.items()}
    print(f"{args.model} {args.task}: K={args.members} members, N={args.population}, "
          f"H={task.horizon}, 1 thread, median of {args.rounds} rounds "
          f"({'CPU' if args.cpu_time else 'wall'} time)")
    for kind in ("rollout", "MPC step"):
        base = med[f"{kind} single"]
        for variant in ("single", "fused", "loop", "vmap", "single K*N", "fixed"):
            if f"{kind} {variant}" not in med:
                continue
            ms = med[f"{kind} {variant}"]
            print(f"  {kind + ' ' + variant:18s} {ms:8.2f} ms   x{ms / base:5.2f} of single")
        print(f"  {kind}: fused / loop = {med[f'{kind} fused'] / med[f'{kind} loop']:.2f}, "
              f"fused / vmap = {med[f'{kind} fused'] / med[f'{kind} vmap']:.2f}")
        if args.fast_tanh:
            single, fused = med[f"{kind} single fast"], med[f"{kind} fused fast"]
            print(f"  {kind + ' single fast':18s} {single:8.2f} ms   exact/fast "
                  f"{base / single:5.2f}")
            print(f"  {kind + ' fused fast':18s} {fused:8.2f} ms   x{fused / single:5.2f} of "
                  f"single fast, exact/fast {med[f'{kind} fused'] / fused:5.2f}")

if __name__ == "__main__":
    main()
