import logging
import math

import pytest
import torch

from planner import (
    CEM,
    ICEM,
    OPTIMIZERS,
    CEMConfig,
    ICEMConfig,
    RandomActions,
    RandomActionsConfig,
    RandomShooting,
    RandomShootingConfig,
    make_optimizer,
)

LOW = torch.tensor([-1.0, -2.0])
HIGH = torch.tensor([2.0, 1.0])
TARGET = torch.tensor([1.6, 0.4])  # inside the bounds, far from their centre (0.5, -0.5)


def quadratic(target):
    def cost(seqs):
        return ((seqs - target) ** 2).sum(dim=(1, 2))

    return cost


class Recorder:
    """Cost function that records every population it is asked to score."""

    def __init__(self, cost):
        self.cost = cost
        self.calls = []

    def __call__(self, seqs):
        self.calls.append(seqs.clone())
        return self.cost(seqs)


def build(kind, horizon=6, seed=0, low=LOW, high=HIGH, **fields):
    """make_optimizer, dropping sample-count fields the random agent does not have."""
    if kind == "random":
        fields = {k: v for k, v in fields.items() if k not in ("num_samples", "num_elites")}
    return make_optimizer(
        kind,
        horizon=horizon,
        action_low=low,
        action_high=high,
        generator=torch.Generator().manual_seed(seed),
        **fields,
    )


# ----------------------------------------------------------------------- (a) known minimiser


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_icem_white_noise_reaches_quadratic_minimiser(seed):
    opt = build("icem", seed=seed, num_iterations=10, noise_beta=0.0)
    res = opt.plan(quadratic(TARGET))
    assert torch.allclose(res.best_seq, TARGET.expand(6, 2), atol=0.3)
    assert res.best_cost < 0.25  # the bounds' centre costs 12.1


