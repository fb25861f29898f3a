"""Tables of a sweep folder from hand-made cell records: mean, std and t-interval by hand."""

import csv
import io
import json
import math

import pytest

from jobs.aggregate import is_sweep_folder, mean_std_ci, sweep_tables, table_command
from jobs.grid import SweepError

T_975_2 = 4.302652729749464  # t-distribution 97.5% quantile, 2 degrees of freedom
T_975_1 = 12.706204736174707  # ... 1 degree of freedom


def _cell(folder, task, model, variant, seed, *, test, gen=None, hits=None, fa=None, plan=None,
          cell_hash="h", seconds=None):  # fmt: skip
    name = f"{task}-{model}-{variant}-s{seed}"
    path = folder / name
    path.mkdir(parents=True)
    label = model if variant == "base" else f"{model}-{variant}"
    train_s, eval_s, plan_s = seconds or (None, None, None)
    stages = {"train": {"seconds": train_s}, "evaluate": {"seconds": eval_s}}
    splits = {"test": {"mse": test, "gates": None}}
    if gen is not None:
        splits["generalization"] = {"mse": gen, "gates": None}
    if hits is not None:
        scored = "generalization" if gen is not None else "test"
        splits[scored]["gates"] = {"table": {"hits": hits, "false_alarms": fa}}
    (path / "eval.json").write_text(json.dumps({"task": task, "splits": splits}))
    if plan is not None:
        stages["plan"] = {"seconds": plan_s}
        wins, n = plan
        (path / "plan.json").write_text(json.dumps({
            "kind": "plan", "task": task, "model": model, "label": label, "planner": "icem",
            "success_rate": wins / n, "ms_per_step": 5.0,
            "episodes": [{"success": i < wins} for i in range(n)],
        }))  # fmt: skip
    record = {
        "kind": "sweep-cell", "name": name, "task": task, "model": model, "variant": variant,
        "seed": seed, "label": label, "hashes": {"cell": cell_hash}, "stages": stages,
    }  # fmt: skip
    (path / "cell.json").write_text(json.dumps(record))
    return name


def test_mean_std_ci_by_hand():
    stat = mean_std_ci([1.0, 2.0, 4.0])
    mean = 7 / 3
    std = math.sqrt(((1 - mean) ** 2 + (2 - mean) ** 2 + (4 - mean) ** 2) / 2)
    half = T_975_2 * std / math.sqrt(3)
    assert (stat.n, stat.mean, stat.std) == (3, pytest.approx(mean), pytest.approx(std))
    assert (stat.ci95_lo, stat.ci95_hi) == (pytest.approx(mean - half), pytest.approx(mean + half))
    one = mean_std_ci([5.0])
    assert (one.n, one.mean, one.std, one.ci95_lo) == (1, 5.0, None, None)
    assert mean_std_ci([]) is None


