"""The sweep presets in sweeps/: each expands to the grid its header describes (no training).

Every ``sweeps/*.toml`` is read with :func:`load_sweep_file` and expanded with
:func:`expand_grid` against tiny datasets at the presets' relative paths (``data/rrc-time``,
``data/rrc-random``, ``data/shepherd``, ``data/shepherd-colored``, ``data/fetch-grasp``,
``data/fetch-grasp-later``, ``data/fetch-diverse``, ``data/billiard`` under a temporary working
directory), so a
preset whose keys, values, datasets or cell counts rot fails here.
"""

import tomllib
from pathlib import Path

import pytest

import environments.billiard_data as bd
import environments.fetch_data as fd
from environments.datasets import GenerateConfig, generate_dataset
from jobs.grid import expand_grid, load_sweep_file, setting_keys
from jobs.rl_sweep import rl_setting_keys
from tests.environments.test_fetch_data import config as fetch_data_config

SWEEPS = Path(__file__).resolve().parents[2] / "sweeps"
SEEDS = (0, 1, 2)
RRC_MODELS = ("gatelord", "lstm", "gru", "elman")
MINIGRID = ("MiniGrid-DoorKey-8x8-v0", "MiniGrid-RedBlueDoors-8x8-v0",
            "MiniGrid-SimpleCrossingS9N3-v0", "MiniGrid-LavaCrossingS9N2-v0",
            "MiniGrid-KeyCorridorS3R3-v0", "MiniGrid-MemoryS13Random-v0")  # B.7

# preset -> (cells, {(task, model, variant), ...} per seed, seeds)
EXPECTED = {
    "smoke": (4, {("rrc", m, "base") for m in ("gatelord", "gru")}, (0, 1)),
    "tables23": (12, {("rrc", m, "base") for m in RRC_MODELS}, SEEDS),
    "d3": (
        12,
        {("rrc", "gatelord", "base")} | {("rrc", m, "lr1e-3") for m in RRC_MODELS[1:]},
        SEEDS,
    ),
    "d4": (12, {("rrc", m, "base") for m in RRC_MODELS}, SEEDS),
    "d6": (15, {("rrc", m, "base") for m in (*RRC_MODELS, "crnn")}, SEEDS),
    "billiard": (
        33,
        {("billiard", m, v) for m in RRC_MODELS for v in ("base", "teacher")}
        | {("billiard", "gatelord", v) for v in ("lambda0", "lambda1e-2", "lambda1e-1")},
        SEEDS,
    ),
    "c1-gate-type": (
        12,
        {("billiard", "gatelord", v)
         for v in ("base", "sigmoid", "heaviside", "heaviside-lambda0")},
        SEEDS,
    ),
    "c2-gate-noise": (
        9,
        {("billiard", "gatelord", v) for v in ("sigma0", "sigma0.1", "sigma0.5")},
        SEEDS,
    ),
    "c3-no-init": (
        24, {("billiard", m, v) for m in RRC_MODELS for v in ("base", "no-init")}, SEEDS
    ),
    "c4-output-gate": (6, {("rrc", "gatelord", v) for v in ("base", "p-only")}, SEEDS),
    "c5-penalty": (
        9,
        {("rrc", "gatelord", v) for v in ("base", "sigmoid-l1", "sigmoid-l2")},
        SEEDS,
    ),
    "planning": (
        39,
        {("rrc", m, v) for m in RRC_MODELS for v in ("base", "short")}
        | {("rrc", "gatelord", "paper")}
        | {("shepherd", m, "plan") for m in RRC_MODELS},
        SEEDS,
    ),
    "fetch-d7": (12, {("fetch", m, "base") for m in RRC_MODELS}, SEEDS),
    "fetch-d8": (
        6,
        {("fetch", m, "base") for m in RRC_MODELS}
        | {("fetch", "gatelord", v) for v in ("lambda0", "lambda1e-3")},
        (0,),
    ),
    "minigrid": (
        170,
        {(env, m, "base") for env in MINIGRID for m in ("lstm", "gatelord")}
        | {("MiniGrid-KeyCorridorS3R3-v0", "lstm", "lr5e-4")}
        | {(env, m, "eps1e-8") for env in ("MiniGrid-DoorKey-8x8-v0", "MiniGrid-MemoryS13Random-v0")
           for m in ("lstm", "gatelord")},
        tuple(range(10)),
    ),
}


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    """A working directory with tiny versions of the four datasets the presets name."""
    root = tmp_path_factory.mktemp("presets")
    configs = {
        "rrc-time": GenerateConfig(task="rrc", policy="time", sizes=(8, 4, 4), seed=0),
        "rrc-random": GenerateConfig(task="rrc", policy="random", sizes=(8, 4, 4), seed=1),
        "shepherd": GenerateConfig(task="shepherd", sizes=(8, 4, 4), seed=2, chunk=64),
        "shepherd-colored": GenerateConfig(
            task="shepherd", sizes=(8, 4, 4), seed=3, chunk=64, action_beta=3.0
        ),
    }
    for name, config in configs.items():
        generate_dataset(config, root / "data" / name)
    for name in ("grasp", "grasp-later", "diverse"):
        fd.generate_fetch_dataset(fetch_data_config(name, sizes=(2, 1, 1)),
                                  root / "data" / f"fetch-{name}")
    bd.generate_billiard_dataset(bd.BilliardDataConfig(sizes=(4, 4, 4), seed=0),
                                 root / "data" / "billiard")
    return root