@pytest.mark.parametrize("backend", ["colorednoise", "torch"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_icem_default_noise_reaches_quadratic_minimiser(seed, backend):
    opt = build("icem", seed=seed, num_iterations=6, noise_backend=backend)
    res = opt.plan(quadratic(TARGET))
    assert torch.allclose(res.action, TARGET, atol=0.25)
    assert res.best_cost < 0.3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cem_reaches_quadratic_minimiser(seed):
    opt = build("cem", seed=seed, num_iterations=10)
    res = opt.plan(quadratic(TARGET))
    assert torch.allclose(res.best_seq, TARGET.expand(6, 2), atol=0.25)
    assert torch.allclose(res.mean, TARGET.expand(6, 2), atol=0.2)
    assert res.best_cost < 0.1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_shooting_gets_close_loosely(seed):
    opt = build("random_shooting", seed=seed, num_samples=1024)
    res = opt.plan(quadratic(TARGET))
    assert res.best_cost < 8.0  # a uniform sequence costs about 21 on average
    assert torch.allclose(res.action, TARGET, atol=1.5)


def test_icem_warm_start_keeps_a_good_plan():
    opt = build("icem", num_iterations=6)
    cost = quadratic(TARGET)
    for _ in range(6):
        res = opt.plan(cost)
    assert torch.allclose(res.action, TARGET, atol=0.3)


# ------------------------------------------------------ (d) elites kept and shifted, population


def test_previous_step_elites_are_shifted_into_first_iteration():
    cfg = dict(num_samples=32, num_elites=10, keep_elites_fraction=0.3)
    opt = build("icem", horizon=5, **cfg)
    first = opt.plan(quadratic(TARGET))
    rec = Recorder(quadratic(TARGET))
    opt.plan(rec)
    population = rec.calls[0]
    assert population.shape[0] == 32 + 3
    for elite in first.elites[:3]:
        hits = (population[:, :-1] == elite[1:]).all(dim=(1, 2))
        assert hits.sum() == 1, "shifted elite missing from the first iteration"
        last = population[hits][0, -1]
        assert (last >= LOW).all() and (last <= HIGH).all()
    # the 4th elite is not kept
    assert not (population[:, :-1] == first.elites[3, 1:]).all(dim=(1, 2)).any()


def test_iteration_elites_are_kept_for_the_next_iteration():
    opt = build("icem", horizon=5, num_samples=40, num_elites=10, num_iterations=3)
    rec = Recorder(quadratic(TARGET))
    opt.plan(rec)
    for prev, nxt in zip(rec.calls[:-1], rec.calls[1:], strict=True):
        best3 = prev[torch.argsort(quadratic(TARGET)(prev))[:3]]
        for elite in best3:
            assert (nxt == elite).all(dim=(1, 2)).any()


def test_population_sizes_and_num_evaluated():
    cfg = ICEMConfig(horizon=5)
    assert cfg.population_sizes == (256, 204, 163)
    assert cfg.num_kept_elites == 3
    opt = ICEM(cfg, LOW, HIGH, torch.Generator().manual_seed(0))
    rec = Recorder(quadratic(TARGET))
    res = opt.plan(rec)
    assert [c.shape[0] for c in rec.calls] == [256, 204 + 3, 163 + 3 + 1]
    assert res.num_evaluated == 256 + 207 + 167
    rec.calls.clear()
    res = opt.plan(rec)
    assert [c.shape[0] for c in rec.calls] == [256 + 3, 207, 167]
    assert ICEMConfig(horizon=5, num_samples=30, num_elites=10).population_sizes == (30, 24, 20)


def test_mean_is_shifted_between_steps():
    opt = build("icem", horizon=5)
    first = opt.plan(quadratic(TARGET))
    rec = Recorder(quadratic(TARGET))
    opt.plan(rec)
    # with a fresh generator, the first population is mean + noise: recover the shifted mean
    # as the per-step average of the fresh samples (256 of them, std 0.5 * half-width)
    fresh = rec.calls[0][:256]
    expected = torch.cat([first.mean[1:], ((LOW + HIGH) / 2)[None]])
    assert torch.allclose(fresh.mean(dim=0), expected, atol=0.15)


def test_reset_forgets_the_warm_start():
    opt = build("icem", horizon=5, num_samples=32)
    opt.plan(quadratic(TARGET))
    opt.reset()
    rec = Recorder(quadratic(TARGET))
    opt.plan(rec)
    assert rec.calls[0].shape[0] == 32  # no shifted elites after reset


# ------------------------------------------------------------------ (k) mean in last iteration


def test_mean_is_a_candidate_in_the_last_iteration():
    low, high = -torch.ones(3), torch.ones(3)
    zero_cost = quadratic(torch.zeros(3))  # the initial mean (bounds' centre) is optimal
    with_mean = build("icem", horizon=4, low=low, high=high, num_iterations=1)
    res = with_mean.plan(zero_cost)
    assert res.best_cost == 0.0
    assert torch.equal(res.best_seq, torch.zeros(4, 3))
    without = build(
        "icem", horizon=4, low=low, high=high, num_iterations=1, add_mean_last_iter=False
    )
    assert without.plan(zero_cost).best_cost > 0.0


# --------------------------------------------------------------------- (e) NaN / inf never win


@pytest.mark.parametrize("bad", [float("nan"), float("-inf"), float("inf")])
@pytest.mark.parametrize("kind", ["icem", "cem", "random_shooting"])
def test_non_finite_costs_never_win(kind, bad):
    true_cost = quadratic(TARGET)
    threshold = 6.0

    def cost(seqs):
        c = true_cost(seqs)
        return torch.where(c < threshold, torch.full_like(c, bad), c)  # best-looking -> bad

    opt = build(kind, num_samples=64)
    for _ in range(2):
        res = opt.plan(cost)
        assert math.isfinite(res.best_cost)
        assert res.best_cost >= threshold
        assert res.best_cost == pytest.approx(float(true_cost(res.best_seq[None])[0]))
        assert torch.isfinite(res.elite_costs).all()
        assert (true_cost(res.elites) >= threshold).all()


def test_all_nan_costs_return_the_mean_and_warn(caplog):
    opt = build("icem", num_samples=32)
    with caplog.at_level(logging.WARNING, logger="planner"):
        res = opt.plan(lambda seqs: torch.full((seqs.shape[0],), float("nan")))
    assert res.best_cost == float("inf")
    assert (res.action >= LOW).all() and (res.action <= HIGH).all()
    assert "no candidate had a finite cost" in caplog.text


def test_cost_of_wrong_shape_is_rejected():
    opt = build("icem", num_samples=32)
    with pytest.raises(ValueError, match=r"cost_fn must return \[N=32\] costs"):
        opt.plan(lambda seqs: seqs.sum(dim=2))


# ---------------------------------------------------------------------- (f) actions in bounds


@pytest.mark.parametrize(
    ("kind", "fields"),
    [
        ("icem", {}),
        ("icem", {"noise_backend": "torch"}),
        ("cem", {}),
        ("random_shooting", {}),
        ("random", {}),
    ],
)
def test_everything_stays_within_asymmetric_bounds(kind, fields):
    low, high = torch.tensor([-0.2, 0.5, -3.0]), torch.tensor([0.1, 2.0, -1.0])
    rec = Recorder(quadratic(torch.tensor([5.0, -5.0, 0.0])))  # optimum outside the box
    opt = build(kind, horizon=5, low=low, high=high, num_samples=64, **fields)
    for _ in range(3):
        res = opt.plan(rec)
        for t in [res.action, res.best_seq, res.mean, *res.elites]:
            assert (t >= low).all() and (t <= high).all()
    for population in rec.calls:
        assert (population >= low).all() and (population <= high).all()
    if kind in ("icem", "cem", "random_shooting"):  # pushed towards the near corner
        center = (low + high) / 2
        assert res.best_seq[:, 1].mean() < center[1] - 0.3


# ------------------------------------------------------------------------------ (g) seeding


@pytest.mark.parametrize("kind", sorted(OPTIMIZERS))
def test_same_seed_same_plans(kind):
    results = []
    for seed in (3, 3, 4):
        opt = build(kind, num_samples=32, seed=seed)
        results.append([opt.plan(quadratic(TARGET)) for _ in range(3)])
    for a, b in zip(results[0], results[1], strict=True):
        assert torch.equal(a.best_seq, b.best_seq)
        assert torch.equal(a.elites, b.elites)
        assert torch.equal(a.mean, b.mean)
    assert not torch.equal(results[0][0].best_seq, results[2][0].best_seq)


@pytest.mark.parametrize("kind", sorted(OPTIMIZERS))
def test_reset_with_seed_reproduces_an_episode(kind):
    opt = build(kind, num_samples=32, seed=0)
    opt.reset(seed=11)
    first = [opt.plan(quadratic(TARGET)).best_seq for _ in range(2)]
    opt.reset(seed=11)
    second = [opt.plan(quadratic(TARGET)).best_seq for _ in range(2)]
    assert all(torch.equal(a, b) for a, b in zip(first, second, strict=True))


# --------------------------------------------------------------------------- (i) shapes


@pytest.mark.parametrize("horizon", [2, 5])
@pytest.mark.parametrize("act_dim", [1, 3])
@pytest.mark.parametrize("kind", sorted(OPTIMIZERS))
def test_shapes(kind, horizon, act_dim):
    low, high = -torch.ones(act_dim), 2 * torch.ones(act_dim)
    opt = build(kind, horizon=horizon, low=low, high=high, num_samples=8, num_elites=2)
    for _ in range(2):
        res = opt.plan(quadratic(torch.zeros(act_dim)))
        assert res.action.shape == (act_dim,)
        assert res.best_seq.shape == (horizon, act_dim)
        assert res.mean.shape == (horizon, act_dim)
        assert torch.equal(res.action, res.best_seq[0])
        num_elites = 0 if kind == "random" else 2
        assert res.elites.shape == (num_elites, horizon, act_dim)
        assert res.elite_costs.shape == (num_elites,)
        assert res.action.dtype == torch.float32


def test_float64_bounds_give_float64_plans():
    opt = build("icem", low=LOW.double(), high=HIGH.double(), num_samples=16)
    res = opt.plan(quadratic(TARGET.double()))
    assert res.best_seq.dtype == torch.float64


def test_random_actions_never_call_the_cost():
    def cost(seqs):
        raise AssertionError("cost called")

    opt = RandomActions(RandomActionsConfig(horizon=3), LOW, HIGH, torch.Generator())
    res = opt.plan(cost)
    assert math.isnan(res.best_cost) and res.num_evaluated == 0


# ------------------------------------------------------------------------ (h) validation


@pytest.mark.parametrize(
    ("cls", "fields", "match"),
    [
        (ICEMConfig, dict(horizon=1), r"ICEMConfig.horizon must be an integer >= 2, got 1"),
        (
            ICEMConfig,
            dict(horizon=5, num_samples=5, num_elites=10),
            r"num_samples \(5\) must be >= num_elites \(10\)",
        ),
        (ICEMConfig, dict(horizon=5, num_elites=0), r"num_elites must be an integer >= 1"),
        (ICEMConfig, dict(horizon=5, num_iterations=0), "num_iterations"),
        (ICEMConfig, dict(horizon=5, alpha=1.0), r"alpha must be a number in \[0.0, 1.0\)"),
        (ICEMConfig, dict(horizon=5, population_decay=0.5), "population_decay"),
        (ICEMConfig, dict(horizon=5, keep_elites_fraction=1.5), "keep_elites_fraction"),
        (ICEMConfig, dict(horizon=5, noise_beta=-1.0), "noise_beta"),
        (ICEMConfig, dict(horizon=5, init_std=0.0), "init_std"),
        (ICEMConfig, dict(horizon=5, min_std=0.6), r"min_std \(0.6\) must be <= init_std"),
        (ICEMConfig, dict(horizon=5, shift_elites=1), "shift_elites must be True or False"),
        (ICEMConfig, dict(horizon=5, noise_backend="jax"), "noise_backend must be one of"),
        (ICEMConfig, dict(horizon=5.0), "horizon"),
        (CEMConfig, dict(horizon=0), r"CEMConfig.horizon must be an integer >= 1, got 0"),
        (CEMConfig, dict(horizon=3, num_samples=4, num_elites=5), r"num_samples \(4\)"),
        (RandomShootingConfig, dict(horizon=3, num_samples=0), "num_samples"),
        (RandomActionsConfig, dict(horizon=0), "horizon"),
    ],
)
def test_config_validation(cls, fields, match):
    with pytest.raises(ValueError, match=match):
        cls(**fields)


def test_configs_are_frozen_and_keyword_only():
    cfg = ICEMConfig(horizon=5)
    with pytest.raises(AttributeError):
        cfg.horizon = 6
    with pytest.raises(TypeError):
        ICEMConfig(5)


@pytest.mark.parametrize(
    ("low", "high", "match"),
    [
        (torch.zeros(2), torch.zeros(2), "action_high must be > action_low"),
        (torch.zeros(2), torch.ones(3), "same shape"),
        (torch.zeros(2, 1), torch.ones(2, 1), "same shape"),
        (torch.tensor([0.0, -math.inf]), torch.ones(2), "finite"),
    ],
)
def test_bound_validation(low, high, match):
    with pytest.raises(ValueError, match=match):
        ICEM(ICEMConfig(horizon=3), low, high, torch.Generator())


def test_constructor_type_checks():
    with pytest.raises(TypeError, match="ICEMConfig"):
        ICEM(CEMConfig(horizon=3), LOW, HIGH, torch.Generator())
    with pytest.raises(TypeError, match="generator"):
        CEM(CEMConfig(horizon=3), LOW, HIGH, 0)


def test_make_optimizer():
    assert isinstance(build("icem"), ICEM)
    assert isinstance(build("cem"), CEM)
    assert isinstance(build("random_shooting"), RandomShooting)
    assert build("icem", num_samples=64).config.num_samples == 64
    with pytest.raises(ValueError, match=r"name must be one of \['cem', 'icem', 'random'"):
        build("mppi")
    with pytest.raises(ValueError, match=r"unknown ICEMConfig field\(s\) \['beta'\]"):
        build("icem", beta=2.0)


# ------------------------------------------------------------- (h) fast paths = reference paths


def _bits(x):
    return x.contiguous().view(torch.int32 if x.dtype == torch.float32 else torch.int64)


@pytest.mark.parametrize(("low", "high"), [(-1.0, 1.0), (0.0, 1.0), (-1.0, -0.0), (-2.5, 0.5)])
@pytest.mark.parametrize("act_dim", [1, 2, 3])
def test_scalar_bound_clipping_is_the_reference_clamp(low, high, act_dim):
    opt = build("icem", low=torch.full((act_dim,), low), high=torch.full((act_dim,), high))
    assert opt._scalar_bounds == (low, high)
    x = torch.randn(37, 6, act_dim, generator=torch.Generator().manual_seed(1)) * 2
    x.view(-1)[:6] = torch.tensor([0.0, -0.0, float("nan"), float("inf"), -float("inf"), high])
    ref = torch.clamp(x, opt.action_low, opt.action_high)
    assert torch.equal(_bits(opt._clip(x)), _bits(ref))
    assert torch.equal(_bits(opt._clip_(x.clone())), _bits(ref))


def test_bounds_that_differ_per_dim_clip_with_the_tensors():
    assert build("icem")._scalar_bounds is None  # LOW, HIGH differ per dim


@pytest.mark.parametrize("kind", ["icem", "cem", "random_shooting", "random"])
def test_plans_with_scalar_clipping_equal_the_reference_plans(kind):
    """Uniform bounds take the scalar clip; forcing the tensor clip gives the same bits."""
    low, high = -torch.ones(2), torch.ones(2)
    target = torch.tensor([0.9, -1.3])  # outside the box: many samples are clipped
    results = []
    for reference in (False, True):
        opt = build(kind, low=low, high=high, num_samples=64)
        if reference:
            opt._scalar_bounds = None
        opt.reset(seed=3)
        results.append([opt.plan(quadratic(target)) for _ in range(4)])
    for fast, ref in zip(*results, strict=True):
        for a, b in zip(fast, ref, strict=True):
            assert torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b or a != a
