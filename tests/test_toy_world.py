"""A fifth world added by the recipe of docs/adding-a-world.md, end to end.

The test registers a toy world (a registry entry, a Gymnasium env, a dataset generator), then
runs the jobs a user runs - generate (through the registry's generator), train (one epoch of
the registry's presets) and evaluate - with no other table of the toolkit edited. The toy:
a point on a line that the action moves; a hidden switch at x > 0.5 turns on and from then on
the point drifts right by itself, so the world is only partly observable from x alone.
"""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.envs.registration import registry

import environments
from core.worlds import DatasetKind, World, get_world, register_world, unregister_world
from environments.datasets import load_meta, load_split
from jobs.evaluation import EvaluateJob, evaluate
from jobs.generation import GenerateJob, generate
from jobs.training import TrainJob, train
from world_models.checkpoint import load_checkpoint
from world_models.config import default_model_config
from world_models.data import SequenceData

NAME, ENV_ID = "toy", "ToySwitch-v0"
OBS_DIM, ACT_DIM = 1, 1
SPLITS = ("train", "val", "test")


# --- 1. the env module: the world's simulator (a Gymnasium env) -----------------------------
def toy_step(x: np.ndarray, on: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One step of ``[N]`` worlds: the switch latches at x > 0.5 and then pushes x right."""
    on = on | (x > 0.5)
    x = np.clip(x + 0.2 * a + 0.1 * on, -1.0, 1.0)
    return x, on


class ToyEnv(gym.Env):
    """The toy world as a Gymnasium env (obs: x; action: a push in [-1, 1])."""

    def __init__(self):
        self.observation_space = spaces.Box(-1.0, 1.0, (OBS_DIM,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (ACT_DIM,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-0.5, 0.5, 1)
        self.on = np.zeros(1, dtype=bool)
        return self.x.astype(np.float32), {"switch": False}

    def step(self, action):
        self.x, self.on = toy_step(self.x, self.on, np.asarray(action, dtype=float))
        return self.x.astype(np.float32), 0.0, False, False, {"switch": bool(self.on[0])}


# --- 2. the generator: writes a dataset folder that environments.datasets loads -------------
def generate_toy(out, *, dataset, sizes, seed, progress=None, **options) -> Path:
    """The toy world's generator: ``obs [S, T+1, 1]``, ``actions [S, T, 1]``, ``switch``."""
    world = get_world(NAME)
    kind = world.dataset(dataset)
    sizes = kind.sizes if sizes is None else tuple(sizes)
    steps = options.pop("steps", kind.steps)
    if options:
        raise ValueError(f"generate toy: unknown options {sorted(options)}")
    out = Path(out)
    out.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for split, size in zip(SPLITS, sizes, strict=True):
        x, on = rng.uniform(-0.5, 0.5, size), np.zeros(size, dtype=bool)
        actions = rng.uniform(-1.0, 1.0, (size, steps, ACT_DIM))
        obs, flags = [x], [on]
        for t in range(steps):
            x, on = toy_step(x, on, actions[:, t, 0])
            obs.append(x)
            flags.append(on)
        np.savez(
            out / f"{split}.npz",
            obs=np.stack(obs, 1)[..., None].astype(np.float32),
            actions=actions.astype(np.float32),
            switch=np.stack(flags, 1),
        )
        if progress is not None:
            progress(size, sum(sizes))
    meta = {  # the fields environments.datasets.load_meta requires, and what made the data
        "task": NAME, "dataset": dataset or world.default_dataset, "obs_dim": world.obs_dim,
        "act_dim": world.act_dim, "events": list(kind.events), "steps": steps,
        "sizes": dict(zip(SPLITS, sizes, strict=True)), "seed": seed,
    }  # fmt: skip
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    return out


# --- 3. the registry entry --------------------------------------------------------------------
TOY = World(
    name=NAME,
    title="Toy Switch",
    env_id=ENV_ID,
    entry_point=f"{__name__}:ToyEnv",
    max_episode_steps=20,
    obs_dim=OBS_DIM,
    act_dim=ACT_DIM,
    datasets={"random": DatasetKind(sizes=(64, 32, 32), steps=20, events=("switch",),
                                    description="i.i.d. uniform pushes")},
    generator=f"{__name__}:generate_toy",
    event="switch",
    event_window=(0, 1),
    model=dict(latent_dim=4, init_layers=(8,), init_steps=1, pre_layers=(8,)),
    training=dict(lr=0.005, gate_lambda=1e-3, p_min=0.05, balance_key="switch"),
    schedules={"short": dict(epochs=1, eval_every=1), "paper": dict(epochs=100, eval_every=10)},
)


@pytest.fixture
def toy_world():
    """The toy world in the registry and its Gymnasium id, removed again afterwards."""
    register_world(TOY)
    try:
        environments.register_envs()  # what importing environments does for the built-in worlds
        yield get_world(NAME)
    finally:
        unregister_world(NAME)
        registry.pop(ENV_ID, None)


def test_toy_world_generate_train_evaluate(toy_world, tmp_path):
    # the toolkit's modules were imported (above) before the toy world was registered: they
    # read the registry when called, not tables made at import
    env = gym.make(toy_world.env_id)  # the env the registry names, with its time limit
    obs, _ = env.reset(seed=0)
    assert obs.shape == (toy_world.obs_dim,) and env.spec.max_episode_steps == 20
    env.close()

    # generate, through the registry's generator
    made = generate(GenerateJob(world=NAME, out=tmp_path / "data", seed=3))
    folder = Path(made["path"])
    assert made["world"] == NAME and tuple(made["sizes"]) == (64, 32, 32)
    meta = load_meta(folder)
    train_split = SequenceData.from_arrays(load_split(folder, "train", meta))
    assert len(train_split) == 64 and train_split.horizon == 20
    assert train_split.event("switch").any() and not train_split.event("switch").all()

    # train one epoch with the registry's presets
    trained = train(TrainJob(world=NAME, model="gatelord", data=folder,
                             out=tmp_path / "run" / "model.pt"))  # fmt: skip
    assert trained["epochs"] == 1 and np.isfinite(trained["val_mse"])
    assert trained["train_config"]["balance_key"] == "switch"
    model, checkpoint = load_checkpoint(trained["checkpoint"], task=NAME)
    assert (model.config.obs_dim, model.config.act_dim, model.config.latent_dim) == (1, 1, 4)

    # evaluate against the registry's event
    scores = evaluate(EvaluateJob(checkpoint=trained["checkpoint"], data=folder,
                                  json=tmp_path / "eval.json"))  # fmt: skip
    test = scores["splits"]["test"]
    assert scores["event"] == "switch" and (scores["lead"], scores["window"]) == (0, 1)
    assert np.isfinite(test["mse"]) and test["gates"]["table"] is not None
    assert json.loads((tmp_path / "eval.json").read_text())["event"] == "switch"


def test_the_toy_world_is_gone_afterwards():
    assert ENV_ID not in registry
    with pytest.raises(ValueError, match="unknown world 'toy'"):
        get_world(NAME)
    with pytest.raises(ValueError, match="task must be one of"):
        default_model_config(NAME, "gatelord")
