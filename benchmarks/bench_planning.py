"""Planning speed: ms per MPC step (iCEM, N = 256, 3 iterations) per model type, 1 thread.

RRC uses H = 50, Shepherd H = 100. Learned models are untrained (speed does not depend on the
weights) with the task's default sizes; each is timed with its fast rollout (impl "fused") and,
for the ratio, with the plain per-step Python rollout of the same model (impl "reference"; the
Clockwork RNN has only that one). ``--rounds`` alternates the paths that many times (each
round replans ``--steps`` MPC steps after a warm-up step), and the median over all rounds is
printed; ``--cpu-time`` times process CPU time instead of wall time (a busy neighbour on the
shared cores then does not count).

``--breakdown`` adds where the fast path's step goes (mean ms per step): ``observe`` (filtering
the history), ``noise`` (iCEM's colored-noise sampler), ``rollout`` (the model's predictions of
all candidates), ``cost`` (the task cost) and ``rest`` (the optimizer's own work: sampling
arithmetic, clipping, elites, copies). ``--against DIR`` also times the fast path of the tree in
DIR (an older commit: ``git archive COMMIT | tar -x -C DIR``), imported next to this one in the
same process and alternated with it in the same rounds, with the same weights; the ratio is then
the speed-up between the two trees under the same load. ``--noise-backend torch`` plans with
the torch sampler (other numbers, the same spectrum). ``--fast-tanh`` also times the fast path
with ``fast_tanh`` on (the same weights; the rollouts' tanh a rational approximation, other
numbers), alternated with the others in the same rounds, and prints exact / fast.

Usage: python benchmarks/bench_planning.py [--steps 10] [--rounds 1] [--cpu-time]
    [--tasks rrc shepherd] [--models oracle gatelord ...] [--breakdown] [--against DIR]
    [--noise-backend colorednoise] [--fast-tanh]
"""

import argparse
import collections
import contextlib
import dataclasses
import importlib
import sys
import time
import types

import torch

import core.noise
import planner
import planner.icem
import tasks
import world_models.config
import world_models.model
from environments.oracle import OracleModel
from world_models.model import MODEL_TYPES

_PACKAGES = ("core", "environments", "world_models", "planner", "tasks", "jobs")
_MODULES = ("planner", "planner.icem", "tasks", "world_models.config", "world_models.model")


def ms_per_step(
    task,
    model,
    env,
    steps: int,
    seed: int = 0,
    clock=time.perf_counter,
    noise_backend: str = "colorednoise",
    parts: collections.Counter | None = None,
    tree: types.SimpleNamespace | None = None,
) -> list:
    """ms per MPC step (observe + plan) over ``steps`` steps after a warm-up step.

    With ``parts``, adds the seconds of each part of the timed steps (see the module doc);
    ``tree`` holds the planner modules to use (default: this tree's, :func:`_this_tree`).
    """
    tree = tree or _this_tree()
    low = torch.as_tensor(env.action_space.low)
    high = torch.as_tensor(env.action_space.high)
    opt = tree.planner.make_optimizer(
        "icem",
        horizon=task.horizon,
        action_low=low,
        action_high=high,
        generator=torch.Generator().manual_seed(seed),
        noise_backend=noise_backend,
    )
    step_parts = collections.Counter()

    def timed(name, fn, *args):
        start = clock()
        out = fn(*args)
        step_parts[name] += clock() - start
        return out

    predict_obs = getattr(model, "predict_obs", None)  # as planner.run_episode

    def cost_fn(seqs, o_t, state):
        if predict_obs is not None:
            return timed("cost", task.cost, timed("rollout", predict_obs, o_t, seqs, state))
        pred = timed("rollout", model.rollout, o_t, seqs, state)
        return timed("cost", task.cost, pred.obs)

    obs, _ = env.reset(seed=seed)
    obs_hist, act_hist = [torch.as_tensor(obs)], []
    times = []
    with _timed_noise(tree.icem, timed if parts is not None else None):
        for t in range(steps + 1):
            step_parts.clear()
            start = clock()
            with torch.no_grad():
                state = timed(
                    "observe",
                    model.observe,
                    torch.stack(obs_hist),
                    torch.stack(act_hist) if act_hist else torch.zeros(0, task.act_dim),
                )
                o_t = obs_hist[-1]
                result = opt.plan(lambda seqs, o_t=o_t, state=state: cost_fn(seqs, o_t, state))
            elapsed = clock() - start
            if t > 0:  # the first step includes one-off warm-up
                times.append(elapsed)
                if parts is not None:
                    parts.update(step_parts)
                    parts["rest"] += elapsed - sum(step_parts.values())
                    parts["steps"] += 1
            obs, *_ = env.step(result.action.numpy())
            obs_hist.append(torch.as_tensor(obs))
            act_hist.append(result.action)
    return [1e3 * t for t in times]


