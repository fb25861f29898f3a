"""Checkpoints: round trip, atomic write, and every refusal with a one-line message."""

from __future__ import annotations

import pathlib

import pytest
import torch

from world_models import build_model, default_model_config
from world_models.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)

SUMMARY = {"epochs": 2, "seed": 0, "val_mse": 0.0012, "test_mse": None, "lr": [0.005]}


def _model(model_type="gatelord", task="rrc", **overrides):
    torch.manual_seed(0)
    return build_model(default_model_config(task, model_type, **overrides))


@pytest.fixture
def saved(tmp_path):
    model = _model()
    path = save_checkpoint(tmp_path / "model.pt", model, task="rrc", summary=SUMMARY,
                           extra={"dataset": "rrc-time"})
    return path, model


def _refused(path, **kwargs) -> str:
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, **kwargs)
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    return message


@pytest.mark.parametrize("model_type,overrides", [
    ("gatelord", {}), ("gatelord", {"num_layers": 2, "gate": "sigmoid"}), ("lstm", {}),
    ("gru", {"num_layers": 2}), ("elman", {}), ("crnn", {}),
])
def test_round_trip_rebuilds_the_same_model(tmp_path, model_type, overrides):
    model = _model(model_type, task="shepherd", **overrides).eval()
    path = save_checkpoint(tmp_path / "m.pt", model, task="shepherd", summary=SUMMARY)
    loaded, info = load_checkpoint(path, task="shepherd", obs_dim=7, act_dim=3)
    assert loaded.config == model.config and not loaded.training
    assert info["summary"] == SUMMARY and info["extra"] == {} and "state_dict" not in info
    assert info["format_version"] == FORMAT_VERSION and info["model_type"] == model_type
    obs, act = torch.rand(1, 6, 7), torch.rand(2, 5, 3)
    torch.testing.assert_close(loaded.rollout(obs[0, 0], act).obs,
                               model.rollout(obs[0, 0], act).obs, rtol=0, atol=0)


def test_file_is_a_plain_dict_and_the_write_is_atomic(saved):
    path, model = saved
    data = torch.load(path, weights_only=True)
    assert set(data) == {"format_version", "model_type", "config", "task", "obs_dim",
                         "act_dim", "state_dict", "summary", "extra"}
    assert data["config"]["pre_layers"] == [32, 16, 8] and data["task"] == "rrc"
    assert [p.name for p in path.parent.iterdir()] == ["model.pt"]  # no temp file left
    save_checkpoint(path, model, task="rrc", summary={"epochs": 3})  # replace in place
    assert load_checkpoint(path)[1]["summary"] == {"epochs": 3}
    assert [p.name for p in path.parent.iterdir()] == ["model.pt"]


def _write_marker(path: str) -> None:
    pathlib.Path(path).write_text("code ran")


class _Payload:
    def __init__(self, marker: pathlib.Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (_write_marker, (self.marker,))


def test_pickled_code_is_refused_and_never_runs(tmp_path, saved):
    path, _ = saved
    marker = tmp_path / "marker.txt"
    data = torch.load(path, weights_only=True)
    data["extra"] = {"payload": _Payload(marker)}
    evil = tmp_path / "evil.pt"
    torch.save(data, evil)
    torch.load(evil, weights_only=False)  # the payload is live: an unsafe load runs it
    assert marker.read_text() == "code ran"
    marker.unlink()
    message = _refused(evil)
    assert "refused: it contains pickled code" in message
    assert not marker.exists()


def test_wrong_task_names_both(saved):
    path, _ = saved
    message = _refused(path, task="shepherd")
    assert f"checkpoint {path} was trained for task 'rrc', but task 'shepherd' was requested" \
        == message


@pytest.mark.parametrize("kwargs,expected", [
    ({"obs_dim": 7}, "has obs_dim=4, but obs_dim=7 was requested"),
    ({"act_dim": 3}, "has act_dim=2, but act_dim=3 was requested"),
])
def test_wrong_dims_name_both(saved, kwargs, expected):
    assert expected in _refused(saved[0], **kwargs)


def test_truncated_file(saved, tmp_path):
    path, _ = saved
    cut = tmp_path / "cut.pt"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert "is not a readable checkpoint" in _refused(cut)


@pytest.mark.parametrize("content", [b"", b"hello, this is not a checkpoint\n"])
def test_not_a_torch_file(tmp_path, content):
    path = tmp_path / "junk.pt"
    path.write_bytes(content)
    assert "is not a readable checkpoint" in _refused(path)


def test_not_a_checkpoint_dict(tmp_path, saved):
    tensor_file = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), tensor_file)
    assert "holds a Tensor, expected a dict" in _refused(tensor_file)
    data = torch.load(saved[0], weights_only=True)
    del data["state_dict"], data["summary"]
    partial = tmp_path / "partial.pt"
    torch.save(data, partial)
    assert "missing keys ['state_dict', 'summary']" in _refused(partial)


def test_bad_format_version(tmp_path, saved):
    data = torch.load(saved[0], weights_only=True)
    data["format_version"] = 99
    path = tmp_path / "future.pt"
    torch.save(data, path)
    assert "format version 99" in _refused(path)


def test_state_dict_or_config_that_do_not_fit(tmp_path, saved):
    data = torch.load(saved[0], weights_only=True)
    data["state_dict"].pop("f_post.bias")
    path = tmp_path / "bad_state.pt"
    torch.save(data, path)
    assert "state_dict does not fit its config" in _refused(path)
    data = torch.load(saved[0], weights_only=True)
    data["config"]["gate"] = "relu"
    torch.save(data, path)
    assert "invalid config" in _refused(path)


def test_missing_file(tmp_path):
    assert "does not exist" in _refused(tmp_path / "nothing.pt")


def test_summary_must_be_json_able(tmp_path):
    with pytest.raises(CheckpointError, match="summary must hold only JSON-able values"):
        save_checkpoint(tmp_path / "m.pt", _model(), task="rrc", summary={"t": torch.zeros(1)})
    assert list(tmp_path.iterdir()) == []


def test_saved_bytes_do_not_depend_on_the_temporary_name(tmp_path, saved):
    """Written through a handle: the zip's record prefix is torch's "archive", not a file name."""
    import zipfile

    path, model = saved
    assert all(name.startswith("archive/") for name in zipfile.ZipFile(path).namelist())
    again = save_checkpoint(tmp_path / "other.pt", model, task="rrc", summary=SUMMARY,
                            extra={"dataset": "rrc-time"})  # fmt: skip
    assert again.read_bytes() == path.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt", "other.pt"]
