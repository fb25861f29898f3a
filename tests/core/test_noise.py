import warnings

import numpy as np
import pytest
import torch

from core.noise import NOISE_BACKENDS, colored_noise


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("backend", NOISE_BACKENDS)
@pytest.mark.parametrize("beta", [0.0, 2.0, 3.0])
def test_power_spectrum_slope_follows_beta(backend, beta):
    x = colored_noise(beta, 512, 256, 1, _gen(1), backend=backend)[:, :, 0].double().numpy()
    psd = (np.abs(np.fft.rfft(x, axis=1)) ** 2).mean(axis=0)  # periodogram over time
    freqs = np.fft.rfftfreq(256)
    slope = np.polyfit(np.log(freqs[1:]), np.log(psd[1:]), 1)[0]
    assert slope == pytest.approx(-beta, abs=0.15)


@pytest.mark.parametrize("backend", NOISE_BACKENDS)
@pytest.mark.parametrize("beta", [0.0, 3.0])
@pytest.mark.parametrize("horizon", [1, 2, 5, 64])
def test_unit_marginal_variance_and_zero_mean(backend, beta, horizon):
    x = colored_noise(beta, 20000, horizon, 2, _gen(2), backend=backend)
    assert x.shape == (20000, horizon, 2)
    var = x.double().var(dim=0)  # [H, A]: variance of each entry across samples
    assert torch.allclose(var, torch.ones_like(var), atol=0.06)
    assert x.double().mean().abs() < 0.03


@pytest.mark.parametrize("backend", NOISE_BACKENDS)
def test_time_is_the_correlated_axis(backend):
    x = colored_noise(3.0, 4000, 20, 3, _gen(3), backend=backend).double()
    # neighbouring steps of one series are strongly correlated ...
    lag1 = torch.corrcoef(torch.stack([x[:, 4, 0], x[:, 5, 0]]))[0, 1]
    assert lag1 > 0.8
    # ... action dims are independent
    cross = torch.corrcoef(torch.stack([x[:, 4, 0], x[:, 4, 1]]))[0, 1]
    assert abs(cross) < 0.06


@pytest.mark.parametrize("backend", NOISE_BACKENDS)
def test_no_warnings_and_horizon_one(backend):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for horizon in (1, 2, 3, 50):
            x = colored_noise(3.0, 7, horizon, 2, _gen(), backend=backend)
            assert x.shape == (7, horizon, 2)
            assert torch.isfinite(x).all()


@pytest.mark.parametrize("backend", NOISE_BACKENDS)
def test_reproducible_from_the_torch_generator(backend):
    a = colored_noise(3.0, 5, 10, 2, _gen(7), backend=backend)
    b = colored_noise(3.0, 5, 10, 2, _gen(7), backend=backend)
    c = colored_noise(3.0, 5, 10, 2, _gen(8), backend=backend)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    g = _gen(7)
    first, second = (colored_noise(3.0, 5, 10, 2, g, backend=backend) for _ in range(2))
    assert not torch.equal(first, second)  # the generator advances


def test_dtype_option():
    x = colored_noise(2.0, 3, 4, 2, _gen(), dtype=torch.float64)
    assert x.dtype == torch.float64


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(beta=-1.0), "beta must be a finite number >= 0"),
        (dict(beta=float("nan")), "beta"),
        (dict(num_samples=0), "num_samples must be an integer >= 1"),
        (dict(horizon=0), "horizon must be an integer >= 1, got 0"),
        (dict(act_dim=1.5), "act_dim"),
        (dict(backend="scipy"), "backend must be one of"),
    ],
)
def test_validation(kwargs, match):
    args = dict(beta=3.0, num_samples=4, horizon=5, act_dim=2, generator=_gen())
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        colored_noise(**args)


def _library(beta, size, rng):
    import colorednoise

    with np.errstate(divide="ignore", invalid="ignore"):
        return colorednoise.powerlaw_psd_gaussian(beta, size=size, random_state=rng)