def test_sweep_tables_from_hand_made_cells(tmp_path):
    folder = tmp_path / "sweep"
    for seed, (test, gen, hits, fa) in enumerate([(1.0, 10.0, 0.9, 0.1), (2.0, 20.0, 1.0, 0.3),
                                                   (4.0, 40.0, 0.8, 0.2)]):  # fmt: skip
        _cell(folder, "rrc", "gatelord", "base", seed, test=test, gen=gen, hits=hits, fa=fa,
              plan=(seed, 2))  # fmt: skip
    for seed, test in enumerate([3.0, 5.0]):
        _cell(folder, "rrc", "gru", "base", seed, test=test, gen=2 * test, plan=(1, 2))
    _cell(folder, "rrc", "gatelord", "sigmoid", 0, test=7.0, hits=0.5, fa=0.5)
    assert is_sweep_folder(folder)

    tables = sweep_tables(folder)
    rows = {(r.model, r.variant): r for r in tables.eval_rows}
    assert [(r.model, r.variant) for r in tables.eval_rows] == [
        ("gatelord", "base"), ("gatelord", "sigmoid"), ("gru", "base"),
    ]  # fmt: skip
    g = rows["gatelord", "base"]
    assert g.seeds == (0, 1, 2) and g.gate_split == "generalization"
    assert g.test_mse.mean == pytest.approx(7 / 3) and g.gen_mse.mean == pytest.approx(70 / 3)
    std = math.sqrt(((0.9 - 0.9) ** 2 + (1.0 - 0.9) ** 2 + (0.8 - 0.9) ** 2) / 2)
    assert g.gate_hits.mean == pytest.approx(0.9) and g.gate_hits.std == pytest.approx(std)
    assert g.gate_hits.ci95_hi == pytest.approx(0.9 + T_975_2 * std / math.sqrt(3))
    gru = rows["gru", "base"]
    gru_std = math.sqrt(2.0)  # values 3, 5
    assert gru.test_mse.std == pytest.approx(gru_std)
    assert gru.test_mse.ci95_lo == pytest.approx(4.0 - T_975_1 * gru_std / math.sqrt(2))
    assert gru.gate_hits is None
    sig = rows["gatelord", "sigmoid"]
    assert sig.gate_split == "test" and sig.gen_mse is None and sig.test_mse.std is None

    md = tables.written["eval_md"].read_text()
    half = T_975_2 * math.sqrt(7 / 3) / math.sqrt(3)
    assert (f"| rrc | gatelord | base | 3 | {7 / 3:.2e} ± {math.sqrt(7 / 3):.2e} "
            f"[{7 / 3 - half:.2e}, {7 / 3 + half:.2e}] |") in md  # fmt: skip
    assert "| rrc | gatelord | sigmoid | 1 | 7.00e+00 | - | - | 0.500 | 0.500 |" in md
    # gen / test per seed: gatelord 10, 10, 10; gru 2, 2
    assert g.gen_ratio.mean == pytest.approx(10.0) and g.gen_ratio.std == pytest.approx(0.0)
    assert rows["gru", "base"].gen_ratio.mean == pytest.approx(2.0) and sig.gen_ratio is None
    assert "| 10.00 ± 0.00 [10.00, 10.00] |" in md
    csv_rows = list(csv.DictReader(io.StringIO(tables.written["eval_csv"].read_text())))
    assert csv_rows[0]["test_mse_n"] == "3"
    assert float(csv_rows[0]["test_mse_ci95_lo"]) == pytest.approx(7 / 3 - half)
    assert csv_rows[1]["gen_mse_mean"] == ""
    assert tables.written["eval_png"].stat().st_size > 0
    assert "event_png" not in tables.written  # no cell has an error by event offset

    # planning: jobs/tables.py rows, one per model x variant that planned
    plan = {r.model: r for r in tables.plan_rows}
    assert set(plan) == {"gatelord", "gru"}
    assert (plan["gatelord"].successes, plan["gatelord"].episodes) == (3, 6)
    assert plan["gatelord"].success_mean == pytest.approx(0.5)
    assert plan["gru"].seeds == 2
    assert tables.written["plan_png"].stat().st_size > 0
    assert "## Planning" in tables.markdown and "| rrc | gru | icem |" in tables.markdown


def test_latent_and_gate_columns_only_where_some_row_has_them(tmp_path):
    folder = tmp_path / "sweep"
    for seed, (dims, openings) in enumerate([(2.0, 10.0), (4.0, 20.0)]):
        name = _cell(folder, "billiard", "gatelord", "base", seed, test=1.0, hits=0.9, fa=0.1)
        path = folder / name / "eval.json"
        result = json.loads(path.read_text())
        result["splits"]["test"]["latent"] = {"dims_changed_per_sequence": dims}
        result["splits"]["test"]["gates"]["openings_per_sequence"] = openings
        path.write_text(json.dumps(result))
    _cell(folder, "billiard", "gru", "base", 0, test=2.0)
    tables = sweep_tables(folder)
    rows = {r.model: r for r in tables.eval_rows}
    assert rows["gatelord"].dims_changed.mean == pytest.approx(3.0)
    assert rows["gatelord"].dims_changed.std == pytest.approx(math.sqrt(2.0))
    assert rows["gatelord"].gate_openings.mean == pytest.approx(15.0)
    assert rows["gru"].dims_changed is None and rows["gru"].gate_openings is None
    md = tables.written["eval_md"].read_text()
    assert md.splitlines()[0].endswith("| latent dims changed / seq | gate openings / seq |")
    assert "| 0.900 ± 0.000 [0.900, 0.900] | 0.100 ± 0.000 [0.100, 0.100] | 3.00 ± 1.41" in md
    assert md.splitlines()[-1].endswith("| - | - | - | - |")  # gru: no gates, no latent record
    # without any such record the table keeps its nine columns
    plain = tmp_path / "plain"
    _cell(plain, "rrc", "gru", "base", 0, test=2.0)
    header = sweep_tables(plain).written["eval_md"].read_text().splitlines()[0]
    assert header.endswith("| gate hits | gate false alarms |")


