"""Planning tables: grouping by label, ordering, the pooled interval, and significance."""

import csv
import json
from math import comb

import pytest

from cli import main
from jobs.tables import aggregate, fisher_p, to_markdown
from planner.mpc import wilson_interval


def _result(model, seed, wins, label=None, n=4):
    out = {
        "task": "rrc",
        "model": model,
        "planner": "icem",
        "seed": seed,
        "ms_per_step": 10.0,
        "success_rate": wins / n,
        "episodes": [{"success": i < wins} for i in range(n)],
    }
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


# --- significance: two-sided Fisher exact test against a reference row ----------------------


def _run(task, model, seed, wins, n=10, label=None, planner="icem"):
    out = _result(model, seed, wins, label=label, n=n)
    out.update(task=task, planner=planner, kind="plan")
    return out


def _hypergeom_two_sided(wins_a, n_a, wins_b, n_b):
    """Two-sided Fisher p by hand: sum of the hypergeometric tables no likelier than observed."""
    k_total, n_total = wins_a + wins_b, n_a + n_b

    def pmf(k):
        return comb(k_total, k) * comb(n_total - k_total, n_a - k) / comb(n_total, n_a)

    ks = range(max(0, n_a - (n_total - k_total)), min(k_total, n_a) + 1)
    observed = pmf(wins_a)
    return sum(pmf(k) for k in ks if pmf(k) <= observed * (1 + 1e-9))


def test_fisher_p_values_match_hand_computed_ones():
    # 10/10 vs 0/10: only the observed table and its mirror image are that extreme
    assert fisher_p(10, 10, 0, 10) == pytest.approx(2 / comb(20, 10), rel=1e-9)
    assert fisher_p(10, 10, 0, 10) == pytest.approx(1.0825e-05, rel=1e-4)
    assert fisher_p(5, 10, 5, 10) == pytest.approx(1.0)
    # unequal sizes, asymmetric distribution: 9/12 vs 2/8. X = successes of the first row is
    # hypergeometric (20 episodes, 11 successes, 12 drawn), P(X=k) = C(11,k) C(9,12-k) / C(20,12)
    # for k = 3..11; P(X=9) = 154/4199 and the tables no likelier are k = 3, 4, 9, 10, 11:
    by_hand = (
        comb(11, 3) * comb(9, 9)
        + comb(11, 4) * comb(9, 8)
        + comb(11, 9) * comb(9, 3)
        + comb(11, 10) * comb(9, 2)
        + comb(11, 11) * comb(9, 1)
    ) / comb(20, 12)
    assert by_hand == pytest.approx(16 / 247)
    assert _hypergeom_two_sided(9, 12, 2, 8) == pytest.approx(by_hand)
    assert fisher_p(9, 12, 2, 8) == pytest.approx(by_hand, rel=1e-9)
    assert fisher_p(2, 8, 9, 12) == pytest.approx(by_hand, rel=1e-9)  # symmetric in the rows
    assert fisher_p(3, 7, 6, 9) == pytest.approx(_hypergeom_two_sided(3, 7, 6, 9), rel=1e-9)


def test_default_reference_is_the_best_row_of_each_task():
    results = [
        _run("rrc", "oracle", 0, 10),
        _run("rrc", "gatelord", 0, 5),
        _run("rrc", "gatelord", 1, 4),
        _run("rrc", "gru", 0, 0),
        _run("shepherd", "gatelord", 0, 3),
        _run("shepherd", "gru", 0, 9, n=12),  # best of shepherd: 9/12
        _run("shepherd", "lstm", 0, 2, n=8),
    ]
    rows = {(r.task, r.model): r for r in aggregate(results)}
    oracle, gatelord, gru = rows["rrc", "oracle"], rows["rrc", "gatelord"], rows["rrc", "gru"]
    assert (oracle.successes, gatelord.successes, gatelord.episodes) == (10, 9, 20)
    assert oracle.reference is None and oracle.p_value is None
    assert gatelord.reference == gru.reference == "oracle"
    assert gru.p_value == pytest.approx(2 / comb(20, 10), rel=1e-9)
    assert gatelord.p_value == pytest.approx(_hypergeom_two_sided(9, 20, 10, 10), rel=1e-9)
    # shepherd has no oracle: its own best row is its reference, not rrc's oracle
    assert rows["shepherd", "gru"].p_value is None and rows["shepherd", "gru"].reference is None
    lstm = rows["shepherd", "lstm"]
    assert lstm.reference == "gru" and lstm.successes == 2
    assert lstm.p_value == pytest.approx(16 / 247, rel=1e-9)
    assert rows["shepherd", "gatelord"].p_value == pytest.approx(
        _hypergeom_two_sided(3, 10, 9, 12), rel=1e-9
    )


