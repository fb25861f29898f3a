"""gatelord evaluate with an ensemble checkpoint: the members' mean prediction and each member."""

from __future__ import annotations

import json

import pytest
import torch

from cli import main
from jobs.ensemble import EnsembleJob, build_ensemble
from jobs.evaluation import EvaluateJob, evaluate
from world_models.checkpoint import load_checkpoint, save_checkpoint


def _member(tmp_path, seed):
    model, info = load_checkpoint("checkpoints/rrc-gatelord.pt")
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return save_checkpoint(tmp_path / f"m{seed}.pt", model, task="rrc",
                           summary={**info["summary"], "seed": seed})  # fmt: skip


def test_the_evaluate_verb_scores_an_ensemble_and_each_member(tmp_path, rrc_data, capsys):
    files = [_member(tmp_path, s) for s in (1, 2)]
    ens = build_ensemble(EnsembleJob(out=tmp_path / "e.pt", members=tuple(files)))["out"]
    out, plots = tmp_path / "eval.json", tmp_path / "plots"
    data = ["--data", str(rrc_data["time"]), "--gen-data", str(rrc_data["random"]), "--size", "16"]
    assert main(["evaluate", "--model", str(ens), *data, "--json", str(out),
                 "--plots", str(plots)]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    res = json.loads(out.read_text())
    assert (plots / "latents.png").exists()
    singles = [evaluate(EvaluateJob(checkpoint=f, data=rrc_data["time"],
                                    gen_data=rrc_data["random"], size=16)) for f in files]
    for split in ("test", "generalization"):
        own = [s["splits"][split]["mse"] for s in singles]
        assert [m["mse"][split] for m in res["members"]] == pytest.approx(own, rel=1e-9)
        mean = res["splits"][split]["mse"]  # of the mean prediction: below the members' mean
        assert mean < sum(own) / 2 and mean not in own
        assert f"{split}: MSE {mean:.3e}" in printed
    assert [m["seed"] for m in res["members"]] == [1, 2]
    assert [m["source"] for m in res["members"]] == [str(f) for f in files]
    for seed, f, single in zip((1, 2), files, singles, strict=True):
        assert (f"member {f} (seed {seed}): test MSE {single['splits']['test']['mse']:.3e}, "
                f"generalization MSE ") in printed
    assert "gates" in res["splits"]["test"]  # gates and latents: the first member's
