"""docs/python-api.md: its example runs as it stands, and the jobs equal the command line's."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from cli import main

DOC = Path(__file__).resolve().parents[2] / "docs" / "python-api.md"


def _example() -> str:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) == 1, "docs/python-api.md: expected one python example"
    return blocks[0]


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    """The namespace of the doc's example, run in a fresh folder."""
    folder = tmp_path_factory.mktemp("api")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(folder)
        namespace: dict = {}
        exec(compile(_example(), str(DOC), "exec"), namespace)  # noqa: S102 - the doc's code
    namespace["folder"] = folder
    return namespace


def test_the_example_writes_what_the_cli_writes(example):
    rel = Path("runs/python-api")  # the example's paths, relative to the folder it ran in
    root = example["folder"] / rel
    data, trained = example["data"], example["trained"]
    scores, results = example["scores"], example["results"]
    assert data["path"] == rel / "rrc-time" and data["sizes"] == (256, 64, 64)
    assert data["label"] == "rrc/time" and data["dataset"] == "time"
    meta = json.loads((root / "rrc-time" / "meta.json").read_text())
    assert meta["policy"] == "time" and meta["seed"] == 0
    assert meta["statistics"] == data["statistics"]
    gen_meta = json.loads((root / "rrc-random" / "meta.json").read_text())
    assert gen_meta["policy"] == "random" and gen_meta["seed"] == 1
    assert trained["checkpoint"] == rel / "model.pt" and trained["epochs"] == 2
    assert trained["metrics"] == rel / "metrics.jsonl" and trained["resumed"] is False
    assert (root / "metrics.jsonl").is_file()
    assert trained["model"] == "gatelord" and trained["train_config"]["epochs"] == 2
    assert json.loads((root / "eval.json").read_text()) == scores
    assert set(scores["splits"]) == {"test", "generalization"}
    assert 0 < scores["splits"]["test"]["mse"] < 1
    assert scores["event"] == "controlled"
    assert scores["checkpoint"]["path"] == str(rel / "model.pt")
    assert (root / "plots" / "latents.png").stat().st_size > 1000
    assert (root / "plots" / "training.png").stat().st_size > 1000
    assert json.loads((root / "plan.json").read_text()) == results
    assert results["model"] == "gatelord" and len(results["episodes"]) == 2
    assert results["planner_config"] == {"horizon": 10, "num_samples": 32, "num_iterations": 1,
                                         "num_elites": 4}  # fmt: skip


def test_the_cli_runs_the_same_jobs(example, tmp_path):
    """The same settings through ``main``: identical data arrays, weights and scores."""
    root = example["folder"] / "runs" / "python-api"
    argv = ["-q", "generate", "--task", "rrc", "--dataset", "time", "--out",
            str(tmp_path / "time"), "--sizes", "256,64,64"]  # fmt: skip
    assert main(argv) == 0
    for split in ("train", "val", "test"):
        ours, theirs = np.load(root / "rrc-time" / f"{split}.npz"), np.load(
            tmp_path / "time" / f"{split}.npz"
        )
        assert sorted(ours) == sorted(theirs)
        assert all(np.array_equal(ours[k], theirs[k]) for k in ours)
    ckpt = tmp_path / "run" / "model.pt"
    argv = ["-q", "train", "--task", "rrc", "--model", "gatelord", "--data",
            str(tmp_path / "time"), "--gen-data", str(root / "rrc-random"), "--epochs", "2",
            "--out", str(ckpt)]  # fmt: skip
    assert main(argv) == 0
    ours = torch.load(root / "model.pt", weights_only=False)
    theirs = torch.load(ckpt, weights_only=False)
    weights = [k for k, v in ours.items() if isinstance(v, dict) and v and all(
        isinstance(t, torch.Tensor) for t in v.values())]  # fmt: skip
    assert weights, "no state dict found in the checkpoint"
    for key in weights:
        assert all(torch.equal(ours[key][n], theirs[key][n]) for n in ours[key])
    out = tmp_path / "eval.json"
    argv = ["-q", "evaluate", "--model", str(ckpt), "--data", str(tmp_path / "time"),
            "--gen-data", str(root / "rrc-random"), "--json", str(out)]  # fmt: skip
    assert main(argv) == 0
    cli_scores = json.loads(out.read_text())
    for split in ("test", "generalization"):
        assert cli_scores["splits"][split] == example["scores"]["splits"][split]


def test_the_jobs_refuse_bad_input_before_any_work(example, tmp_path):
    from jobs.evaluation import EvaluateJob, evaluate
    from jobs.generation import GenerateJob, generate
    from jobs.training import TrainJob, train

    root = example["folder"] / "runs" / "python-api"
    with pytest.raises(ValueError, match="unknown dataset kind 'released'"):
        generate(GenerateJob(world="rrc", dataset="released", out=tmp_path / "x"))
    with pytest.raises(ValueError, match="unknown world 'chess'"):
        generate(GenerateJob(world="chess", out=tmp_path / "x"))
    with pytest.raises(ValueError, match="is for task 'rrc', not 'shepherd'"):
        train(TrainJob(world="shepherd", model="gru", data=root / "rrc-time",
                       out=tmp_path / "m.pt"))  # fmt: skip
    with pytest.raises(ValueError, match="2D observations"):
        evaluate(EvaluateJob(checkpoint=root / "model.pt", data=root / "rrc-time",
                             rerun=tmp_path / "x.rrd"))  # fmt: skip
    assert not any(tmp_path.iterdir())