@contextlib.contextmanager
def _timed_noise(icem: types.ModuleType, timed):
    """Times ``icem``'s noise sampler with ``timed`` (None: leaves it alone)."""
    sampler = icem.colored_noise
    if timed is not None:
        icem.colored_noise = lambda *args, **kwargs: timed(
            "noise", lambda: sampler(*args, **kwargs)
        )
    try:
        yield
    finally:
        icem.colored_noise = sampler


def _this_tree() -> types.SimpleNamespace:
    return types.SimpleNamespace(
        planner=planner, icem=planner.icem, tasks=tasks, config=world_models.config,
        model=world_models.model,
    )  # fmt: skip


def _import_tree(root: str) -> types.SimpleNamespace:
    """The planner modules of the tree at ``root``, imported beside this tree's.

    This tree's modules are set aside in ``sys.modules`` while the other tree's are imported
    from ``root``; then the other tree's are set aside (they keep their own globals) and this
    tree's come back. Envs are made by this tree (gymnasium's registry is global).
    """

    def ours(name: str) -> bool:
        return name.split(".")[0] in _PACKAGES

    mine = {name: sys.modules.pop(name) for name in list(sys.modules) if ours(name)}
    sys.path.insert(0, root)
    try:
        loaded = [importlib.import_module(name) for name in _MODULES]
    finally:
        sys.path.remove(root)
        for name in [name for name in sys.modules if ours(name)]:
            sys.modules[f"_against_{name}"] = sys.modules.pop(name)
        sys.modules.update(mine)
    return types.SimpleNamespace(**dict(zip(("planner", "icem", "tasks", "config", "model"),
                                            loaded, strict=True)))


def _median(times: list) -> float:
    return sorted(times)[len(times) // 2]


def _breakdown(parts: collections.Counter) -> str:
    steps = parts["steps"]
    names = ("observe", "noise", "rollout", "cost", "rest")
    return ", ".join(f"{name} {1e3 * parts[name] / steps:.1f}" for name in names)


def _build(tree: types.SimpleNamespace, task: str, model_type: str, impl: str,
           fast_tanh: bool = False):
    config = tree.config.default_model_config(task, model_type)
    torch.manual_seed(0)
    model = tree.model.build_model(dataclasses.replace(config, impl=impl)).eval()
    model.fast_tanh = fast_tanh
    return model


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--cpu-time", action="store_true", help="time process CPU time")
    parser.add_argument("--tasks", nargs="+", default=["rrc", "shepherd"])
    parser.add_argument("--models", nargs="+", default=["oracle", *MODEL_TYPES])
    parser.add_argument("--breakdown", action="store_true", help="where the step's time goes")
    parser.add_argument("--against", default=None, help="also time the tree in this folder")
    parser.add_argument(
        "--noise-backend", default="colorednoise", choices=core.noise.NOISE_BACKENDS
    )
    parser.add_argument("--fast-tanh", action="store_true", help="also time fast_tanh on")
    args = parser.parse_args()
    torch.set_num_threads(1)
    clock = time.process_time if args.cpu_time else time.perf_counter
    run = dict(clock=clock, noise_backend=args.noise_backend)
    here = _this_tree()
    other = _import_tree(args.against) if args.against else None
    for name in args.tasks:
        task = tasks.get_task(name)
        env = task.make_env(planning=True)
        print(f"== {name}: H = {task.horizon}, N = 256, 3 iterations (median ms per MPC step)")
        if "oracle" in args.models:
            oracle = ms_per_step(task, OracleModel(env), env, args.steps, **run)
            print(f"oracle: {_median(oracle):.1f} ms")
        for model_type in (m for m in MODEL_TYPES if m in args.models):
            paths = {"fused": (here, task, _build(here, name, model_type, "fused"))}
            if args.fast_tanh and paths["fused"][2].has_fast_tanh:
                paths["fast tanh"] = (here, task, _build(here, name, model_type, "fused", True))
            if other is not None:  # path: (tree, task, model)
                paths["against"] = (
                    other, other.tasks.get_task(name), _build(other, name, model_type, "fused")
                )
            paths["reference"] = (here, task, _build(here, name, model_type, "reference"))
            times = {path: [] for path in paths}
            parts = {path: collections.Counter() for path in paths}
            for _ in range(args.rounds):
                for path, (tree, path_task, model) in paths.items():
                    times[path] += ms_per_step(
                        path_task, model, env, args.steps, **run, tree=tree,
                        parts=parts[path] if args.breakdown else None,
                    )  # fmt: skip
            fused, reference = _median(times["fused"]), _median(times["reference"])
            print(
                f"{model_type}: {fused:.1f} ms (reference per-step rollout "
                f"{reference:.1f} ms, ratio {reference / fused:.2f}x)"
            )
            if "fast tanh" in times:
                fast = _median(times["fast tanh"])
                print(f"  fast tanh: {fast:.1f} ms (exact/fast {fused / fast:.2f}x)")
            if other is not None:
                against = _median(times["against"])
                print(f"  {args.against}: {against:.1f} ms (its/this {against / fused:.2f}x)")
            if args.breakdown:
                for path in paths:
                    print(f"  {path} ms per step: {_breakdown(parts[path])}")


if __name__ == "__main__":
    main()
