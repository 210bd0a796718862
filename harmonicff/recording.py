"""Condition measured recordings into whole periods on the grid, and say what was wrong with them.

A rig's recording is not a simulator's: its sample rate need not give a whole number of samples per
period, samples go missing, the converter clips, the plant may still drift, and every sample is noisy.
`condition` turns one recording (samples on the converter's time lattice, time 0 = the start of the
excitation's first period) into the last P whole periods at N samples per period, and measures:

- resampling: when rate * period is not an integer, the window is interpolated by a cubic spline onto
  N samples per period (exact sample pick-up when it is an integer: no interpolation at all);
- missing values: NaN samples (or absent rows) are filled by the same spline when each gap is at most
  `max_gap` samples, and the record is rejected when a gap is longer;
- clipping: samples at or beyond a stated converter range, or a flat plateau at the record's extreme
  longer than `plateau_fraction` of a period (a converter's saturation, which a smooth signal never has);
- drift: the largest change of the on-grid part of y between the first and the last analysed period,
  against the tolerance plus five standard deviations of what the noise alone would give;
- noise: the period-to-period spread around the periodic mean; SNR of y (periodic power over noise
  power) and the SNR of each grid bin's averaged coefficient.

Numerics only: arrays in, arrays out; the caller reads files and reports.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from .spectral import analyse, synthesise, variance_of_the_average


@dataclass
class Conditioned:
    """One recording brought onto the grid, with its measured defects (SI units)."""

    u: np.ndarray | None  # (P * N,) or None when rejected
    y: np.ndarray | None
    resampled: bool
    filled: int  # missing samples filled by the spline
    rejected: str  # "" when usable, else why not (missing / clipped / short)
    clipped_u: bool
    clipped_y: bool
    drift: float  # max |on-grid y(last period) - y(first period)| [SI]; nan for P < 2
    drift_floor: float  # the part of that change noise alone explains (5 sigma) [SI]
    settled: bool
    snr_db_y: float  # 10 log10(periodic power / noise power); nan for P < 2, inf without noise
    snr_db_u: float
    snr_db_bin_y: np.ndarray  # (H + 1,) SNR of the averaged coefficient per bin [dB]


def lattice(t_s: np.ndarray | None, n_samples: int, rate_hz: float) -> np.ndarray:
    """Integer sample index of each row on the converter's lattice (t = index / rate).

    Raises ValueError if a time stamp lies off the lattice by more than 1 % of a sample, or time runs
    backwards: a recording with jittered or unsorted stamps needs fixing at the source.
    """
    if t_s is None:
        return np.arange(n_samples)
    idx_f = np.asarray(t_s, dtype=np.float64) * rate_hz
    idx = np.round(idx_f).astype(np.int64)
    off = np.abs(idx_f - idx)
    if off.size and np.nanmax(off) > 0.01:
        j = int(np.nanargmax(off))
        raise ValueError(
            f"time stamp t_s = {t_s[j]:.9g} s is {off[j]:.3g} samples off the {rate_hz:g} Hz lattice: "
            f"check sample_rate_hz, or that t_s counts from the start of the excitation"
        )
    if np.any(np.diff(idx) <= 0):
        raise ValueError("time stamps t_s are not strictly increasing: sort the recording or remove repeats")
    return idx


def dense(idx: np.ndarray, values: np.ndarray) -> tuple[int, np.ndarray]:
    """(first index, values on every lattice point from the first to the last) with NaN where absent."""
    first = int(idx[0])
    out = np.full(int(idx[-1]) - first + 1, np.nan)
    out[idx - first] = values
    return first, out


def longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of True in a 1-D boolean array."""
    if not mask.any():
        return 0
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return int(np.max(np.flatnonzero(d == -1) - np.flatnonzero(d == 1)))


def is_clipped(x: np.ndarray, full_scale: tuple[float, float] | None, plateau: int) -> bool:
    """Saturated: a sample at/beyond the stated range, or a flat run at the extreme of >= `plateau` samples."""
    f = x[np.isfinite(x)]
    if f.size == 0:
        return False
    if full_scale is not None and (f.min() <= full_scale[0] or f.max() >= full_scale[1]):
        return True
    span = f.max() - f.min()
    if span == 0:
        return False
    tol = 1e-9 * span
    with np.errstate(invalid="ignore"):
        return longest_run(np.abs(x - f.max()) <= tol) >= plateau or longest_run(np.abs(x - f.min()) <= tol) >= plateau


def periodic_noise(x: np.ndarray, periods: int) -> tuple[float, float]:
    """(periodic power, noise variance) of x over whole periods, from the spread of the periods.

    With three or more periods a straight line over the periods is fitted per sample first, so a slow
    drift is not mistaken for noise (it is measured separately, as drift).
    """
    xp = x.reshape(periods, -1)
    mean = xp.mean(axis=0)
    if periods >= 3:
        k = np.arange(periods) - (periods - 1) / 2
        slope = (k @ xp) / (k @ k)
        resid = xp - mean - np.outer(k, slope)
        dof = xp.size - 2 * xp.shape[1]
    else:
        resid = xp - mean
        dof = xp.size - xp.shape[1]
    noise = float(np.sum(resid**2) / dof)
    power = float(np.var(mean)) - noise / periods  # the mean still carries noise / P
    return max(power, 0.0), noise


def snr_db(power: float, noise: float) -> float:
    """Signal-to-noise ratio [dB] of a signal's power against a noise power."""
    if noise <= 0:
        return np.inf
    return float(10 * np.log10(max(power, 1e-300) / noise))


