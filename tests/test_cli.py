import json

import pytest

from cli import main


def test_generate_plan_table_end_to_end(tmp_path, capsys):
    data = tmp_path / "rrc"
    assert (
        main(
            [
                "-q",
                "generate",
                "--task",
                "rrc",
                "--dataset",
                "random",
                "--out",
                str(data),
                "--sizes",
                "20,10,10",
                "--seed",
                "3",
            ]
        )
        == 0
    )
    meta = json.loads((data / "meta.json").read_text())
    assert meta["sizes"] == {"train": 20, "val": 10, "test": 10} and meta["policy"] == "random"
    runs = []
    for seed in (0, 1):
        out = tmp_path / f"oracle-{seed}.json"
        assert (
            main(
                [
                    "-q",
                    "plan",
                    "--task",
                    "rrc",
                    "--model",
                    "oracle",
                    "--episodes",
                    "2",
                    "--seed",
                    str(seed),
                    "--population",
                    "64",
                    "--json",
                    str(out),
                ]
            )
            == 0
        )
        runs.append(out)
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "success rate" in line and "95% CI" in line and "ms per planning step" in line
    res = json.loads(runs[0].read_text())
    assert res["success_rate"] == 1.0 and len(res["episodes"]) == 2
    prefix = tmp_path / "table"
    assert main(["-q", "table", *map(str, runs), "--out", str(prefix), "--plot"]) == 0
    md = (tmp_path / "table.md").read_text()
    assert "| rrc | oracle | icem | 1.00 ± 0.00 |" in md and "2 x 2" in md
    assert (tmp_path / "table.csv").read_text().startswith("task,model,planner,seeds")
    assert (tmp_path / "table.png").stat().st_size > 1000


@pytest.mark.parametrize(
    "argv,msg",
    [
        (["plan", "--task", "rrc", "--model", "oracle", "--horizon", "1"], "horizon must be >= 2"),
        (["plan", "--task", "rrc", "--model", "oracle", "--population", "4"], "population (4)"),
        (["plan", "--task", "rrc", "--model", "nope.pt"], "does not exist"),
        (["generate", "--task", "shepherd", "--dataset", "time", "--out", "x"], "got 'time'"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv, msg, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert msg in err[-1] and "Traceback" not in "\n".join(err)


@pytest.mark.parametrize(
    "argv",
    [
        ["plan", "--task", "chess", "--model", "oracle"],
        ["plan", "--task", "rrc", "--model", "oracle", "--planner", "mppi"],
        ["plan", "--task", "rrc", "--model", "oracle", "--episodes", "0"],
        ["generate", "--task", "rrc", "--out", "x", "--sizes", "10,10"],
    ],
)
def test_argparse_rejects_bad_choices(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err


def test_table_refuses_foreign_json(tmp_path, capsys):
    bad = tmp_path / "x.json"
    bad.write_text("{}")
    assert main(["table", str(bad), "--out", str(tmp_path / "t")]) == 2
    assert "not a `gatelord plan` results file" in capsys.readouterr().err


def test_train_evaluate_plan_with_a_checkpoint(tmp_path, capsys):
    for policy in ("time", "random"):
        assert (
            main(
                [
                    "-q",
                    "generate",
                    "--task",
                    "rrc",
                    "--dataset",
                    policy,
                    "--out",
                    str(tmp_path / policy),
                    "--sizes",
                    "64,32,32",
                ]
            )
            == 0
        )
    ckpt = tmp_path / "run" / "model.pt"
    assert (
        main(
            [
                "-q",
                "train",
                "--task",
                "rrc",
                "--model",
                "gatelord",
                "--data",
                str(tmp_path / "time"),
                "--gen-data",
                str(tmp_path / "random"),
                "--epochs",
                "2",
                "--out",
                str(ckpt),
            ]
        )
        == 0
    )
    assert ckpt.exists() and (tmp_path / "run" / "metrics.jsonl").exists()
    out_json = tmp_path / "eval.json"
    assert (
        main(
            [
                "-q",
                "evaluate",
                "--model",
                str(ckpt),
                "--data",
                str(tmp_path / "time"),
                "--gen-data",
                str(tmp_path / "random"),
                "--json",
                str(out_json),
                "--plots",
                str(tmp_path / "plots"),
            ]
        )
        == 0
    )
    scores = json.loads(out_json.read_text())
    assert set(scores["splits"]) == {"test", "generalization"}
    assert 0 < scores["splits"]["test"]["mse"] < 1
    assert scores["splits"]["test"]["gates"]["table"]["hits"] is not None
    assert (tmp_path / "plots" / "latents.png").stat().st_size > 1000
    assert (tmp_path / "plots" / "training.png").stat().st_size > 1000
    printed = capsys.readouterr().out
    assert "rrc gatelord test: MSE" in printed and "hits" in printed
    res_path = tmp_path / "plan.json"
    rrd = tmp_path / "ep.rrd"
    assert (
        main(
            [
                "-q",
                "plan",
                "--task",
                "rrc",
                "--model",
                str(ckpt),
                "--episodes",
                "1",
                "--population",
                "32",
                "--horizon",
                "10",
                "--json",
                str(res_path),
                "--rerun",
                str(rrd),
            ]
        )
        == 0
    )
    res = json.loads(res_path.read_text())
    assert res["model"] == "gatelord" and len(res["checkpoint_sha256"]) == 64
    from tests.jobs.test_planning import read_rrd

    ents = read_rrd(rrd)
    assert "/episode_000/model/gates_open" in ents and "/episode_000/model/latent/h0" in ents
    # a checkpoint for the other task is refused, naming both tasks
    assert main(["plan", "--task", "shepherd", "--model", str(ckpt), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "'rrc'" in err and "'shepherd'" in err
