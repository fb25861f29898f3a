"""The env-seed ranges of planning episodes cannot overlap (core.seeds)."""

import itertools
import json
import re
from pathlib import Path

import pytest

from core import seeds
from core.seeds import (
    EPISODES_PER_SEED,
    SEED_RANGES,
    SELECTION_SEED,
    SeedRange,
    check_selection,
    env_seeds,
    range_of,
    seed_range,
)

ROOT = Path(__file__).resolve().parents[2]


def _overlap(a: range, b: range) -> bool:
    return a.start < b.stop and b.start < a.stop


def test_ranges_are_ordered_and_pairwise_disjoint():
    names = [r.name for r in SEED_RANGES]
    assert names == ["sweep", "fresh", "refine", "selection"]
    for a, b in itertools.combinations(SEED_RANGES, 2):
        assert not _overlap(range(a.first, a.last + 1), range(b.first, b.last + 1)), (a, b)
        assert not _overlap(a.env_seeds, b.env_seeds), (a.name, b.name)
    for a, b in itertools.pairwise(SEED_RANGES):
        assert a.last < b.first
    assert seed_range("sweep").env_seeds == range(0, 100_000)
    assert seed_range("fresh").env_seeds == range(100_000, 1_000_000)
    assert seed_range("selection").env_seeds == range(10_000_000, 20_000_000)
    assert [r.name for r in SEED_RANGES if r.reported] == ["sweep", "fresh"]
    with pytest.raises(ValueError, match="unknown seed range"):
        seed_range("validation")


def test_env_seeds_is_the_planning_jobs_formula_and_bounds_the_episodes():
    assert env_seeds(100, 3) == [100_000, 100_001, 100_002]
    assert env_seeds(SELECTION_SEED, 2) == [10_000_000, 10_000_001]
    assert env_seeds(5, EPISODES_PER_SEED)[-1] == 5999  # the last episode before seed 6's
    for bad in (0, EPISODES_PER_SEED + 1):
        with pytest.raises(ValueError, match="episodes must be 1 to 1000"):
            env_seeds(100, bad)


def test_selection_at_the_largest_episode_count_stays_in_its_range():
    selection = seed_range("selection")
    for plan_seed in (selection.first, SELECTION_SEED, selection.last):
        got = check_selection(plan_seed, EPISODES_PER_SEED)
        assert got == env_seeds(plan_seed, EPISODES_PER_SEED)
        assert all(s in selection.env_seeds for s in got)
        for other in SEED_RANGES:
            if other is not selection:
                assert not _overlap(range(got[0], got[-1] + 1), other.env_seeds)


@pytest.mark.parametrize("plan_seed", [0, 99, 100, 400, 599, 999, 1000, 1001, 9999, 20_000, -1])
def test_selection_refuses_plan_seeds_outside_its_range(plan_seed):
    with pytest.raises(ValueError, match="must be in 10000-19999"):
        check_selection(plan_seed, 10)


def test_selection_refuses_bad_episode_counts_and_non_int_seeds():
    for episodes in (0, EPISODES_PER_SEED + 1):
        with pytest.raises(ValueError, match="episodes must be"):
            check_selection(SELECTION_SEED, episodes)
    for plan_seed in (True, 10_000.0, "10000"):
        with pytest.raises(ValueError, match="plan seed"):
            check_selection(plan_seed, 10)


def test_selection_refuses_episodes_that_reach_another_range(monkeypatch):
    """Were a reported range to grow into the selection's, a selection there would be refused."""
    grown = SeedRange("fresh", 100, 10_000, True, "a fresh range grown too far")
    ranges = tuple(grown if r.name == "fresh" else r for r in SEED_RANGES)
    monkeypatch.setattr(seeds, "SEED_RANGES", ranges)
    with pytest.raises(ValueError, match="overlap the 'fresh' range"):
        check_selection(10_000, 10)
    assert check_selection(10_001, 10)[0] == 10_001_000


def test_range_of():
    assert range_of(0).name == "sweep" and range_of(100).name == "fresh"
    assert range_of(1001).name == "refine" and range_of(10_000).name == "selection"
    assert range_of(20_000) is None and range_of(-1) is None


def _commands(text: str) -> list[str]:
    """``gatelord plan`` / ``diagnose`` commands of a page, continuation lines joined."""
    joined = re.sub(r"\\\n\s*", " ", text)
    return re.findall(r"gatelord (?:plan|diagnose)\b[^`\n]*", joined)


def test_every_documented_planning_seed_is_in_a_reported_range():
    pages = [*sorted((ROOT / "docs").glob("*.md")), ROOT / "README.md", ROOT / "Makefile"]
    found = []
    for page in pages:
        for command in _commands(page.read_text()):
            for value in re.findall(r"--seed (\d+)", command):
                found.append(int(value))
                entry = range_of(int(value))
                assert entry is not None and entry.reported, (page.name, command)
    assert {100, 400} <= set(found)


def test_every_archived_plan_used_reported_seeds():
    plans = sorted((ROOT / "archive").rglob("plan.json"))
    assert plans
    for path in plans:
        record = json.loads(path.read_text())
        entry = range_of(record["seed"])
        assert entry is not None and entry.reported, path
        assert record["seeds"] == env_seeds(record["seed"], len(record["seeds"])), path
