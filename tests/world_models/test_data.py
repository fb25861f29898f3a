import math

import numpy as np
import pytest
import torch

from world_models.data import SequenceData, iter_batches


def switch_arrays(num: int = 64, steps: int = 10, seed: int = 0) -> dict[str, np.ndarray]:
    """A 2-d toy system with a hidden switch, laid out like a dataset split.

    o = (agent x, robot y); the agent moves by 0.1 a[0]; once the hidden flag ``controlled``
    is on (from a random step in half of the sequences) the robot moves by 0.1 a[1].
    """
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(num, steps, 2)).astype(np.float32)
    onset = rng.integers(2, steps, size=num)
    onset[num // 2 :] = steps + 1  # never controlled
    controlled = np.arange(steps + 1)[None, :] >= onset[:, None]  # [S, T + 1]
    obs = np.zeros((num, steps + 1, 2), dtype=np.float32)
    obs[:, 0] = rng.uniform(-0.5, 0.5, size=(num, 2))
    for t in range(steps):
        obs[:, t + 1, 0] = obs[:, t, 0] + 0.1 * actions[:, t, 0]
        obs[:, t + 1, 1] = obs[:, t, 1] + 0.1 * actions[:, t, 1] * controlled[:, t + 1]
    return {"obs": obs, "actions": actions, "controlled": controlled, "seed": np.int64(seed)}


def switch_data(num: int = 64, steps: int = 10, seed: int = 0) -> SequenceData:
    return SequenceData.from_arrays(switch_arrays(num, steps, seed))


def test_from_arrays_shapes_and_events():
    data = switch_data(num=12, steps=5)
    assert len(data) == 12 and data.horizon == 5 and data.obs_dim == 2 and data.act_dim == 2
    assert data.obs.dtype == torch.float32
    assert set(data.events) == {"controlled"}  # the scalar "seed" entry is ignored
    assert data.events["controlled"].dtype == torch.bool
    assert data.has_event("controlled").sum() == 6
    onsets = data.event_onsets("controlled")
    assert onsets.shape == (12, 5)
    assert onsets.sum(dim=1).tolist() == [1] * 6 + [0] * 6


def test_event_onsets_by_hand():
    flags = torch.tensor([[False, False, True, True], [True, True, False, True]])
    data = SequenceData(obs=torch.zeros(2, 4, 1), actions=torch.zeros(2, 3, 1), events={"e": flags})
    assert data.event_onsets("e").tolist() == [[False, True, False], [False, False, True]]
    with pytest.raises(KeyError, match="known events"):
        data.event("missing")


def test_subset_and_validation():
    data = switch_data(num=10)
    part = data.subset([1, 3, 5])
    assert len(part) == 3
    torch.testing.assert_close(part.obs, data.obs[[1, 3, 5]])
    assert part.events["controlled"].shape == (3, 11)
    with pytest.raises(ValueError, match="obs must be"):
        SequenceData(obs=torch.zeros(2, 4, 1), actions=torch.zeros(2, 4, 1))
    with pytest.raises(KeyError, match="actions"):
        SequenceData.from_arrays({"obs": np.zeros((2, 3, 1))})
    bad = switch_arrays(num=4)
    bad["obs"][0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        SequenceData.from_arrays(bad)


@pytest.mark.parametrize("num,batch_size", [(64, 16), (70, 16), (10, 32)])
def test_plain_batches_are_one_shuffled_pass(num, batch_size):
    data = switch_data(num=num)
    batches = list(iter_batches(data, batch_size, torch.Generator().manual_seed(0)))
    assert len(batches) == math.ceil(num / batch_size)
    assert sorted(torch.cat(batches).tolist()) == list(range(num))


def test_balanced_batches_are_half_and_half():
    data = switch_data(num=64).subset(list(range(40)))  # 32 with the event, 8 without
    ever = data.has_event("controlled")
    gen = torch.Generator().manual_seed(1)
    batches = list(iter_batches(data, 16, gen, balance_key="controlled"))
    assert len(batches) == math.ceil(40 / 16) == 3
    assert [len(b) for b in batches] == [16, 16, 8]
    for batch in batches:
        assert int(ever[batch].sum()) == len(batch) // 2
    # the event half is one shuffled pass: 20 distinct of the 32 event sequences
    with_event = torch.cat([b[ever[b]] for b in batches])
    assert len(set(with_event.tolist())) == len(with_event) == 20
    # the no-event half cycles through its 8 sequences in whole passes (20 = 8 + 8 + 4)
    counts = torch.bincount(torch.cat([b[~ever[b]] for b in batches]), minlength=40)
    assert sorted(counts[~ever].tolist()) == [2, 2, 2, 2, 3, 3, 3, 3]


def test_balanced_batches_reproducible_and_checked():
    data = switch_data(num=64)
    first = list(iter_batches(data, 16, torch.Generator().manual_seed(3), "controlled"))
    again = list(iter_batches(data, 16, torch.Generator().manual_seed(3), "controlled"))
    assert all(torch.equal(a, b) for a, b in zip(first, again, strict=True))
    # 32/32 split, 4 batches of 8 + 8: exactly one pass over each group
    assert sorted(torch.cat(first).tolist()) == list(range(64))
    never = data.subset(list(range(32, 64)))
    with pytest.raises(ValueError, match="cannot balance"):
        next(iter_batches(never, 8, torch.Generator(), "controlled"))
    with pytest.raises(ValueError, match="batch_size"):
        next(iter_batches(data, 0, torch.Generator()))