def test_stale_cells_are_left_out_and_reported(tmp_path, capsys):
    folder = tmp_path / "sweep"
    a = _cell(folder, "rrc", "gru", "base", 0, test=1.0, cell_hash="new")
    b = _cell(folder, "rrc", "gru", "base", 1, test=9.0, cell_hash="old")
    listed = {a: {"hash": "new"}, b: {"hash": "new"}, "rrc-gru-base-s2": {"hash": "new"}}
    (folder / "sweep.json").write_text(json.dumps({"kind": "sweep", "cells": listed}))
    out = tmp_path / "tables"
    assert table_command(folder, out, with_plot=False) == 0
    printed = capsys.readouterr().out
    assert "| rrc | gru | base | 1 | 1.00e+00 |" in printed
    assert f"left out (settings changed, not redone yet): {b}" in printed
    assert "not finished: rrc-gru-base-s2" in printed
    assert (out / "evaluation.md").is_file() and not (out / "planning.md").exists()


def test_cost_table_from_the_stage_seconds(tmp_path):
    folder = tmp_path / "sweep"
    # gatelord: 600 + 60 + 240 s = 15 min and 1200 + 60 + 540 s = 30 min per cell
    _cell(folder, "rrc", "gatelord", "base", 0, test=1.0, plan=(1, 2), seconds=(600, 60, 240))
    _cell(folder, "rrc", "gatelord", "base", 1, test=1.0, plan=(1, 2), seconds=(1200, 60, 540))
    _cell(folder, "rrc", "gru", "base", 0, test=1.0, seconds=(300, 60, None))  # 6 min, no plan
    _cell(folder, "rrc", "gru", "base", 1, test=1.0)  # an old record without timings
    # a training resumed after a killed attempt: 10 epochs at 30 s count, not the last 60 s
    resumed = _cell(folder, "rrc", "elman", "base", 1, test=1.0, seconds=(60, 0, None))
    record = json.loads((folder / resumed / "cell.json").read_text())
    record["stages"]["train"].update(resumed=True, seconds_per_epoch=30.0, epochs=10)
    (folder / resumed / "cell.json").write_text(json.dumps(record))
    failed = {"name": "rrc-elman-base-s0", "status": "failed", "log": "x", "error": "e",
              "attempt": 1, "seconds": 1800.0}  # fmt: skip
    (folder / "failures.json").write_text(json.dumps({"failed": [failed]}))

    tables = sweep_tables(folder, with_plot=False)
    rows = {r.model: r for r in tables.cost_rows}
    g = rows["gatelord"]
    assert g.cells == 2 and g.minutes == pytest.approx((15.0, 30.0))
    assert g.train_minutes == pytest.approx((10.0, 20.0))
    assert g.core_hours == pytest.approx(0.75)
    assert (rows["gru"].cells, rows["gru"].minutes) == (2, pytest.approx((6.0,)))
    assert rows["gru"].core_hours == pytest.approx(0.1)
    md = tables.written["cost_md"].read_text()
    assert "| rrc | gatelord | base | 2 | 22.5 (15.0-30.0) | 15.0 | 0.75 |" in md
    assert "| rrc | gru | base | 2 (1 timed) | 6.0 | 5.0 | 0.10 |" in md
    assert "| rrc | elman | base | 1 | 5.0 | 5.0 | 0.08 |" in md
    assert "| all | | | 5 (4 timed) | | | 0.93 |" in md
    assert "failed attempts (failures.json): 1, 0.50 core-hours: rrc-elman-base-s0" in md
    assert "## Cost" in tables.markdown


def test_empty_or_missing_folder_is_an_error(tmp_path):
    with pytest.raises(SweepError, match="no such sweep folder"):
        sweep_tables(tmp_path / "nope")
    with pytest.raises(SweepError, match="no finished sweep cells"):
        sweep_tables(tmp_path)
    assert not is_sweep_folder(tmp_path)


