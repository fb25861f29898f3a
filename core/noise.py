"""Colored (power-law) Gaussian noise over the time axis of action sequences.

The one implementation of the toolkit: the planner samples with :func:`colored_noise`
(re-exported by :mod:`planner.noise`), the data generators draw :func:`powerlaw_series` (the
library's series as it comes, time last, with their ``numpy`` generator).

iCEM (Pinneri et al. 2020) samples action sequences from noise whose power spectral density
falls off as ``1 / f**beta`` over time: ``beta = 0`` is white noise, ``beta = 2`` is brown noise,
and larger ``beta`` gives smoother, more temporally correlated sequences.

Symbols: N = number of sampled sequences, H = horizon (time steps), A = act_dim.

The spectra come from :func:`colorednoise.powerlaw_psd_gaussian` (Timmer & Koenig 1995), which
puts time on the last axis; :func:`colored_noise` transposes to the planner's ``[N, H, A]``
layout in one place. Two things differ from calling ``colorednoise`` directly:

* **Normalisation.** ``colorednoise`` scales each series so that its variance around its own
  mean, leaving out the zero-frequency term, is about one. The zero-frequency (constant offset)
  term is the strongest one for large ``beta``, so the marginal variance of a single entry is
  larger than one (about 1.4 for ``beta = 3`` over 50 steps, and 4 for a horizon of 2 with any
  ``beta``). Here the output is rescaled by an exact factor so that **every entry has unit
  marginal variance** ``E[x[n, t, a]**2] = 1``. The spectral shape is unchanged, and the
  planner's ``std`` is then the actual standard deviation of the sampled actions.
* **Horizon 1.** ``colorednoise`` 2.2.0 fails for a series of length 1; that case returns
  white standard normal noise (with one step, there is no spectrum to shape).

Randomness comes only from the passed ``torch.Generator``: one 63-bit seed is drawn from it per
call and seeds a fresh ``numpy.random.Generator`` for ``colorednoise``.

Backends: ``"colorednoise"`` (default) gives the library's numbers on the CPU in float64. It does
not call the library but :func:`_powerlaw_fast`, the same computation with the per-call set-up
cached per ``(beta, horizon)`` and the two Gaussian draws made as one: the same draws from the
same generator and the same float64 operations in the same order, so the output is the
library's bit for bit (tests/core/test_noise.py checks it against :func:`powerlaw_series`, the
library call, which stays the reference) in about two thirds of its time.
``"torch"`` performs the same spectral synthesis (same amplitudes, same real zero-frequency and
Nyquist terms, same normalisation) with ``torch.randn`` and ``torch.fft.irfft`` on the
generator's device; it gives samples with the same distribution (not the same numbers; the
tests compare its power spectrum, autocovariance and variance with the library's) and is about
twice as fast as the default on a CPU, which matters because sampling dominates an iCEM step
with a cheap model.
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import TYPE_CHECKING

import colorednoise
import numpy as np

if TYPE_CHECKING:
    import torch

__all__ = ["NOISE_BACKENDS", "colored_noise", "powerlaw_series"]

_SEED_HIGH = 2**63 - 1  # exclusive upper bound of the numpy seed drawn from the torch generator
NOISE_BACKENDS = ("colorednoise", "torch")
_SQRT2 = np.sqrt(2)  # numpy's, as in the library


def powerlaw_series(
    beta: float,
    size: tuple[int, ...],
    rng: np.random.Generator,
    *,
    unit_variance: bool = False,
) -> np.ndarray:
    """``colorednoise.powerlaw_psd_gaussian(beta, size, random_state=rng)``, time last.

    The draws (and the state ``rng`` is left in) are the library's own, so generators that
    call this reproduce their earlier data bit for bit.

    Args:
        beta: spectral exponent ``>= 0``.
        size: the shape, time on the last axis (length ``>= 2``).
        rng: the generator the library draws from.
        unit_variance: rescale to unit marginal variance (see the module docstring); False
            keeps the library's normalisation.

    Returns:
        float64 array of shape ``size``.
    """
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        # colorednoise raises 0 ** (-beta / 2) for the zero frequency on some versions.
        warnings.simplefilter("ignore", RuntimeWarning)
        series = colorednoise.powerlaw_psd_gaussian(beta, size=size, random_state=rng)
    if unit_variance:
        series *= _unit_marginal_factor(float(beta), size[-1])
    return series


def colored_noise(
    beta: float,
    num_samples: int,
    horizon: int,
    act_dim: int,
    generator: torch.Generator,
    *,
    dtype: torch.dtype | None = None,
    backend: str = "colorednoise",
) -> torch.Tensor:
    """Sample Gaussian noise with power spectrum ``~ 1 / f**beta`` over the time axis.

    Each ``(sample, action dim)`` series is independent; correlation runs over time only.

    Args:
        beta: Spectral exponent, ``>= 0`` (0 white, 1 pink, 2 brown, iCEM default 3).
        num_samples: N, number of sequences, ``>= 1``.
        horizon: H, number of time steps, ``>= 1``.
        act_dim: A, action dimensions, ``>= 1``.
        generator: Source of all randomness (a CPU or CUDA ``torch.Generator``).
        dtype: Floating dtype of the returned tensor (default float32).
        backend: ``"colorednoise"`` (the library, on the CPU) or ``"torch"`` (same synthesis
            in torch, on the generator's device).

    Returns:
        Noise ``[N, H, A]`` on the generator's device, each entry with mean 0 and variance 1.

    Raises:
        ValueError: If ``beta`` is negative or not finite, a size is smaller than 1, or the
            backend is unknown.
    """
    import torch

    dtype = torch.float32 if dtype is None else dtype
    if not (isinstance(beta, int | float) and math.isfinite(beta) and beta >= 0):
        raise ValueError(f"colored_noise: beta must be a finite number >= 0, got {beta!r}")
    for name, value in (("num_samples", num_samples), ("horizon", horizon), ("act_dim", act_dim)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"colored_noise: {name} must be an integer >= 1, got {value!r}")
    if backend not in NOISE_BACKENDS:
        raise ValueError(f"colored_noise: backend must be one of {NOISE_BACKENDS}, got {backend!r}")
    if backend == "torch":
        return _torch_colored_noise(float(beta), num_samples, horizon, act_dim, generator, dtype)
    seed = int(torch.randint(0, _SEED_HIGH, (1,), generator=generator, device=generator.device))
    rng = np.random.default_rng(seed)
    out = np.empty((num_samples, horizon, act_dim), dtype=np.float32)  # [N, H, A]
    if horizon == 1:
        out[:] = rng.standard_normal((num_samples, act_dim, 1)).transpose(0, 2, 1)
    else:  # [N, A, H], time last: powerlaw_series(..., unit_variance=True), bit for bit
        series = _powerlaw_fast(float(beta), (num_samples, act_dim, horizon), rng)
        factor = _unit_marginal_factor(float(beta), horizon)
        np.multiply(series.transpose(0, 2, 1), factor, out=out, casting="same_kind")  # in f64
    return torch.from_numpy(out).to(device=generator.device, dtype=dtype)


@functools.lru_cache(maxsize=64)
def _library_scales(beta: float, horizon: int) -> tuple[np.ndarray, float]:
    """The amplitudes ``[n // 2 + 1]`` and ``sigma`` of ``powerlaw_psd_gaussian`` (fmin 0).

    The library's own lines, so that the float64 values are its values exactly.
    """
    samples = horizon
    f = np.fft.rfftfreq(samples)
    fmin = 1.0 / samples
    s_scale = f
    ix = np.sum(s_scale < fmin)
    if ix and ix < len(s_scale):
        s_scale[:ix] = s_scale[ix]
    s_scale = s_scale ** (-beta / 2.0)
    w = s_scale[1:].copy()
    w[-1] *= (1 + (samples % 2)) / 2.0
    sigma = 2 * np.sqrt(np.sum(w**2)) / samples
    s_scale.setflags(write=False)
    return s_scale, float(sigma)


def _powerlaw_fast(beta: float, size: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """``colorednoise.powerlaw_psd_gaussian(beta, size, random_state=rng)``, bit for bit.

    The library draws ``sr = rng.normal(scale=s)`` and then ``si = rng.normal(scale=s)`` (each
    entry ``0 + s_k z``), fixes the real zero-frequency (and even-length Nyquist) terms and
    divides the inverse rfft by ``sigma``. Here the two draws are one ``standard_normal`` call
    of twice the size (the same numbers in the same order), scaled in place, and the set-up is
    cached (:func:`_library_scales`); every float64 operation is the library's (as of
    ``colorednoise`` 2.2.0: tests/core/test_noise.py compares it with the installed library).

    Args:
        beta: spectral exponent ``>= 0``.
        size: the shape, time on the last axis (length ``>= 2``).
        rng: the generator drawn from; it is left in the library's state.

    Returns:
        float64 array of shape ``size``.
    """
    samples = size[-1]
    s_scale, sigma = _library_scales(beta, samples)
    freqs = s_scale.shape[0]
    draws = rng.standard_normal((2, *size[:-1], freqs))  # [sr; si]
    draws *= s_scale
    sr, si = draws[0], draws[1]
    if not samples % 2:  # even length: the Nyquist coefficient is real
        si[..., -1] = 0
        sr[..., -1] *= _SQRT2
    si[..., 0] = 0  # the zero-frequency coefficient is real
    sr[..., 0] *= _SQRT2
    coef = np.empty(sr.shape, dtype=np.complex128)
    coef.real, coef.imag = sr, si  # sr + 1j * si
    series = np.fft.irfft(coef, n=samples, axis=-1)
    return np.divide(series, sigma, out=series)


def _torch_colored_noise(
    beta: float,
    num_samples: int,
    horizon: int,
    act_dim: int,
    generator: torch.Generator,
    dtype: torch.dtype,
) -> torch.Tensor:
    """The ``"torch"`` backend of :func:`colored_noise`: ``[N, H, A]`` with unit variance."""
    import torch

    device = generator.device
    if horizon == 1:
        return torch.randn(num_samples, 1, act_dim, generator=generator, device=device).to(dtype)
    amps, scale = _spectrum(beta, horizon)
    coef_scale = amps * scale  # [F], F = H // 2 + 1
    # Real zero-frequency (and even-length Nyquist) terms carry the variance of complex ones.
    coef_scale[0] *= math.sqrt(2.0)
    if horizon % 2 == 0:
        coef_scale[-1] *= math.sqrt(2.0)
    num_freqs = coef_scale.shape[0]
    coef = torch.randn(num_samples, num_freqs, act_dim, 2, generator=generator, device=device)
    coef[:, 0, :, 1] = 0.0  # the zero-frequency coefficient is real
    if horizon % 2 == 0:
        coef[:, -1, :, 1] = 0.0  # so is the Nyquist one of an even-length series
    coef.mul_(torch.as_tensor(coef_scale, dtype=coef.dtype, device=device)[:, None, None])
    series = torch.fft.irfft(torch.view_as_complex(coef), n=horizon, dim=1)  # [N, H, A]
    return series.to(dtype)


@functools.lru_cache(maxsize=64)
def _spectrum(beta: float, horizon: int) -> tuple[np.ndarray, float]:
    """Fourier amplitudes ``s_k`` and the factor giving the inverse rfft unit variance.

    The amplitudes are those of ``powerlaw_psd_gaussian``:
    ``s_k = max(f_k, 1/n) ** (-beta / 2)`` at the rfft frequencies ``f_k = k / n``. With
    coefficients ``X_k = s_k (a + i b)``, ``a, b ~ N(0, 1)``, and real zero-frequency and (for
    even ``n``) Nyquist coefficients scaled by ``sqrt(2)``, the inverse rfft has the same
    marginal variance at every time step::

        var = (2 s_0**2 + 4 sum_{0 < k < n/2} s_k**2 + 2 s_{n/2}**2 [n even]) / n**2

    Args:
        beta: Spectral exponent.
        horizon: Series length ``n >= 2``.

    Returns:
        ``(amplitudes [n // 2 + 1], 1 / sqrt(var))``.
    """
    n = horizon
    amps = np.maximum(np.fft.rfftfreq(n), 1.0 / n) ** (-beta / 2.0)  # s_k
    interior = amps[1:-1] if n % 2 == 0 else amps[1:]
    nyquist = 2.0 * amps[-1] ** 2 if n % 2 == 0 else 0.0
    var = (2.0 * amps[0] ** 2 + 4.0 * np.sum(interior**2) + nyquist) / n**2
    amps.setflags(write=False)
    return amps, float(1.0 / np.sqrt(var))


@functools.lru_cache(maxsize=64)
def _unit_marginal_factor(beta: float, horizon: int) -> float:
    """Factor that turns ``powerlaw_psd_gaussian`` output into unit marginal variance.

    The library divides its inverse rfft by ``sigma = 2 sqrt(sum_{k>0} w_k**2) / n`` with
    ``w = s[1:]`` and the last entry halved for even ``n`` (see :func:`_spectrum` for ``s`` and
    the true variance), so the factor is ``sigma / sqrt(var)``.

    Args:
        beta: Spectral exponent.
        horizon: Series length ``n >= 2``.

    Returns:
        The scalar to multiply the library's output by.
    """
    amps, inv_std = _spectrum(beta, horizon)
    weights = amps[1:].copy()
    weights[-1] *= (1 + (horizon % 2)) / 2.0
    library_sigma = 2.0 * np.sqrt(np.sum(weights**2)) / horizon
    return float(library_sigma * inv_std)
