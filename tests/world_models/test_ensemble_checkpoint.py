"""Ensemble files: written from member checkpoints, read back by load_checkpoint."""

from __future__ import annotations

import pytest
import torch

from core.files import file_sha256
from world_models.checkpoint import CheckpointError, load_checkpoint, save_ensemble
from world_models.ensemble import Ensemble

CELLS = [f"archive/sweeps/planning/shepherd-gatelord-plan-s{s}/model.pt" for s in range(3)]


def test_an_ensemble_file_round_trips(tmp_path):
    out = save_ensemble(tmp_path / "ens.pt", CELLS, extra={"note": "x"})
    model, info = load_checkpoint(out, task="shepherd", obs_dim=7, act_dim=3)
    assert isinstance(model, Ensemble) and model.size == 3 and not model.training
    assert info["kind"] == "ensemble" and info["task"] == "shepherd"
    assert info["summary"] == {"members": 3, "seeds": [0, 1, 2]}
    assert [m["sha256"] for m in info["members"]] == [file_sha256(p) for p in CELLS]
    assert [m["source"] for m in info["members"]] == CELLS
    assert info["members"][1]["summary"]["seed"] == 1 and info["extra"] == {"note": "x"}
    assert all("state_dict" not in m for m in info["members"])
    raw = torch.load(out, weights_only=True)  # weights only: plain tensors and values
    assert raw["format_version"] == 1 and len(raw["members"]) == 3
    seqs, o_t = torch.randn(5, 4, 3), torch.randn(7)
    pred = model.rollout(o_t, seqs)
    for i, cell in enumerate(CELLS):
        single, _ = load_checkpoint(cell)
        torch.testing.assert_close(pred.members.obs[i], single.rollout(o_t, seqs).obs,
                                   atol=1e-5, rtol=1e-5)  # fused vs reference


def test_members_of_other_types_tasks_or_ensembles_are_refused(tmp_path):
    with pytest.raises(CheckpointError, match=r"model_type.*rrc-gatelord\.pt.*rrc-gru\.pt"):
        save_ensemble(tmp_path / "e.pt", ["checkpoints/rrc-gatelord.pt", "checkpoints/rrc-gru.pt"])
    with pytest.raises(CheckpointError, match="differ in task"):
        save_ensemble(tmp_path / "e.pt", ["checkpoints/rrc-gatelord.pt",
                                          "checkpoints/shepherd-gatelord.pt"])
    ens = save_ensemble(tmp_path / "ok.pt", CELLS[:2])
    with pytest.raises(CheckpointError, match="is an ensemble"):
        save_ensemble(tmp_path / "e.pt", [ens, CELLS[2]])
    with pytest.raises(CheckpointError, match="at least one"):
        save_ensemble(tmp_path / "e.pt", [])
    with pytest.raises(CheckpointError, match="task 'shepherd'"):
        load_checkpoint(ens, task="rrc")
    assert not (tmp_path / "e.pt").exists()


def test_a_damaged_ensemble_file_is_refused(tmp_path):
    raw = torch.load(save_ensemble(tmp_path / "ok.pt", CELLS[:2]), weights_only=True)
    del raw["members"][1]["sha256"]
    torch.save(raw, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="missing keys"):
        load_checkpoint(tmp_path / "bad.pt")
    raw = torch.load(tmp_path / "ok.pt", weights_only=True)
    raw["members"][0]["state_dict"].popitem()
    torch.save(raw, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="member 0: state_dict does not fit"):
        load_checkpoint(tmp_path / "bad.pt")
