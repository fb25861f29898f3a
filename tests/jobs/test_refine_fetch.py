"""gatelord refine on Fetch: the planner's intentions replayed on MuJoCo, in the data's format."""

import numpy as np
import pytest
import torch

from cli import main
from environments import fetch_data as fd
from environments.datasets import load_dataset
from environments.fetch import FetchPickAndPlacePOEnv
from jobs.refine import RefineConfig, _fit, refine
from tests.environments.test_fetch_data import config as fetch_data_config
from world_models.checkpoint import load_checkpoint, save_checkpoint
from world_models.config import default_model_config
from world_models.model import build_model

BUDGET = {"population": 12, "iterations": 1}


@pytest.fixture(scope="module")
def fetch_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("fetch-refine")
    for name in ("diverse", "grasp"):
        fd.generate_fetch_dataset(fetch_data_config(name, sizes=(4, 2, 2)), root / name)
    return root


@pytest.fixture
def checkpoint(tmp_path):
    torch.manual_seed(0)
    config = default_model_config("fetch", "gatelord", latent_dim=4, init_layers=(8,),
                                  pre_layers=(8,))  # fmt: skip
    path = tmp_path / "start.pt"
    save_checkpoint(path, build_model(config), task="fetch", summary={})
    return path


def test_padding_holds_the_gripper_command_and_nothing_else():
    plan = torch.tensor([[0.5, -0.5, 0.2, -1.0], [0.1, 0.2, 0.3, 0.7]])
    padded = _fit(plan, 4, held=(3,))
    assert torch.equal(padded[:2], plan)
    assert torch.equal(padded[2:], torch.tensor([[0.0, 0.0, 0.0, 0.7]] * 2))
    assert torch.equal(_fit(plan, 4)[2:], torch.zeros(2, 4))  # RRC, Shepherd: zero actions
    assert torch.equal(_fit(plan, 1, held=(3,)), plan[:1])


def test_refine_fetch_trains_on_mujoco_replays_of_its_plans(tmp_path, checkpoint, fetch_sets):
    out, work = tmp_path / "refined.pt", tmp_path / "work"
    config = RefineConfig(rounds=1, episodes=2, epochs=1, elites=1, base_val=2)
    summary = refine("fetch", checkpoint, fetch_sets / "diverse", out, config, work=work, **BUDGET)
    (r,) = summary["rounds"]
    with np.load(work / "round1" / "planner.npz") as f:
        arrays = {k: f[k] for k in f.files}
    _, splits = load_dataset(fetch_sets / "diverse", ("train",))
    base = splits["train"]
    assert set(base) <= set(arrays)  # the split format, so they train beside the dataset
    assert arrays["obs"].shape[1:] == (51, 11) and arrays["actions"].shape[1:] == (50, 4)
    # 50 MPC steps x (best + 1 elite) per episode, 2 episodes, episode 1 held out
    assert r["sequences"] == len(arrays["obs"]) == 200
    assert r["train_sequences"] == len(base["obs"]) + 100 and r["val_sequences"] == 2 + 100
    assert (arrays["source"] == fd.PLANNER_SOURCE).all()
    env = FetchPickAndPlacePOEnv()
    try:
        for i, k in ((0, 0), (1, 37)):  # one per episode (37: step 18, padded), on the env
            seq = np.flatnonzero(arrays["episode"] == i)[k]
            obs, _ = env.reset(seed=int(arrays["seed"][seq]))
            got = [obs]
            for action in arrays["actions"][seq]:
                got.append(env.step(action)[0])
            np.testing.assert_array_equal(np.stack(got).astype(np.float32), arrays["obs"][seq])
    finally:
        env.close()
    assert load_checkpoint(out, task="fetch")[1]["summary"]["complete"]


def test_refine_fetch_refuses_windows_naming_the_dataset(tmp_path, checkpoint, fetch_sets):
    with pytest.raises(ValueError, match="25-step windows.*'grasp'.*whole episodes"):
        refine("fetch", checkpoint, fetch_sets / "grasp", tmp_path / "o.pt")


def test_cli_refine_fetch_on_two_ray_workers_collects_what_one_process_does(
    tmp_path, checkpoint, fetch_sets, capsys
):
    out = tmp_path / "r.pt"
    argv = ["-q", "refine", "--task", "fetch", "--model", str(checkpoint), "--data",
            str(fetch_sets / "diverse"), "--out", str(out), "--rounds", "1", "--episodes", "2",
            "--epochs", "1", "--elites", "0", "--population", "12",
            "--iterations", "1", "--workers", "2"]  # fmt: skip
    assert main(argv) == 0
    assert "round 1: collection " in capsys.readouterr().out and out.exists()
    config = RefineConfig(rounds=1, episodes=2, epochs=1, elites=0)
    serial = tmp_path / "serial"
    refine("fetch", checkpoint, fetch_sets / "diverse", tmp_path / "s.pt", config, work=serial,
           **BUDGET)  # fmt: skip
    with np.load(tmp_path / "r-refine" / "round1" / "planner.npz") as a:
        with np.load(serial / "round1" / "planner.npz") as b:
            assert a.files == b.files
            for key in a.files:
                np.testing.assert_array_equal(a[key], b[key], err_msg=key)