def test_powerlaw_series_is_the_library_draw_bit_for_bit():
    from core.noise import powerlaw_series

    mine, ref = np.random.default_rng(11), np.random.default_rng(11)
    got = powerlaw_series(3.0, (4, 3, 50), mine)
    np.testing.assert_array_equal(got, _library(3.0, (4, 3, 50), ref))
    assert mine.integers(1 << 62) == ref.integers(1 << 62)  # the same state afterwards


def test_data_generators_keep_their_draws():
    """Shepherd's colored actions and Fetch's exploration noise: the library's numbers."""
    from environments import datasets as dsets
    from environments import fetch_data as fd

    rng = np.random.default_rng(3)
    expected = np.ascontiguousarray(_library(fd.NOISE_BETA, (fd.ACT_DIM, 50), rng).T)
    np.testing.assert_array_equal(fd.colored_noise(np.random.default_rng(3), 50), expected)

    g = torch.Generator().manual_seed(4)
    seed = int(torch.randint(0, 2**62, (1,), generator=torch.Generator().manual_seed(4)))
    series = _library(2.5, (6, 3, 40), np.random.default_rng(seed))
    series = torch.from_numpy(np.ascontiguousarray(series.transpose(0, 2, 1))).float()
    expected = (dsets.SHEPHERD_COLORED_STD * series).clamp(-1.0, 1.0)
    assert torch.equal(dsets._colored_actions(2.5, 6, 40, g), expected)


def test_planner_re_exports_the_core_sampler():
    import planner
    import planner.noise

    assert planner.noise.colored_noise is colored_noise is planner.colored_noise


@pytest.mark.parametrize("beta", [0.0, 1.0, 2.5, 3.0])
@pytest.mark.parametrize("size", [(64, 2, 50), (5, 3, 51), (1, 1, 2), (4, 3), (2, 2, 2, 9)])
def test_fast_path_is_the_library_draw_bit_for_bit(beta, size):
    from core.noise import _powerlaw_fast

    for seed in range(3):
        fast, ref = np.random.default_rng(seed), np.random.default_rng(seed)
        np.testing.assert_array_equal(_powerlaw_fast(beta, size, fast), _library(beta, size, ref))
        assert fast.bit_generator.state == ref.bit_generator.state


@pytest.mark.parametrize(("beta", "horizon"), [(3.0, 50), (3.0, 100), (2.0, 7), (0.0, 2)])
def test_colorednoise_backend_keeps_the_library_numbers(beta, horizon):
    """The default backend as it was: seed, library draw, unit variance, ``[N, H, A]``."""
    from core.noise import _unit_marginal_factor

    g = _gen(5)
    got = [colored_noise(beta, 33, horizon, 3, g) for _ in range(2)]
    g = _gen(5)
    for sample in got:
        seed = int(torch.randint(0, 2**63 - 1, (1,), generator=g))
        series = _library(beta, (33, 3, horizon), np.random.default_rng(seed))
        series *= _unit_marginal_factor(beta, horizon)
        expected = np.ascontiguousarray(series.transpose(0, 2, 1), dtype=np.float32)
        assert torch.equal(sample, torch.from_numpy(expected))


@pytest.mark.parametrize(("beta", "horizon"), [(3.0, 50), (2.0, 31)])
def test_torch_backend_has_the_library_spectrum_and_statistics(beta, horizon):
    """The torch sampler draws other numbers from the same distribution as the library's."""
    ref, fast = (
        colored_noise(beta, 6000, horizon, 2, _gen(12), backend=b).double().numpy()
        for b in ("colorednoise", "torch")
    )
    psd_ref, psd_fast = (
        (np.abs(np.fft.rfft(x, axis=1)) ** 2).mean(axis=(0, 2)) for x in (ref, fast)
    )
    np.testing.assert_allclose(psd_fast / psd_ref, 1.0, atol=0.1)  # every frequency
    for lag in (1, 3, 10):
        cov_ref, cov_fast = ((x[:, lag:] * x[:, :-lag]).mean() for x in (ref, fast))
        assert cov_fast == pytest.approx(cov_ref, abs=0.04)
    np.testing.assert_allclose(fast.var(axis=0), ref.var(axis=0), atol=0.1)  # every entry