def test_error_by_event_plot(tmp_path):
    folder = tmp_path / "sweep"
    for seed in (0, 1):
        name = _cell(folder, "fetch", "gatelord", "base", seed, test=1.0, gen=2.0)
        path = folder / name / "eval.json"
        result = json.loads(path.read_text())
        result["event"] = "grasped"
        for split in ("test", "generalization"):
            result["splits"][split]["mse_by_event_offset"] = {
                "offsets": [-1, 0, 1], "mse": [1e-4, 2e-4 * (seed + 1), 1e-4], "count": [3, 3, 3],
                "sequences": 3}
        path.write_text(json.dumps(result))
    tables = sweep_tables(folder)
    assert tables.written["event_png"].stat().st_size > 0


def _welch_p(a, b):
    """Two-sided Welch's t-test by its formula (Welch-Satterthwaite degrees of freedom)."""
    from scipy.stats import t

    def mean_var(x):
        m = sum(x) / len(x)
        return m, sum((v - m) ** 2 for v in x) / (len(x) - 1)

    (ma, va), (mb, vb) = mean_var(a), mean_var(b)
    sa, sb = va / len(a), vb / len(b)
    df = (sa + sb) ** 2 / (sa**2 / (len(a) - 1) + sb**2 / (len(b) - 1))
    return 2 * t.sf(abs(ma - mb) / math.sqrt(sa + sb), df)


def test_tasks_keeps_only_those_tasks_cells(tmp_path, capsys):
    folder = tmp_path / "sweep"
    for seed in (0, 1):
        _cell(folder, "rrc", "gatelord", "base", seed, test=1.0, plan=(2, 2), seconds=(60, 0, 0))
        _cell(folder, "shepherd", "gatelord", "plan", seed, test=3.0, plan=(seed, 2),
              seconds=(600, 0, 0))  # fmt: skip
    _cell(folder, "shepherd", "gru", "plan", 0, test=5.0, plan=(0, 2), seconds=(300, 0, 0))
    listed = ["rrc-gru-base-s0", "shepherd-gru-plan-s1", "shepherd-gatelord-plan-s0"]
    cells = {name: {"hash": "h"} for name in listed}
    (folder / "sweep.json").write_text(json.dumps({"kind": "sweep", "cells": cells}))

    tables = sweep_tables(folder, tmp_path / "shepherd", with_plot=False, tasks=["shepherd"])
    assert [(r.task, r.model) for r in tables.eval_rows] == [
        ("shepherd", "gatelord"), ("shepherd", "gru"),
    ]  # fmt: skip
    assert {r.task for r in tables.plan_rows} == {"shepherd"}
    assert [(r.model, r.successes, r.episodes) for r in tables.plan_rows] == [
        ("gatelord-plan", 1, 4), ("gru-plan", 0, 2),
    ]  # fmt: skip
    assert [(r.task, r.cells) for r in tables.cost_rows] == [("shepherd", 2), ("shepherd", 1)]
    assert "not finished: shepherd-gru-plan-s1" in tables.markdown
    assert "rrc" not in tables.markdown
    assert (tmp_path / "shepherd" / "planning.md").is_file()

    both = sweep_tables(folder, tmp_path / "all", with_plot=False)
    assert {r.task for r in both.eval_rows} == {"rrc", "shepherd"}
    with pytest.raises(SweepError, match=r"no finished cells of task 'fetch'.*rrc, shepherd"):
        sweep_tables(folder, tmp_path / "x", tasks=["shepherd", "fetch"])

    from cli import main

    assert main(["table", str(folder), "--tasks", "rrc", "--out", str(tmp_path / "rrc")]) == 0
    printed = capsys.readouterr().out
    assert "| rrc | gatelord | base |" in printed and "shepherd" not in printed
    assert main(["table", str(folder / "shepherd-gru-plan-s0" / "plan.json"), "--tasks",
                 "rrc"]) == 2  # fmt: skip
    assert "--tasks rrc: only for a `gatelord sweep` folder" in capsys.readouterr().err


