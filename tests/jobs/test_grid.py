"""Grid expansion from the command line and from TOML files; errors that name the bad input."""

import pytest

from jobs.grid import SweepError, expand_grid, load_sweep_file, parse_seeds
from tests.jobs.helpers import spec_of


def _toml(tmp_path, text, name="grid.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_cli_grid_expands_tasks_models_seeds_seed_major(rrc_data):
    spec = spec_of([
        "--tasks", "rrc", "--models", "gatelord,gru", "--seeds", "0,1",
        "--data", str(rrc_data["time"]), "--gen-data", str(rrc_data["random"]),
        "--out", "x", "--epochs", "3", "--plan-episodes", "2", "--set", "lr=0.01",
    ])  # fmt: skip
    cells = expand_grid(spec)
    assert [c.name for c in cells] == [
        "rrc-gatelord-base-s0", "rrc-gru-base-s0", "rrc-gatelord-base-s1", "rrc-gru-base-s1",
    ]  # fmt: skip
    cell = cells[0]
    assert cell.data == str(rrc_data["time"].resolve())
    assert cell.gen_data == str(rrc_data["random"].resolve())
    assert cell.train_config().epochs == 3 and cell.train_config().lr == 0.01
    assert cell.train_config().seed == 0 and cells[2].train_config().seed == 1
    assert cell.plan_options()["episodes"] == 2 and cell.plan_options()["label"] == "gatelord"
    hashes = {c.name: c.hashes() for c in cells}
    assert len({h["cell"] for h in hashes.values()}) == 4  # seeds and models differ


def test_hash_covers_resolved_settings_not_spelling(rrc_data):
    base = ["--tasks", "rrc", "--models", "gatelord", "--seeds", "0", "--data",
            str(rrc_data["time"])]  # fmt: skip
    plain = expand_grid(spec_of(base))[0]
    spelled = expand_grid(spec_of([*base, "--set", "epochs=300", "--schedule", "short"]))[0]
    assert plain.hashes() == spelled.hashes()  # 300 is the short schedule's default
    other = expand_grid(spec_of([*base, "--set", "gate-lambda=0.01"]))[0]
    assert other.hashes()["train"] != plain.hashes()["train"]
    planned = expand_grid(spec_of([*base, "--plan-episodes", "3"]))[0]
    assert planned.hashes()["train"] == plain.hashes()["train"]  # planning: only its stage
    assert planned.hashes()["evaluate"] == plain.hashes()["evaluate"]
    assert plain.hashes()["plan"] is None and planned.hashes()["plan"] is not None


def test_toml_grid_with_variants_restrictions_and_cli_precedence(tmp_path, rrc_data):
    path = _toml(
        tmp_path,
        f"""
[grid]
tasks = ["rrc"]
models = ["gatelord", "gru"]
seeds = "0-2"
out = "{tmp_path / "out"}"

[data]
rrc = "{rrc_data["time"]}"

[gen_data]
rrc = "{rrc_data["random"]}"

[settings]
epochs = 5
gate_lambda = 0.01

[variants.base]

[variants.sigmoid-l1]
models = ["gatelord"]
gate = "sigmoid"
gate_penalty = "l1"
epochs = 7

[variants.no-init]
no_init = true
no_output_gate = true
gate_noise = 0
gen_data = ""
""",
    )
    spec = load_sweep_file(path)
    cells = expand_grid(spec)
    names = [c.name for c in cells if c.seed == 0]
    assert names == [
        "rrc-gatelord-base-s0", "rrc-gru-base-s0", "rrc-gatelord-sigmoid-l1-s0",
        "rrc-gatelord-no-init-s0", "rrc-gru-no-init-s0",
    ]  # fmt: skip
    assert len(cells) == 3 * 5
    by_name = {c.name: c for c in cells}
    sig = by_name["rrc-gatelord-sigmoid-l1-s0"]
    assert sig.model_config().gate == "sigmoid" and sig.model_config().gate_penalty == "l1"
    assert sig.train_config().epochs == 7 and sig.train_config().gate_lambda == 0.01
    assert sig.label == "gatelord-sigmoid-l1"
    no_init = by_name["rrc-gru-no-init-s1"].model_config()
    assert (no_init.use_init, no_init.output_gate, no_init.gate_noise_std) == (False, False, 0.0)
    assert by_name["rrc-gru-no-init-s1"].gen_data is None
    assert by_name["rrc-gru-base-s1"].train_config().epochs == 5

    # the command line wins over [settings] and the variants; --variants selects some
    args = ["--config", str(path), "--seeds", "4", "--epochs", "2", "--variants", "sigmoid-l1"]
    cells = expand_grid(spec_of(args))
    assert [c.name for c in cells] == ["rrc-gatelord-sigmoid-l1-s4"]
    assert cells[0].train_config().epochs == 2
    with pytest.raises(SweepError, match=r"--variants: unknown 'nope'.*base, sigmoid-l1, no-init"):
        spec_of(["--config", str(path), "--variants", "nope"])


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[settings]\nlamda = 1\n", r"\[settings\]: unknown setting 'lamda'"),
        (
            "[variants.a]\ngate_lamda = 1\n",
            r"\[variants\.a\]: unknown setting 'gate_lamda' "
            r"\(did you mean 'gate_lambda'\?\)",
        ),
        ("[grid]\nmodel = ['gru']\n", r"\[grid\]: unknown key 'model' \(did you mean 'models'"),
        ("[gird]\n", r"unknown key 'gird' \(did you mean 'grid'"),
        ("[run]\nworker = 2\n", r"\[run\]: unknown key 'worker'"),
        ("[variants.a]\nno_init = 1\n", r"\[variants\.a\]: no_init must be true or false"),
        ("[variants.'a b']\n", r"variant name must be letters"),
        ("[settings]\nplan_episodes = -1\n", r"plan_episodes must be >= 0"),
        ("[grid]\nseeds = '3-1'\n", r"empty seed range"),
        ("grid = [\n", r"not valid TOML"),
    ],
)
def test_bad_toml_names_the_file_table_and_key(tmp_path, text, match):
    path = _toml(tmp_path, text)
    with pytest.raises(SweepError, match=match) as info:
        load_sweep_file(path)
    assert str(path) in str(info.value)


