"""Spectra at the grid bins are exact for on-grid signals and account for off-grid energy."""

import numpy as np
import pytest

from harmonicff.excitation import design
from harmonicff.schemas import Excitation, FrequencyGrid
from harmonicff.spectral import (
    analyse,
    averaged_coefficient_variance,
    offgrid_energy_fraction,
    resolved_peak,
    sampled_peak_margin,
    scale_under_peak,
    sine_features,
    synthesise,
)


@pytest.mark.parametrize("h,periods,n", [(5, 1, 200), (6, 3, 100)])
def test_multisine_coefficients_exact(h, periods, n):
    rng = np.random.default_rng(3)
    feats = rng.normal(size=(7, 2 * h + 1))
    x = synthesise(feats, h, n, periods)
    assert np.max(np.abs(analyse(x, h, periods) - feats)) < 1e-10


def test_sine_convention_amplitude_and_phase():
    """A sin(k w0 t + phi) -> |c_k| = A, Re c_k = A sin(phi), Im c_k = -A cos(phi); DC as given."""
    n = 400
    t = np.arange(n) / n
    x = 0.3 + 2.0 * np.sin(2 * np.pi * 3 * t + 0.7)
    f = analyse(x[None, :], 5, 1)[0]
    assert f[0] == pytest.approx(0.3, abs=1e-12)
    assert f[5] == pytest.approx(2.0 * np.sin(0.7), abs=1e-12)
    assert f[6] == pytest.approx(-2.0 * np.cos(0.7), abs=1e-12)
    assert np.allclose(f, sine_features(5, [(3, 2.0, 0.7)], dc=0.3), atol=1e-12)


@pytest.mark.parametrize("periods", [2, 4])
def test_the_noise_of_an_averaged_spectrum_is_read_from_the_scatter_of_its_periods(periods):
    """A periodic signal plus white noise of variance s^2: the averaged DC carries s^2 / (N P), each cosine
    and sine coefficient 2 s^2 / (N P) (rfft over P N samples); the periodic part adds nothing. The
    estimate from one record's periods, averaged over records, is that within its sampling error, and
    matches the average's scatter over the records themselves."""
    rng = np.random.default_rng(5)
    n, h, s, records = 64, 6, 0.3, 4000
    clean = synthesise(rng.normal(size=(1, 2 * h + 1)) * 5.0, h, n, periods)
    x = clean + s * rng.normal(size=(records, periods * n))
    var = averaged_coefficient_variance(x, h, periods)
    expected = np.r_[1.0, np.full(2 * h, 2.0)] * s**2 / (n * periods)
    tol = 5 * np.sqrt(2 / (records * (periods - 1)))  # 5 sigma of a mean of chi-squared estimates
    assert np.max(np.abs(var.mean(axis=0) / expected - 1)) < tol
    assert np.max(np.abs(analyse(x, h, periods).var(axis=0, ddof=1) / expected - 1)) < 5 * np.sqrt(2 / records)
    assert var.shape == (records, 2 * h + 1)
    with pytest.raises(ValueError, match="at least 2 periods"):
        averaged_coefficient_variance(x, h, 1)
    with pytest.raises(ValueError, match="whole periods"):
        averaged_coefficient_variance(x[:, :-1], h, periods)