@pytest.fixture
def expand(data_root, monkeypatch):
    """``expand(name)`` -> the preset's cells, relative paths read from ``data_root``."""
    monkeypatch.chdir(data_root)
    cache = {}

    def run(name):
        if name not in cache:
            cache[name] = expand_grid(load_sweep_file(SWEEPS / f"{name}.toml"))
        return cache[name]

    return run


def _by_variant(cells):
    out = {}
    for cell in cells:
        out.setdefault(cell.variant, []).append(cell)
    return out


def _policy(cell, which="data"):
    ident = cell.data_id if which == "data" else cell.gen_id
    return (
        None if ident is None else (ident["task"], ident["policy"], ident["config"]["action_beta"])
    )


def test_every_preset_in_sweeps_is_checked_here():
    assert sorted(p.stem for p in SWEEPS.glob("*.toml")) == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_preset_expands_to_its_grid(name, expand):
    count, combos, seeds = EXPECTED[name]
    cells = expand(name)
    assert len(cells) == count
    assert {(c.task, c.model, c.variant) for c in cells} == combos
    for seed in seeds:
        assert {(c.task, c.model, c.variant) for c in cells if c.seed == seed} == combos
    assert sorted({c.seed for c in cells}) == list(seeds)
    assert len({c.name for c in cells}) == count


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_preset_uses_only_known_keys_and_documents_itself(name):
    path = SWEEPS / f"{name}.toml"
    doc = tomllib.loads(path.read_text())
    known = rl_setting_keys() if "envs" in doc["grid"] else setting_keys()
    tables = [doc.get("settings", {}), *doc.get("variants", {}).values()]
    used = {k.replace("-", "_") for t in tables for k in t} - {"tasks", "envs", "models"}
    assert used <= set(known), sorted(used - set(known))
    assert doc["grid"]["out"] == f"runs/sweeps/{name}"  # one sweep folder per preset
    header = path.read_text().split("\n[")[0]
    assert f"gatelord sweep --config sweeps/{name}.toml" in header
    assert f"gatelord table runs/sweeps/{name}" in header
    if name != "smoke":
        assert "Seeds:" in header and "Schedule" in header and "Cost" in header
        assert "--seeds 0-19" in header or "--seeds 0-9" in header  # the supplement's count


def test_rrc_presets_train_with_the_gap_schedule(expand):
    for name in ("tables23", "d3", "d4", "d6", "c4-output-gate", "c5-penalty"):
        for cell in expand(name):
            train = cell.train_config()
            assert train.schedule == "gap" and train.epochs == 3000, (name, cell.name)
            assert train.ss_decay == 0.998 and train.p_min == 0.02 and train.eval_every == 50
            assert cell.plan_episodes == 0


def test_tables23_d3_d6_data_and_learning_rates(expand):
    for name in ("tables23", "d3", "d6", "c5-penalty"):
        for cell in expand(name):
            assert _policy(cell) == ("rrc", "time", 0.0), (name, cell.name)
            assert _policy(cell, "gen") == ("rrc", "random", 0.0), (name, cell.name)
    assert {c.train_config().lr for c in expand("tables23")} == {0.005}  # Table 1, Sec. 6.2
    lrs = {(c.model, c.train_config().lr) for c in expand("d3")}  # Table 1, D.3
    assert lrs == {("gatelord", 0.005), ("lstm", 0.001), ("gru", 0.001), ("elman", 0.001)}
    lrs = {(c.model, c.train_config().lr) for c in expand("d6")}  # D.6: the CRNN's 0.001
    assert lrs == {("crnn", 0.001), *((m, 0.005) for m in RRC_MODELS)}
    for cell in expand("d6"):  # D.6: 3 clock modules with periods 1, 4, 8
        if cell.model == "crnn":
            assert cell.model_config().crnn_periods == (1, 4, 8)