def test_unknown_task_or_model_lists_the_choices(rrc_data):
    base = ["--seeds", "0", "--data", str(rrc_data["time"])]
    with pytest.raises(
        SweepError,
        match=r"unknown model type 'transformer'; choose from "
        r"gatelord, lstm, gru, elman, crnn",
    ):
        expand_grid(spec_of([*base, "--tasks", "rrc", "--models", "gru,transformer"]))
    with pytest.raises(SweepError,
                       match=r"unknown task 'pong'; choose from rrc, shepherd, fetch, billiard"):
        expand_grid(spec_of([*base, "--tasks", "pong", "--models", "gru"]))
    with pytest.raises(SweepError, match=r"dataset .* is for task 'rrc', not 'fetch'"):
        expand_grid(spec_of([*base, "--tasks", "fetch", "--models", "gru"]))
    with pytest.raises(SweepError, match=r"no model type given"):
        expand_grid(spec_of([*base, "--tasks", "rrc"]))


def test_bad_values_and_data_fail_before_running(tmp_path, rrc_data):
    base = ["--tasks", "rrc", "--models", "gatelord", "--seeds", "0"]
    data = ["--data", str(rrc_data["time"])]
    with pytest.raises(SweepError, match=r"variant 'base' \(rrc/gatelord\): .*lr must be > 0"):
        expand_grid(spec_of([*base, *data, "--set", "lr=-1"]))
    with pytest.raises(SweepError, match=r"gate must be one of"):
        expand_grid(spec_of([*base, *data, "--set", "gate=relu"]))
    with pytest.raises(SweepError, match=r"schedule 'plan' is defined for \['shepherd'\]"):
        expand_grid(spec_of([*base, *data, "--schedule", "plan"]))
    with pytest.raises(SweepError, match=r"unknown setting 'nope'"):
        expand_grid(spec_of([*base, *data, "--set", "nope=1"]))
    with pytest.raises(SweepError, match=r"no dataset for task 'rrc'"):
        expand_grid(spec_of(base))
    with pytest.raises(SweepError, match=r"meta.json is missing.*gatelord generate --task rrc"):
        expand_grid(spec_of([*base, "--data", str(tmp_path)]))
    with pytest.raises(SweepError, match=r"unknown planner 'mppi'"):
        expand_grid(spec_of([*base, *data, "--plan-episodes", "1", "--set", "planner='mppi'"]))
    with pytest.raises(SweepError, match=r"--data 'pong=x': unknown task 'pong'"):
        spec_of([*base, "--data", "pong=x"])


def test_per_task_data_and_seed_syntax(rrc_data):
    spec = spec_of([
        "--tasks", "rrc", "--models", "gru", "--seeds", "0-2,7",
        "--data", f"rrc={rrc_data['time']}",
    ])  # fmt: skip
    cells = expand_grid(spec)
    assert [c.seed for c in cells] == [0, 1, 2, 7]
    assert parse_seeds([3, 1]) == (3, 1)
    with pytest.raises(SweepError, match="seeds listed twice"):
        parse_seeds("1,1")
    with pytest.raises(SweepError, match="expected seeds like"):
        parse_seeds("a")