def test_the_peak_over_the_resolved_harmonics_keeps_the_content_above_the_grid_and_drops_the_noise():
    """A record of P periods: a periodic signal on the grid (H = 6) plus content at harmonics 9 and 14
    (40 and 25 standard errors), plus white noise over every harmonic. resolved_peak keeps the grid's
    harmonics and those two only, and its peak is the noise-free signal's within a few standard errors;
    the grid's harmonics alone miss the content above (by more than it), the samples' max carries the
    noise's (by more than it). With no noise (se = 0) it is the max of the whole signal, exactly."""
    rng = np.random.default_rng(11)
    n, h, periods, s = 256, 6, 16, 0.05
    k = n // 2 - 1
    clean_f = np.zeros(2 * k + 1)
    clean_f[: 2 * h + 1] = rng.normal(size=2 * h + 1)
    se_amp = s * np.sqrt(2 / (n * periods)) * np.sqrt(2)  # a harmonic's amplitude standard error (rfft)
    clean_f += sine_features(k, [(9, 40 * se_amp, 0.3), (14, 25 * se_amp, 1.9)])
    clean = synthesise(clean_f, k, n)
    x = np.tile(clean, periods) + s * rng.normal(size=periods * n)
    per = analyse(x.reshape(periods, n), k, 1)
    mean, se = analyse(x[None, :], k, periods)[0], per.std(axis=0, ddof=1) / np.sqrt(periods)
    peak, above, _ = resolved_peak(mean, se, h, n)
    true = np.max(np.abs(clean))
    assert above == 2
    assert abs(peak - true) < 5 * se_amp * np.sqrt(2 * h + 3)
    grid_only = np.max(np.abs(synthesise(mean[: 2 * h + 1], h, n)))
    assert abs(grid_only - true) > abs(peak - true)
    samples = np.max(np.abs(x.reshape(periods, n).mean(axis=0)))
    assert abs(samples - true) > abs(peak - true)
    exact, every, none = resolved_peak(clean_f, np.zeros_like(clean_f), h, n)
    assert exact == pytest.approx(true, rel=1e-12) and every == 2 and none == 0  # only the two above have content


def test_the_resolved_peaks_standard_error_is_the_spread_of_the_signal_at_its_peak_over_noisy_measurements():
    """Features of a signal on H = 6 harmonics measured with Gaussian noise of standard errors se, 20 000
    times: at the sample where the noise-free signal peaks, the measured signal's spread is the standard
    error resolved_peak gives (to 3 %), the harmonics above the grid without content dropped (their se
    not counted: with them kept it is larger)."""
    rng = np.random.default_rng(4)
    n, h, k = 128, 6, 20
    f = np.zeros(2 * k + 1)
    f[: 2 * h + 1] = rng.normal(size=2 * h + 1)
    se = np.full(2 * k + 1, 0.01)
    peak, above, peak_se = resolved_peak(f, se, h, n)
    at = int(np.argmax(np.abs(synthesise(f, k, n))))
    draws = f[: 2 * h + 1] + se[: 2 * h + 1] * rng.normal(size=(20_000, 2 * h + 1))
    assert above == 0 and peak == pytest.approx(np.max(np.abs(synthesise(f, k, n))), rel=1e-12)
    assert peak_se == pytest.approx(synthesise(draws, h, n)[:, at].std(), rel=0.03)
    assert resolved_peak(f, se, k, n)[2] > 1.5 * peak_se  # every harmonic kept: their noise counts


def test_offgrid_energy_fraction():
    """sin at 2 Hz (on grid, power 1/2) plus 0.5 sin at 11 Hz (off a 5-harmonic grid, power 1/8) -> 0.2."""
    n = 200
    t = np.arange(n) / n
    x = np.sin(2 * np.pi * 2 * t) + 0.5 * np.sin(2 * np.pi * 11 * t)
    f = analyse(x[None, :], 5, 1)
    assert offgrid_energy_fraction(x[None, :], f)[0] == pytest.approx(0.125 / 0.625, abs=1e-12)
    # a non-periodic remainder (half a cycle per window with 2 periods) is off-grid too
    x2 = np.sin(2 * np.pi * np.arange(2 * n) / n) + 0.1 * np.sin(np.pi * np.arange(2 * n) / n)
    f2 = analyse(x2[None, :], 5, 2)
    assert 0 < offgrid_energy_fraction(x2[None, :], f2)[0] < 0.02


@pytest.mark.parametrize("kind,h,dc", [("friction", 5, True), ("eha", 6, True)])
def test_design_covers_every_combination_and_ranges(kind, h, dc):
    grid = FrequencyGrid(f0_hz=1.0, harmonics=h, include_dc=dc)
    exc = Excitation(min_components=1, max_components=3, samples=5000, seed=4, ac_amplitude=(0.0, 0.35))
    d = design(grid, exc)
    n_bins = h + 1
    from math import comb

    assert len(d.combinations) == sum(comb(n_bins, r) for r in (1, 2, 3))
    assert set(np.unique(d.combination)) == set(range(len(d.combinations)))
    assert np.all(d.active.sum(axis=1) <= 3) and np.all(d.active.sum(axis=1) >= 1)
    ac = d.amplitude[:, 1:][d.active[:, 1:]]
    assert ac.min() >= 0 and ac.max() <= 0.35
    # Latin Hypercube: within one combination each amplitude stratum holds exactly one sample
    rows = d.combination == len(d.combinations) - 1
    col = np.flatnonzero(d.active[rows][0])[-1]
    a = d.amplitude[rows, col]
    strata = np.floor(a / 0.35 * rows.sum()).astype(int)
    assert len(np.unique(strata)) == rows.sum()
    # deterministic from the seed, different with another seed
    d2 = design(grid, exc)
    assert np.array_equal(d.amplitude, d2.amplitude) and np.array_equal(d.phase, d2.phase)
    d3 = design(grid, exc.model_copy(update={"seed": 5}))
    assert not np.array_equal(d.amplitude, d3.amplitude)
    # the design's features are the spectra of its own multisines
    x = synthesise(d.features(h), h, 64)
    assert np.max(np.abs(analyse(x, h, 1) - d.features(h))) < 1e-12


