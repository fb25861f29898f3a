"""Checkpoint selection by a score (world_models.train.Selector) on tiny toy runs."""

import json

import pytest
import torch

from tests.world_models.test_data import switch_data
from tests.world_models.test_train import _assert_same_weights, tiny_config, tiny_model
from world_models.checkpoint import load_checkpoint
from world_models.train import Selector, resume_path, train


@pytest.fixture(scope="module")
def splits():
    return switch_data(64, 10, seed=0), switch_data(64, 10, seed=1), switch_data(32, 10, seed=2)


class Recorder:
    """A selector's score function that keeps a copy of the weights it scores.

    ``scores`` maps epochs to the score returned there (epochs not in it are no candidates);
    ``draw`` makes it consume the global torch RNG (as a planner could).
    """

    def __init__(self, scores, draw=False):
        self.scores, self.draw, self.weights, self.modes = scores, draw, {}, []

    def __call__(self, model, epoch):
        self.modes.append(model.training)
        if self.draw:
            torch.rand(100)
        if epoch not in self.scores:
            return None
        self.weights[epoch] = {k: v.clone() for k, v in model.state_dict().items()}
        return {"score": self.scores[epoch], "successes": self.scores[epoch], "episodes": 9}


def _fit(tmp_path, splits, name, recorder=None, settings=None, stop_at=None, resume=False, **cfg):
    model = tiny_model()

    def progress(info):
        if info["epoch"] == stop_at:
            raise KeyboardInterrupt

    selector = None if recorder is None else Selector(recorder, settings or {"every": 2})
    result = train(
        model, splits[0], splits[1], tiny_config(**cfg), out=tmp_path / name / "model.pt",
        task="toy", resume=resume, progress=progress, gen_data=splits[2], selector=selector,
    )  # fmt: skip
    return result, model


def _same(a: dict, b: dict) -> bool:
    return all(torch.equal(a[k], b[k]) for k in a)


def test_the_kept_checkpoint_is_the_highest_score_and_training_is_unchanged(tmp_path, splits):
    plain, plain_model = _fit(tmp_path, splits, "plain", epochs=8)
    plain_rng = torch.get_rng_state()
    recorder = Recorder({4: 3, 6: 5, 8: 2}, draw=True)  # epoch 2: evaluated, no candidate
    result, model = _fit(tmp_path, splits, "select", recorder, epochs=8)
    assert torch.equal(torch.get_rng_state(), plain_rng)  # the draws were undone
    assert recorder.modes == [False] * 4  # scored in eval mode, at every evaluation
    _assert_same_weights(plain_model, model)  # the RNG draws did not change the training
    assert [h["val_mse"] for h in result.history] == [h["val_mse"] for h in plain.history]
    assert result.best_epoch == 6
    best, meta = load_checkpoint(result.checkpoint, task="toy")
    assert _same(best.state_dict(), recorder.weights[6])
    summary = meta["summary"]
    assert summary["best_epoch"] == 6 and summary["complete"]
    assert summary["val_mse"] == result.history[2]["val_mse"] == result.best_val_mse
    sel = summary["selection"]
    assert (sel["epoch"], sel["score"], sel["successes"], sel["rounds"]) == (6, 5, 5, 3)
    assert sel["settings"] == {"every": 2} and result.selection == sel
    assert 0 < sel["select_s"] and sel["select_fraction"] == sel["select_s"] / sel["train_s"]
    records = [json.loads(line) for line in result.metrics_path.read_text().splitlines()]
    assert ["selection" in r for r in records] == [False, True, True, True]
    assert records[2]["selection"]["score"] == 5 and records[2]["selection"]["seconds"] >= 0
    assert "selection" not in load_checkpoint(plain.checkpoint)[1]["summary"]
    assert all("selection" not in h for h in plain.history)


def test_a_tie_goes_to_the_lower_validation_mse(tmp_path, splits):
    recorder = Recorder({2: 1, 4: 1, 6: 1, 8: 0})
    result, _ = _fit(tmp_path, splits, "tie", recorder, epochs=8)
    tied = [h for h in result.history if h["epoch"] in (2, 4, 6)]
    lowest = min(tied, key=lambda h: h["val_mse"])
    assert result.best_epoch == lowest["epoch"]
    best, _ = load_checkpoint(result.checkpoint, task="toy")
    assert _same(best.state_dict(), recorder.weights[lowest["epoch"]])
    # the lowest val MSE of all (maybe epoch 8's) does not win against a higher score
    assert result.best_epoch != 8


def test_before_the_first_candidate_the_first_evaluation_is_kept(tmp_path, splits):
    recorder = Recorder({})
    result, _ = _fit(tmp_path, splits, "none", recorder, epochs=4)
    assert result.best_epoch == 2 and result.selection["epoch"] is None
    assert result.selection["rounds"] == 0


def test_resume_with_a_selector_matches_the_uninterrupted_run(tmp_path, splits):
    scores = {2: 1, 4: 4, 6: 2, 8: 3}
    full, full_model = _fit(tmp_path, splits, "full", Recorder(scores), epochs=8)
    with pytest.raises(KeyboardInterrupt):
        _fit(tmp_path, splits, "cut", Recorder(scores), epochs=8, stop_at=5)
    with pytest.raises(ValueError, match="other selection settings"):
        _fit(tmp_path, splits, "cut", Recorder(scores), {"every": 4}, epochs=8, resume=True)
    with pytest.raises(ValueError, match="other selection settings"):
        _fit(tmp_path, splits, "cut", None, epochs=8, resume=True)
    recorder = Recorder(scores)
    resumed, model = _fit(tmp_path, splits, "cut", recorder, epochs=8, resume=True)
    _assert_same_weights(full_model, model)
    assert resumed.best_epoch == full.best_epoch == 4
    assert resumed.selection["rounds"] == 4 and sorted(recorder.weights) == [6, 8]
    a, _ = load_checkpoint(full.checkpoint)
    b, _ = load_checkpoint(resumed.checkpoint)
    _assert_same_weights(a, b)
    assert not resume_path(tmp_path / "plain" / "model.pt").exists()
    plain, _ = _fit(tmp_path, splits, "plain", epochs=2)
    with pytest.raises(ValueError, match="other selection settings"):
        _fit(tmp_path, splits, "plain", Recorder(scores), epochs=4, resume=True)


def test_a_score_that_is_not_a_number_is_an_error(tmp_path, splits):
    with pytest.raises(ValueError, match="score must be a number"):
        _fit(tmp_path, splits, "bad", lambda model, epoch: {"score": "high"}, epochs=2)
