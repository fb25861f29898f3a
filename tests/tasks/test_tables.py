"""Planning tables: grouping by label, ordering, and the pooled interval."""

import pytest

from planner.mpc import wilson_interval
from tasks.tables import aggregate, to_markdown


def _result(model, seed, wins, label=None, n=4):
    out = {"task": "rrc", "model": model, "planner": "icem", "seed": seed, "ms_per_step": 10.0,
           "success_rate": wins / n, "episodes": [{"success": i < wins} for i in range(n)]}
    if label is not None:
        out["label"] = label
    return out


def test_rows_group_by_label_so_two_checkpoints_of_one_type_stay_apart():
    results = [
        _result("gru", 0, 1),
        _result("gatelord", 0, 2, label="gatelord"),
        _result("gatelord", 1, 4, label="gatelord"),
        _result("gatelord", 0, 3, label="gatelord-paper"),
        _result("oracle", 0, 4),  # older files have no label: the model names the row
    ]
    rows = aggregate(results)
    assert [r.model for r in rows] == ["oracle", "gatelord", "gatelord-paper", "gru"]
    gatelord = rows[1]
    assert (gatelord.seeds, gatelord.episodes, gatelord.success_mean) == (2, 8, 0.75)
    assert gatelord.success_std == pytest.approx(0.3535533906)
    assert (gatelord.ci95_lo, gatelord.ci95_hi) == pytest.approx(wilson_interval(6, 8))
    assert "| rrc | gatelord-paper | icem | 0.75 ± 0.00 |" in to_markdown(rows)