@pytest.mark.parametrize("h, n", [(1, 8), (5, 96), (6, 256), (6, 448), (20, 256)])
def test_the_sampled_peak_margin_bounds_the_peak_between_samples(h, n):
    """max_t |x(t)| <= max_i |x(t_i)| / margin for any signal of h harmonics: checked on the worst case
    (the top harmonic alone, its peak halfway between two samples, where the samples reach cos(pi h / n)
    of it) and on random signals against 65536 points a period."""
    margin = sampled_peak_margin(h, n)
    assert margin == pytest.approx(1 - 0.5 * (np.pi * h / n) ** 2, rel=1e-15) and margin <= np.cos(np.pi * h / n)
    # the top harmonic alone, its peak of 1 halfway between two samples
    th = 2 * np.pi * np.arange(n) / n
    worst = np.abs(np.cos(h * (th - np.pi / n))).max()
    assert margin <= worst <= 1.0
    if n % (2 * h) == 0:  # no sample lands nearer a peak: the samples reach exactly cos(pi h / n)
        assert worst == pytest.approx(np.cos(np.pi * h / n), rel=1e-14)
    f = np.random.default_rng(h * 1000 + n).normal(size=(300, 2 * h + 1))
    f[:, -2:] *= 3.0
    sampled = np.abs(synthesise(f, h, n)).max(axis=1)
    dense = np.abs(synthesise(f, h, 65536)).max(axis=1)
    assert (dense <= sampled / margin).all()
    with pytest.raises(ValueError, match="too few"):
        sampled_peak_margin(h, h)


@pytest.mark.parametrize("h", [5, 6])
def test_scaled_under_the_peak_limit_the_true_peak_is_at_most_the_limit(h):
    f = np.random.default_rng(h).normal(size=(500, 2 * h + 1))
    dense = np.abs(synthesise(f, h, 16384)).max(axis=1)
    limit = float(np.median(dense))
    out, scaled = scale_under_peak(f, h, limit)
    after = np.abs(synthesise(out, h, 16384)).max(axis=1)
    assert after.max() <= limit and scaled.sum() >= (dense > limit).sum() > 200
    assert np.array_equal(out[~scaled], f[~scaled])  # the others bit for bit
    assert after[scaled].min() >= limit * (1 - 1.3e-3)  # scaled no further than the 0.12 % margin
    # the DC is kept (a vertical axis's offset is no swing to shrink), the AC part scaled alone
    keep = np.abs(f[:, 0]) < 0.998 * limit
    assert np.array_equal(out[keep, 0], f[keep, 0]) and keep[scaled].sum() > 200
    offset = f.copy()
    offset[:, 0] = 0.4 * limit
    out, scaled = scale_under_peak(offset, h, limit)
    after = np.abs(synthesise(out, h, 16384)).max(axis=1)
    assert np.array_equal(out[:, 0], offset[:, 0]) and after.max() <= limit and after[scaled].min() >= limit * 0.998
    ratio = out[scaled, 1:] / offset[scaled, 1:]  # one factor per signal over its harmonics
    assert np.allclose(ratio, ratio[:, :1], rtol=1e-12) and (ratio < 1).all()
    # a DC at the limit by itself: the signal is scaled whole, under the limit still
    offset[:, 0] = 1.5 * limit
    out, scaled = scale_under_peak(offset, h, limit)
    assert scaled.all() and np.abs(synthesise(out, h, 16384)).max() <= limit
