"""The world registry (core/worlds.py) and the tables that are derived from it."""

from __future__ import annotations

import dataclasses
import importlib.util
import inspect
import subprocess
import sys

import gymnasium as gym
import pytest

from core.worlds import (
    DatasetKind,
    World,
    get_world,
    planning_world_names,
    resolve,
    world_names,
)


def test_the_paper_worlds_in_order():
    assert world_names() == ("rrc", "shepherd", "fetch", "billiard")
    assert planning_world_names() == ("rrc", "shepherd", "fetch")
    with pytest.raises(ValueError, match="unknown world 'pong'; expected one of rrc, shepherd"):
        get_world("pong")


def test_importing_the_registry_imports_nothing_heavy():
    code = ("import sys, core.worlds; heavy = {'torch', 'gymnasium', 'mujoco', 'numpy'}; "
            "print(sorted(heavy & set(sys.modules)))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("name", ["rrc", "shepherd", "fetch", "billiard"])
def test_env_modules_and_gym_ids_read_the_registry(name):
    import environments

    world = get_world(name)
    module = importlib.import_module(world.entry_point.partition(":")[0])
    assert (module.OBS_DIM, module.ACT_DIM) == (world.obs_dim, world.act_dim)
    spec = gym.spec(world.env_id)
    assert (spec.entry_point, spec.max_episode_steps) == (world.entry_point,
                                                          world.max_episode_steps)  # fmt: skip
    assert environments.ENV_IDS[name] == world.env_id


@pytest.mark.parametrize("name", ["rrc", "shepherd", "fetch", "billiard"])
def test_generators_resolve_with_the_documented_signature(name):
    world = get_world(name)
    module = world.generator.partition(":")[0]
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not in this tree")
    params = inspect.signature(world.load_generator()).parameters
    kinds = {p.name: p.kind for p in params.values()}
    assert list(kinds)[0] == "out"
    if "kwargs" not in kinds:  # a thin wrapper passes everything on
        for key in ("dataset", "sizes", "seed", "progress"):
            assert kinds[key] == inspect.Parameter.KEYWORD_ONLY, key
        assert params["progress"].default is None


def test_derived_tables_hold_the_registry_values():
    from environments import billiard_data as bd
    from environments import datasets as ds
    from environments import fetch_data as fd
    from world_models import evaluate, train

    assert ds.POLICIES == {"rrc": ("time", "random"), "shepherd": ("released", "random")}
    assert ds.DEFAULT_SIZES == {"rrc": (6400,) * 3, "shepherd": (12800, 6400, 12800)}
    assert ds.DEFAULT_STEPS == {"rrc": 50, "shepherd": 100}
    assert ds.OBS_DIMS == {"rrc": (4, 2), "shepherd": (7, 3)}
    assert fd.DATASETS == ("diverse", "grasp", "grasp-later")  # fixes the episode seed ranges
    assert (fd.EPISODE_STEPS, fd.WINDOW_STEPS) == (50, 25)
    assert fd.DEFAULT_SIZES["grasp-later"] == (640, 3200, 640)
    assert (bd.DEFAULT_SIZES, bd.EVENTS) == ((12800, 3200, 3200), ("collision", "pocketed"))
    assert evaluate.DEFAULT_EVENTS == {"rrc": "controlled", "shepherd": "gate_open",
                                       "fetch": "grasped", "billiard": "collision"}
    assert evaluate.DEFAULT_WINDOWS["fetch"] == (2, 2)
    assert (train.GAP_EPOCHS, train.PLAN_EPOCHS, train.PLAN_SS_EPOCHS) == (3000, 2500, 400)


def _toy(**changes) -> World:
    fields = dict(
        name="toy", title="Toy", env_id="Toy-v0", entry_point="toy:Env", max_episode_steps=5,
        obs_dim=1, act_dim=1, generator="toy:generate", event="e",
        datasets={"a": DatasetKind(sizes=(4, 2, 2), steps=5, events=("e",))},
        model=dict(latent_dim=2), training=dict(lr=0.1, gate_lambda=0.0, p_min=0.0),
        schedules={"short": dict(epochs=1, eval_every=1)},
    )  # fmt: skip
    return World(**{**fields, **changes})


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        (dict(datasets={}), "at least one dataset kind"),
        (dict(model=dict(obs_dim=2)), "model obs_dim differs"),
        (dict(event="f"), "event 'f' is in no dataset kind"),
        (dict(training=dict(lr=0.1, balance_key="f")), "balance_key 'f' is in no dataset kind"),
        (dict(model_by_dataset={"b": {}}), r"unknown dataset kinds \['b'\]"),
        (dict(schedules_by_dataset={"short": {"b": {}}}), r"unknown dataset kinds \['b'\]"),
        (dict(schedules_by_dataset={"paper": {"a": {}}}), r"unknown schedules \['paper'\]"),
    ],
)
def test_a_world_entry_checks_itself(changes, match):
    _toy()
    with pytest.raises(ValueError, match=match):
        _toy(**changes)


def test_world_lookups():
    fetch = get_world("fetch")
    assert fetch.default_dataset == "diverse" and fetch.dataset(None) is fetch.datasets["diverse"]
    assert fetch.dataset("grasp").steps == 25
    with pytest.raises(ValueError, match="unknown dataset kind 'time'; expected one of diverse"):
        fetch.dataset("time")
    assert get_world("shepherd").events == ("gate_open", "cage_carried", "caught", "visible")
    with pytest.raises(dataclasses.FrozenInstanceError):
        fetch.obs_dim = 3


def test_resolve():
    assert resolve("core.worlds:get_world") is get_world
    with pytest.raises(ValueError, match="expected 'module:name'"):
        resolve("core.worlds.get_world")
    with pytest.raises(ValueError, match="has no 'nope'"):
        resolve("core.worlds:nope")