def test_d4_and_c4_train_and_test_on_d_random(expand):
    for name in ("d4", "c4-output-gate"):
        for cell in expand(name):
            assert _policy(cell) == ("rrc", "random", 0.0) and cell.gen_data is None
            assert cell.train_config().gate_lambda == 0.001
    gates = {c.variant: c.model_config().output_gate for c in expand("c4-output-gate")}
    assert gates == {"base": True, "p-only": False}


def test_c1_has_the_three_gate_types(expand):
    seen = {
        (c.variant, c.model_config().gate, c.train_config().gate_lambda)
        for c in expand("c1-gate-type")
    }
    assert seen == {
        ("base", "retanh", 0.001),
        ("sigmoid", "sigmoid", 0.0),
        ("heaviside", "heaviside", 0.001),
        ("heaviside-lambda0", "heaviside", 0.0),
    }
    assert {g for _, g, _ in seen} == {"retanh", "sigmoid", "heaviside"}


def test_c2_gate_noise_at_lambda_0_01(expand):
    cells = expand("c2-gate-noise")
    noise = {c.variant: c.model_config().gate_noise_std for c in cells}
    assert noise == {"sigma0": 0.0, "sigma0.1": 0.1, "sigma0.5": 0.5}
    assert {c.train_config().gate_lambda for c in cells} == {0.01}
    assert {c.model_config().gate for c in cells} == {"retanh"}


def test_billiard_presets_train_as_b2_with_the_short_schedule(expand):
    for name in ("billiard", "c1-gate-type", "c2-gate-noise", "c3-no-init"):
        for cell in expand(name):
            train, model = cell.train_config(), cell.model_config()
            assert cell.data_id["task"] == "billiard" and cell.gen_data is None, (name, cell.name)
            assert train.schedule == "short" and train.epochs == 300 and cell.plan_episodes == 0
            sizes = (model.obs_dim, model.act_dim, model.latent_dim, model.num_layers)
            assert sizes == (2, 0, 8, 3)
            teacher = cell.variant == "teacher"
            assert train.p_min == (1.0 if teacher else 0.0), (name, cell.name)
            if not teacher:  # p reaches 0.998 ** 2000 at 40% of the 300 epochs
                assert abs(train.teacher_prob(120) - 0.998**2000) < 1e-9
    lrs = {(c.model, c.variant, c.train_config().lr) for c in expand("billiard")
           if c.variant in ("base", "teacher")}  # Table 1, Billiard Ball
    assert lrs == {(m, "base", 0.0005) for m in RRC_MODELS} | {
        ("gatelord", "teacher", 0.001), ("lstm", "teacher", 0.001), ("gru", "teacher", 0.001),
        ("elman", "teacher", 0.00005)}
    lambdas = {c.variant: c.train_config().gate_lambda for c in expand("billiard")
               if c.model == "gatelord"}
    assert lambdas == {"base": 0.001, "teacher": 0.001, "lambda0": 0.0, "lambda1e-2": 0.01,
                       "lambda1e-1": 0.1}


def test_c3_drops_f_init_for_every_model(expand):
    for variant, cells in _by_variant(expand("c3-no-init")).items():
        assert {c.model for c in cells} == set(RRC_MODELS)
        assert {c.model_config().use_init for c in cells} == {variant == "base"}


def test_c5_l1_l2_penalties_with_sigmoid_gates(expand):
    cells = expand("c5-penalty")
    seen = {(c.variant, c.model_config().gate, c.model_config().gate_penalty) for c in cells}
    assert seen == {
        ("base", "retanh", "l0"),
        ("sigmoid-l1", "sigmoid", "l1"),
        ("sigmoid-l2", "sigmoid", "l2"),
    }
    assert {c.train_config().gate_lambda for c in cells} == {0.001}


def test_planning_uses_the_bundled_schedules_and_plans(expand):
    cells = expand("planning")
    schedules = {(c.task, c.variant): c.train_config().schedule for c in cells}
    assert schedules == {("rrc", "base"): "gap", ("rrc", "short"): "short",
                         ("rrc", "paper"): "paper", ("shepherd", "plan"): "plan"}  # fmt: skip
    epochs = {c.variant: c.train_config().epochs for c in cells}
    assert epochs == {"base": 3000, "short": 300, "paper": 5000, "plan": 2500}
    for cell in cells:
        options = cell.plan_options()
        assert options["episodes"] == 50 and options["planner"] == "icem"
        assert options["seed"] == cell.seed and options["population"] is None  # task defaults
        if cell.task == "rrc":
            assert _policy(cell) == ("rrc", "time", 0.0)
            assert _policy(cell, "gen") == ("rrc", "random", 0.0)
        else:
            assert _policy(cell) == ("shepherd", "released", 3.0)  # data/shepherd-colored
            assert _policy(cell, "gen") == ("shepherd", "released", 0.0)  # data/shepherd