def test_explicit_reference_and_label_planner_for_ambiguous_labels():
    results = [
        _run("rrc", "oracle", 0, 10),
        _run("rrc", "oracle", 0, 6, planner="cem"),
        _run("rrc", "gru", 0, 5),
    ]
    rows = aggregate(results, reference="gru")
    assert [(r.model, r.planner, r.reference) for r in rows] == [
        ("oracle", "cem", "gru"),
        ("oracle", "icem", "gru"),
        ("gru", "icem", None),
    ]
    assert rows[1].p_value == pytest.approx(_hypergeom_two_sided(10, 10, 5, 10), rel=1e-9)
    with pytest.raises(ValueError, match="ambiguous.*oracle/cem, oracle/icem, gru"):
        aggregate(results, reference="oracle")
    rows = aggregate(results, reference="oracle/cem")
    assert rows[0].p_value is None and rows[2].reference == "oracle/cem"
    # default: the best row, named with its planner because the label alone is ambiguous
    assert aggregate(results)[2].reference == "oracle/icem"


def _write_runs(tmp_path, results):
    paths = []
    for i, r in enumerate(results):
        path = tmp_path / f"run-{i}.json"
        path.write_text(json.dumps(r))
        paths.append(str(path))
    return paths


def test_markdown_and_csv_show_the_p_value_column(tmp_path, capsys):
    paths = _write_runs(
        tmp_path,
        [
            _run("rrc", "oracle", 0, 10),
            _run("rrc", "gatelord", 0, 9, n=12),
            _run("rrc", "gru", 0, 0),
            _run("rrc", "lstm", 0, 10),
        ],
    )
    prefix = tmp_path / "table"
    assert main(["-q", "table", *paths, "--out", str(prefix)]) == 0
    md = (tmp_path / "table.md").read_text()
    assert md == capsys.readouterr().out
    header = md.splitlines()[0]
    assert "| 95% CI (pooled) | p (Fisher, vs ref) | seeds x episodes |" in header
    # ties (oracle and lstm both 10/10) go to the row listed first
    assert "| rrc | oracle | icem | 1.00 ± 0.00 | [0.72, 1.00] | ref | 1 x 10 |" in md
    assert "| rrc | gatelord | icem | 0.75 ± 0.00 | [0.47, 0.91] | 0.221 (vs oracle) |" in md
    assert "| rrc | gru | icem | 0.00 ± 0.00 | [0.00, 0.28] | <1e-4 (vs oracle) |" in md
    assert "| rrc | lstm | icem | 1.00 ± 0.00 | [0.72, 1.00] | 1.00 (vs oracle) |" in md
    with open(tmp_path / "table.csv", newline="") as f:
        rows = {r["model"]: r for r in csv.DictReader(f)}
    assert {"successes", "reference", "p_value"} <= set(rows["oracle"])
    assert rows["oracle"]["reference"] == "" and rows["oracle"]["p_value"] == ""
    assert rows["gatelord"]["successes"] == "9" and rows["gatelord"]["reference"] == "oracle"
    assert float(rows["gatelord"]["p_value"]) == pytest.approx(
        _hypergeom_two_sided(9, 12, 10, 10), rel=1e-9
    )
    assert float(rows["gru"]["p_value"]) == pytest.approx(2 / comb(20, 10), rel=1e-9)  # full float


def test_cli_reference_option_and_a_bad_reference(tmp_path, capsys):
    paths = _write_runs(
        tmp_path,
        [
            _run("rrc", "oracle", 0, 10),
            _run("rrc", "gatelord", 0, 5),
            _run("rrc", "gru", 0, 0),
            _run("shepherd", "gatelord", 0, 5),
            _run("shepherd", "gru", 0, 0),
        ],
    )
    prefix = tmp_path / "t"
    assert main(["-q", "table", *paths, "--out", str(prefix), "--reference", "gatelord"]) == 0
    md = capsys.readouterr().out
    assert "| rrc | gatelord | icem | 0.50 ± 0.00 | [0.24, 0.76] | ref |" in md
    assert "| rrc | oracle | icem | 1.00 ± 0.00 | [0.72, 1.00] | 0.0325 (vs gatelord) |" in md
    assert "| shepherd | gru | icem | 0.00 ± 0.00 | [0.00, 0.28] | 0.0325 (vs gatelord) |" in md
    with open(tmp_path / "t.csv", newline="") as f:
        refs = {(r["task"], r["model"]): r["reference"] for r in csv.DictReader(f)}
    assert refs == {
        ("rrc", "oracle"): "gatelord",
        ("rrc", "gatelord"): "",
        ("rrc", "gru"): "gatelord",
        ("shepherd", "gatelord"): "",
        ("shepherd", "gru"): "gatelord",
    }
    # oracle is in rrc but not in shepherd: the error names the value, task and labels
    assert main(["table", *paths, "--out", str(prefix), "--reference", "oracle"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "'oracle'" in err and "'shepherd'" in err and "available: gatelord, gru" in err
    assert main(["table", *paths, "--out", str(prefix), "--reference", "gatelrod"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--reference 'gatelrod'" in err and "available: oracle, gatelord, gru" in err
