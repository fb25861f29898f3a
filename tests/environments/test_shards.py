"""Generic shard machinery: store resume rules, atomic writes, quota filling (no simulator)."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass

import numpy as np

from environments import shards


@dataclass(frozen=True)
class Key:
    """A minimal shard key."""

    split: str
    index: int
    first_seed: int
    count: int

    @property
    def name(self) -> str:
        return f"{self.split}-{self.index:05d}"


def work(spec: Key) -> dict[str, np.ndarray]:
    """Toy generator: every third seed yields a sequence (its value is the seed)."""
    seeds = np.arange(spec.first_seed, spec.first_seed + spec.count)
    return {"y": np.where(seeds % 3 == 0, seeds, -1), "seconds": np.array(0.5)}


def test_store_resume_rules(tmp_path, caplog):
    folder = tmp_path / "s"
    store = shards.ShardStore(folder, "hash-a")
    a, b, c = Key("train", 0, 0, 4), Key("train", 1, 4, 4), Key("val", 0, 100, 4)
    for key in (a, b, c):
        store.save(key, work(key))
    assert store.generated == 3 and all(store.valid(k) for k in (a, b, c))
    np.testing.assert_array_equal(store.load(b)["y"], [-1, -1, 6, -1])
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["format"] == 1 and manifest["shards"]["train-00001"]["first_seed"] == 4
    assert manifest["shards"]["train-00001"]["seconds"] == 0.5

    with open(folder / "train-00000.npz", "r+b") as f:
        f.seek(100)
        f.write(b"\x00flip\x00")
    entries = json.loads((folder / "manifest.json").read_text())
    del entries["shards"]["val-00000"]
    (folder / "manifest.json").write_text(json.dumps(entries))
    (folder / ".train-00002.npz.tmp-42").write_bytes(b"half")
    with caplog.at_level(logging.WARNING, logger="environments.shards"):
        again = shards.ShardStore(folder, "hash-a")
        assert not again.valid(a) and again.valid(b) and not again.valid(c)
        assert not again.valid(Key("train", 1, 5, 4))  # other first seed
        assert not shards.ShardStore(folder, "hash-b").valid(b)  # other settings
        assert not again.valid(Key("train", 7, 0, 4))  # no file
    text = caplog.text
    assert "train-00000.npz is corrupt" in text and "val-00000.npz is partial" in text
    assert text.count("is stale") == 2 and ".train-00002.npz.tmp-42" in text
    assert not list(folder.glob(".*tmp*"))
    (folder / "manifest.json").write_text("{not json")
    assert not shards.ShardStore(folder, "hash-a").valid(b)


def fill(store, quotas, filtered=True, seen=None):
    shards.fill_quotas(
        quotas,
        store,
        shards.LocalExecutor(work),
        lambda split, index: Key(split, index, 1000 * (split == "val") + 4 * index, 4),
        (lambda arrays: arrays["y"]) if filtered else (lambda arrays: np.zeros(len(arrays["y"]))),
        shard_episodes=4,
        filtered=filtered,
        on_shard=None if seen is None else lambda spec: seen.append(spec.name),
    )


def test_fill_quotas_filtered_and_resumed(tmp_path):
    store = shards.ShardStore(tmp_path, "h")
    quotas = {"train": shards.SplitQuota("train", 5, 40), "val": shards.SplitQuota("val", 2, 8)}
    seen = []
    fill(store, quotas, seen=seen)
    # train: seeds 0, 3, ..., 12 are the first 5 multiples of 3 -> shards 0..3 (seeds 0..15)
    assert quotas["train"].filled() and quotas["train"].prefix() == (4, 16, 6)
    # val: seeds 1000..1007 hold 1002 and 1005 -> both shards, then the cap
    assert quotas["val"].filled() and quotas["val"].prefix() == (2, 8, 2)
    assert quotas["train"].seconds == 2.0 and store.generated == 6 and len(seen) == 6
    again = {"train": shards.SplitQuota("train", 5, 40), "val": shards.SplitQuota("val", 3, 8)}
    store2 = shards.ShardStore(tmp_path, "h")
    fill(store2, again)
    assert (store2.reused, store2.generated) == (6, 0)
    assert again["train"].filled() and not again["val"].filled()  # cap 8 holds only 2


def test_fill_quotas_unfiltered(tmp_path):
    store = shards.ShardStore(tmp_path, "h")
    quotas = {"train": shards.SplitQuota("train", 9, 9)}
    fill(store, quotas, filtered=False)
    # every episode yields one sequence: shards until next_index * 4 >= 9, none submitted early
    assert quotas["train"].next_index == 3 and store.generated == 3
    assert quotas["train"].filled() and quotas["train"].prefix() == (3, 12, 12)