def test_shared_cells_have_the_same_hashes(expand):
    """The cells the headers say can be copied between sweep folders are the same cells."""

    def hashes(name, model=None, variant="base"):
        return {
            (c.model, c.seed): c.hashes()["cell"]
            for c in expand(name)
            if c.variant == variant and (model is None or c.model == model)
        }

    gatelord = hashes("tables23", "gatelord")
    assert len(gatelord) == 3
    for name in ("d3", "c5-penalty"):
        assert hashes(name, "gatelord") == gatelord, name
    table3 = hashes("tables23")  # D.6 is Table 3 with the CRNN row: the other 12 are copied
    assert len(table3) == 12
    assert {k: v for k, v in hashes("d6").items() if k[0] != "crnn"} == table3
    trained = {  # planning's RRC `base` cells: the Tables 2-3 trainings, plus a plan stage
        (c.model, c.seed): c.hashes()["train"] for c in expand("planning") if c.variant == "base"
    }
    assert trained == {(c.model, c.seed): c.hashes()["train"] for c in expand("tables23")}
    assert hashes("c4-output-gate", "gatelord") == hashes("d4", "gatelord")
    assert len(hashes("d4", "gatelord")) == 3
    billiard = hashes("billiard")  # Billiard: C.1 and C.3 share the base cells, C.2 sigma 0.1
    assert len(billiard) == 12
    assert hashes("c1-gate-type", "gatelord") == hashes("billiard", "gatelord")
    assert hashes("c3-no-init") == billiard
    assert hashes("c2-gate-noise", variant="sigma0.1") == hashes("billiard", variant="lambda1e-2")


def test_fetch_presets_d7_d8(expand):
    for cell in expand("fetch-d7"):  # D.7: one-layer cells, filtered-data rate, 1000 epochs
        assert cell.dataset == "grasp" and cell.gen_id["dataset"] == "grasp-later"
        assert cell.model_config().num_layers == 1 and cell.model_config().latent_dim == 16
        train = cell.train_config()
        assert (train.lr, train.gate_lambda, train.epochs, train.p_min) == (0.005, 1e-4, 1000, 0.05)
        assert cell.stage_settings()["evaluate"]["event"] == "grasped"
    seen = set()
    for cell in expand("fetch-d8"):  # D.8: 3 layers, full-data rate, lambda 0 / 1e-4 / 1e-3
        assert cell.dataset == "diverse" and cell.gen_data is None
        assert cell.model_config().num_layers == 3
        train = cell.train_config()
        assert (train.lr, train.epochs) == (0.001, 300)
        seen.add((cell.model, cell.variant, train.gate_lambda))
    assert {(v, lam) for m, v, lam in seen if m == "gatelord"} == {
        ("base", 1e-4), ("lambda0", 0.0), ("lambda1e-3", 1e-3)}


def test_minigrid_budgets_zero_shot_and_the_tuned_lstm(expand):
    cells = expand("minigrid")
    frames = {c.env: c.ppo_config().frames for c in cells}
    assert set(frames) == set(MINIGRID) and all(2e6 <= f <= 5e6 for f in frames.values())
    assert frames["MiniGrid-DoorKey-8x8-v0"] == 4e6  # measured: success 0.9 at 2.2-3.3M
    eps = {(c.env, c.model) for c in cells if c.variant == "eps1e-8"}
    assert eps == {(e, m) for e in ("MiniGrid-DoorKey-8x8-v0", "MiniGrid-MemoryS13Random-v0")
                   for m in ("lstm", "gatelord")}
    for cell in cells:
        config = cell.ppo_config()
        assert (config.env_id, config.cell, config.seed) == (cell.env, cell.model, cell.seed)
        assert config.lr == (0.0005 if cell.variant == "lr5e-4" else 0.001)  # B.6, D.9
        assert config.adam_eps == (1e-8 if cell.variant == "eps1e-8" else 1e-4)
        assert (config.num_envs, config.recurrence, config.max_grad_norm) == (16, 32, 0.1)
        zero_shot = {"MiniGrid-DoorKey-8x8-v0": ["MiniGrid-DoorKey-16x16-v0"],  # D.10
                     "MiniGrid-MemoryS13Random-v0": ["MiniGrid-MemoryS17Random-v0"]}
        options = cell.eval_options()
        assert options["envs"] == [cell.env, *zero_shot.get(cell.env, [])]
        assert options["episodes"] == 100