def test_comparison_against_the_gatelord_row_by_hand(tmp_path):
    folder = tmp_path / "sweep"
    for seed, (test, gen) in enumerate([(1.0, 10.0), (2.0, 20.0), (4.0, 40.0)]):
        _cell(folder, "rrc", "gatelord", "base", seed, test=test, gen=gen)
    for seed, (test, gen) in enumerate([(3.0, 6.0), (5.0, 30.0)]):
        _cell(folder, "rrc", "gru", "base", seed, test=test, gen=gen)
    _cell(folder, "rrc", "gatelord", "sigmoid", 0, test=0.5)  # one seed, no generalisation set
    _cell(folder, "billiard", "gru", "base", 0, test=1.0)  # a task with one row: no comparison

    tables = sweep_tables(folder, with_plot=False)
    by = {(c.label, c.metric): c for c in tables.comparisons}
    assert set(by) == {("gru", "test_mse"), ("gru", "gen_mse"), ("gatelord-sigmoid", "test_mse")}
    assert {c.reference for c in tables.comparisons} == {"gatelord"}
    test = by["gru", "test_mse"]
    assert test.ratio == pytest.approx(4.0 / (7 / 3))
    log = [math.log(v) for v in (3.0, 5.0)], [math.log(v) for v in (1.0, 2.0, 4.0)]
    assert test.p_value == pytest.approx(_welch_p(*log))
    assert (test.higher, test.shared) == (2, 2)  # 3 > 1 and 5 > 2
    gen = by["gru", "gen_mse"]
    assert gen.ratio == pytest.approx(18.0 / (70 / 3))
    assert (gen.higher, gen.shared) == (1, 2)  # 6 < 10, 30 > 20
    sig = by["gatelord-sigmoid", "test_mse"]
    assert (sig.ratio, sig.p_value, sig.higher, sig.shared) == (pytest.approx(0.5 / (7 / 3)),
                                                                None, 0, 1)  # fmt: skip
    md = tables.written["compare_md"].read_text()
    p = _welch_p(*log)
    assert f"| rrc | gru | gatelord | 1.71 | {p:#.3g} | 2/2 | 0.77 |" in md
    assert "| rrc | gatelord-sigmoid | gatelord | 0.21 | - | 0/1 | - | - | - |" in md
    assert "billiard" not in md
    assert "## Against the reference row" in tables.markdown

    # another reference: every row of the task against it; an unknown one lists the rows
    other = sweep_tables(folder, tmp_path / "t2", with_plot=False, reference="gru")
    assert {(c.label, c.reference) for c in other.comparisons} == {
        ("gatelord", "gru"), ("gatelord-sigmoid", "gru")}  # fmt: skip
    flipped = {c.metric: c for c in other.comparisons if c.label == "gatelord"}
    assert flipped["test_mse"].ratio == pytest.approx((7 / 3) / 4.0)
    assert flipped["test_mse"].p_value == pytest.approx(p)
    with pytest.raises(SweepError, match="'lstm' is not a row of task 'rrc'; available: "
                                         "gatelord, gatelord-sigmoid, gru"):  # fmt: skip
        sweep_tables(folder, tmp_path / "t3", with_plot=False, reference="lstm")


def test_docs_compare_sweeps_pairs_each_row_with_its_models_base_row(tmp_path, monkeypatch, capsys):
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "scripts" / "compare_sweeps.py"
    spec = importlib.util.spec_from_file_location("compare_sweeps", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    base, other = tmp_path / "tables23", tmp_path / "d3"
    for folder in (base, other):  # the GateL0RD cells copied: not compared with themselves
        for seed, test in enumerate([1.0, 2.0]):
            _cell(folder, "rrc", "gatelord", "base", seed, test=test, gen=10 * test)
    for seed, (test, gen) in enumerate([(3.0, 6.0), (5.0, 30.0)]):
        _cell(base, "rrc", "gru", "base", seed, test=test, gen=gen)
        _cell(other, "rrc", "gru", "lr1e-3", seed, test=test / 2, gen=gen / 2)
    _cell(other, "rrc", "lstm", "lr1e-3", 0, test=1.0)  # no lstm row in the base sweep: skipped
    out = tmp_path / "vs.md"
    monkeypatch.setattr(sys, "argv", ["compare_sweeps", str(base), str(other), "--out", str(out)])
    module.main()
    lines = out.read_text().splitlines()
    assert capsys.readouterr().out.splitlines() == lines
    def p(values):  # halved on every seed: Welch's test of log(v / 2) against log(v)
        logs = [math.log(v) for v in values]
        return _welch_p([v - math.log(2) for v in logs], logs)

    assert lines[2:] == [f"| rrc | d3:gru-lr1e-3 | tables23:gru | 0.50 | {p([3.0, 5.0]):#.3g} "
                         f"| 0/2 | 0.50 | {p([6.0, 30.0]):#.3g} | 0/2 |"]  # fmt: skip