def condition(
    idx: np.ndarray,
    u: np.ndarray,
    y: np.ndarray,
    *,
    rate_hz: float,
    period_s: float,
    harmonics: int,
    periods: int,
    samples_per_period: int,
    settle_tol: float,
    max_gap: int,
    plateau_fraction: float = 0.01,
    drift_sigma: float = 5.0,
    u_range: tuple[float, float] | None = None,
    y_range: tuple[float, float] | None = None,
) -> Conditioned:
    """The last `periods` whole periods of one recording at `samples_per_period`, and its defects.

    Parameters
    ----------
    idx : lattice index of each sample (t = idx / rate_hz from the start of the excitation).
    u, y : the recorded input and output, SI units, NaN where a value is missing.
    samples_per_period : N of the result when resampling is needed; when rate * period is an integer
        the recording's own samples are kept and N = rate * period.
    settle_tol : the drift tolerance (the recipe's solver.settle_tol) [SI of y].
    max_gap : longest run of missing samples that is filled; longer gaps reject the recording.
    drift_sigma : how many standard deviations of the noise a change between periods must exceed
        (on top of settle_tol) to count as drift.
    """
    n_native = rate_hz * period_s
    integer = abs(n_native - round(n_native)) < 1e-9 * n_native
    n_out = round(n_native) if integer else samples_per_period
    first, ud = dense(idx, u)
    _, yd = dense(idx, y)
    t_end = (first + ud.size) / rate_hz  # end of the last sample's interval
    m_last = int(np.floor(t_end / period_s + 1e-9))  # periods completed by the end of the record
    m0 = m_last - periods
    nan_result = dict(u=None, y=None, resampled=not integer, drift=np.nan, drift_floor=np.nan, settled=False)
    nan_result.update(snr_db_y=np.nan, snr_db_u=np.nan, snr_db_bin_y=np.full(harmonics + 1, np.nan))
    nan_result.update(clipped_u=False, clipped_y=False)
    if m0 * period_s * rate_hz < first - 1e-9:
        return Conditioned(filled=0, rejected="short", **nan_result)
    # the window [m0 T, m_last T) in lattice indices, with a margin for the spline
    lo = int(np.floor(m0 * period_s * rate_hz + 1e-9)) - first
    hi = int(np.ceil(m_last * period_s * rate_hz - 1e-9)) - first  # exclusive
    a, b = max(lo - 3, 0), min(hi + 3, ud.size)  # a margin of samples either side for the spline
    uw, yw = ud[a:b], yd[a:b]
    missing = ~(np.isfinite(uw) & np.isfinite(yw))
    plateau = max(3, int(np.ceil(plateau_fraction * n_native)))
    clipped_u, clipped_y = is_clipped(uw, u_range, plateau), is_clipped(yw, y_range, plateau)
    nan_result.update(clipped_u=clipped_u, clipped_y=clipped_y)
    if longest_run(missing) > max_gap:
        return Conditioned(filled=int(missing.sum()), rejected="missing", **nan_result)
    if clipped_u or clipped_y:
        return Conditioned(filled=0, rejected="clipped", **nan_result)
    n_filled = int(missing[lo - a : hi - a].sum())
    if integer and not missing.any():
        uo, yo = uw[lo - a : hi - a], yw[lo - a : hi - a]
    else:
        tk = (first + a + np.flatnonzero(~missing)) / rate_hz
        tq = m0 * period_s + np.arange(periods * n_out) * period_s / n_out
        uo = CubicSpline(tk, uw[~missing])(tq)
        yo = CubicSpline(tk, yw[~missing])(tq)
    per = analyse(yo.reshape(periods, n_out), harmonics, 1)  # (P, 2H+1) per-period coefficients
    if periods >= 2:
        pw_y, nv_y = periodic_noise(yo, periods)
        pw_u, nv_u = periodic_noise(uo, periods)
        on_grid = synthesise(per[[0, -1]], harmonics, n_out)
        drift = float(np.max(np.abs(on_grid[1] - on_grid[0])))
        # each period's on-grid signal carries noise of variance sigma^2 (2H+1)/N; the difference twice that
        floor = drift_sigma * np.sqrt(2.0 * nv_y * (2 * harmonics + 1) / n_out)
        mean = per.mean(axis=0)
        spread = variance_of_the_average(per)  # what the noise leaves in the averaged coefficients
        sig = np.concatenate([[mean[0] ** 2], mean[1::2] ** 2 + mean[2::2] ** 2])
        noi = np.concatenate([[spread[0]], spread[1::2] + spread[2::2]])
        with np.errstate(divide="ignore", invalid="ignore"):
            bins = np.where(noi > 0, 10 * np.log10(np.maximum(sig, 1e-300) / noi), np.inf)
        out = dict(snr_db_y=snr_db(pw_y, nv_y), snr_db_u=snr_db(pw_u, nv_u), snr_db_bin_y=bins)
        settled = drift <= settle_tol + floor
    else:
        drift, floor, settled = np.nan, np.nan, True
        out = dict(snr_db_y=np.nan, snr_db_u=np.nan, snr_db_bin_y=np.full(harmonics + 1, np.nan))
    return Conditioned(
        u=uo,
        y=yo,
        resampled=not integer,
        filled=n_filled,
        rejected="",
        clipped_u=False,
        clipped_y=False,
        drift=drift,
        drift_floor=float(floor),
        settled=bool(settled),
        **out,
    )
