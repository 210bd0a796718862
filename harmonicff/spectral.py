"""Spectra at the grid bins: one packing convention, written down once.

Feature vector of a signal on the grid (length 2H + 1):

    [DC, Re c_1, Im c_1, Re c_2, Im c_2, ..., Re c_H, Im c_H]

with the signal  x(t) = DC + sum_k Re(c_k exp(j k w0 t)) = DC + sum_k (Re c_k cos(k w0 t) - Im c_k sin(k w0 t)),
so |c_k| is the amplitude of the k-th sine:  A sin(k w0 t + phi)  <->  c_k = A exp(j (phi - pi/2)),
i.e. Re c_k = A sin(phi), Im c_k = -A cos(phi).

Over P whole periods of N samples each, c_k = 2 X[k P] / (P N) and DC = X[0] / (P N) where X is the DFT:
exact (no window, no leakage) for every signal that is periodic in the period.
"""

from __future__ import annotations

import numpy as np
import torch


def synthesis_matrix(harmonics: int, phase_rad: np.ndarray) -> np.ndarray:
    """Matrix B (len(phase), 2H+1) with x = B @ features, at phases w0 t (rad) of the fundamental."""
    th = np.asarray(phase_rad, dtype=np.float64)
    cols = [np.ones_like(th)]
    for k in range(1, harmonics + 1):
        cols += [np.cos(k * th), -np.sin(k * th)]
    return np.stack(cols, axis=-1)


def synthesise(features: np.ndarray, harmonics: int, samples_per_period: int, periods: int = 1) -> np.ndarray:
    """Time signal (..., periods * samples_per_period) of packed features (..., 2H+1)."""
    th = 2 * np.pi * np.arange(periods * samples_per_period) / samples_per_period
    return np.asarray(features) @ synthesis_matrix(harmonics, th).T


CHUNK_SAMPLES = 2**22  # float64 samples synthesised at a time (32 MB), whatever the number of signals


def _chunk_rows(samples_per_period: int) -> int:
    return max(1, CHUNK_SAMPLES // samples_per_period)


def peak_amplitudes(features: np.ndarray, harmonics: int) -> np.ndarray:
    """max_t |x(t)| of each periodic signal of packed features (N, 2H+1) [the features' unit].

    Sampled at 64 (H + 1) points per period (`synthesise`): the true peak is at most 1 - cos(pi / 64),
    0.12 %, above it (a sinusoid sampled 64 times per its own period). Synthesised 32 MB at a time, so
    millions of signals need no more memory than that."""
    features = np.atleast_2d(np.asarray(features, dtype=np.float64))
    n = 64 * (harmonics + 1)
    rows = _chunk_rows(n)
    out = np.empty(features.shape[0])
    for i in range(0, features.shape[0], rows):
        out[i : i + rows] = np.abs(synthesise(features[i : i + rows], harmonics, n)).max(axis=1)
    return out


def sampled_peak_margin(harmonics: int, samples_per_period: int) -> float:
    """The share of a periodic signal's true peak that its largest sample is sure to reach [-].

    For any real signal of H harmonics, max_t |x(t)| <= max_i |x(t_i)| / margin on N evenly spaced samples
    a period, margin = 1 - (pi H / N)^2 / 2: at the peak x' = 0 and |x''| <= H^2 max|x| (Bernstein's
    inequality, twice), and a sample lies within half a spacing, pi / N of the fundamental's phase. So a
    signal whose samples stay under margin * limit stays under the limit between them too, at any rate it
    is played."""
    x = np.pi * harmonics / samples_per_period
    if x * x >= 1.0:
        raise ValueError(f"{samples_per_period} samples a period are too few to bound {harmonics} harmonics' peak")
    return 1.0 - 0.5 * x * x


def limit_swing(u: torch.Tensor, basis: torch.Tensor, safe: torch.Tensor) -> torch.Tensor:
    """Packed signals u (..., 2H+1) whose samples `basis @ u` (basis: `synthesis_matrix`, (N, 2H+1)) reach
    past `safe` brought under it: the AC part scaled by one factor per signal, as little as that takes,
    the DC kept (an offset such as a vertical axis's gravity load holds the plant; it is not part of the
    swing); a signal whose DC alone is at `safe` is scaled whole. Differentiable (G trains through it): a
    divisor that is not used is 1, so no inf, and no NaN gradient, is made where a sample is zero or of
    the other sign. The one rule for G's constraint layer and a campaign's proposals."""
    dc = u[..., :1]
    ac = u[..., 1:] @ basis[:, 1:].T  # (..., N) the AC part's samples
    one = torch.ones_like(ac)
    up = torch.where(ac > 0, (safe - dc) / torch.where(ac > 0, ac, one), torch.inf)  # |dc + s ac| <= safe
    down = torch.where(ac < 0, (safe + dc) / torch.where(ac < 0, -ac, one), torch.inf)
    factor = torch.clamp(torch.minimum(up, down).amin(-1, keepdim=True), max=1.0)
    kept = torch.cat([dc, u[..., 1:] * factor], dim=-1)
    peak = (dc + ac).abs().amax(-1, keepdim=True)  # the samples themselves: basis' first column is ones
    whole = u * torch.clamp(safe / peak.clamp(min=1e-30), max=1.0)
    return torch.where(dc.abs() < safe, kept, whole)


def scale_under_peak(features: np.ndarray, harmonics: int, limit: float) -> tuple[np.ndarray, np.ndarray]:
    """Each signal of packed features (N, 2H+1) whose peak |x(t)| could exceed `limit` [the features'
    unit] brought under it, its true peak (not only a sampled one) at most the limit (`limit_swing` on
    64 (H + 1) samples a period under limit times `sampled_peak_margin`); the others unchanged, bit for
    bit. Returns the signals and a boolean mask (N,) of those changed."""
    features = np.atleast_2d(np.asarray(features, dtype=np.float64))
    n = 64 * (harmonics + 1)
    safe = torch.tensor(limit * sampled_peak_margin(harmonics, n), dtype=torch.float64)
    over = peak_amplitudes(features, harmonics) > float(safe)
    basis = torch.as_tensor(synthesis_matrix(harmonics, 2 * np.pi * np.arange(n) / n))
    out = features.copy()
    idx = np.flatnonzero(over)
    rows = _chunk_rows(n)
    for i in range(0, len(idx), rows):
        part = idx[i : i + rows]
        out[part] = limit_swing(torch.as_tensor(out[part]), basis, safe).numpy()
    return out, over


def analyse(x, harmonics: int, periods: int):
    """Packed features (..., 2H+1) of x (..., periods * N) recorded over whole periods; numpy, or torch
    (any device, x's dtype)."""
    torch_in = isinstance(x, torch.Tensor)
    x = x if torch_in else np.asarray(x, dtype=np.float64)
    m = x.shape[-1]
    if m % periods:
        raise ValueError(f"{m} samples do not split into {periods} whole periods")
    if harmonics * periods >= m / 2:
        raise ValueError(f"{m // periods} samples per period cannot resolve {harmonics} harmonics (Nyquist)")
    spec = (torch.fft.rfft(x, dim=-1) if torch_in else np.fft.rfft(x, axis=-1)) / m
    shape = x.shape[:-1] + (2 * harmonics + 1,)
    out = x.new_empty(shape) if torch_in else np.empty(shape, dtype=np.float64)
    out[..., 0] = spec[..., 0].real
    ck = 2.0 * spec[..., periods : harmonics * periods + 1 : periods]
    out[..., 1::2] = ck.real
    out[..., 2::2] = ck.imag
    return out


def averaged_coefficient_variance(x: np.ndarray, harmonics: int, periods: int) -> np.ndarray:
    """Variance of each packed feature of `analyse(x, harmonics, periods)` that noise alone explains.

    Estimated from the record itself: the scatter of each period's own coefficients about their mean
    (unbiased, over `periods`), divided by `periods` (the average's variance). A periodic steady state
    scatters only by its noise; white noise of variance s^2 on N samples a period gives s^2 / (N P) on
    the DC and 2 s^2 / (N P) on each cosine and sine coefficient.

    Parameters
    ----------
    x : (..., periods * N) a signal over whole periods [its unit]
    harmonics : H of the grid
    periods : P >= 2 (one period shows no scatter)

    Returns
    -------
    np.ndarray : (..., 2H+1) [unit^2]
    """
    if periods < 2:
        raise ValueError(f"the noise of an average needs at least 2 periods, got {periods}")
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-1] % periods:
        raise ValueError(f"{x.shape[-1]} samples do not split into {periods} whole periods")
    n = x.shape[-1] // periods
    return variance_of_the_average(analyse(x.reshape(x.shape[:-1] + (periods, n)), harmonics, 1))


def variance_of_the_average(per_period: np.ndarray) -> np.ndarray:
    """(..., F) variance of the mean over axis -2 of `per_period` (..., P, F), P >= 2 samples of each
    feature (a period's coefficients each), from their own scatter (unbiased) [unit^2]."""
    return per_period.var(axis=-2, ddof=1) / per_period.shape[-2]


def grid_energy(features: np.ndarray) -> np.ndarray:
    """Mean square of the on-grid part of a signal: DC^2 + sum |c_k|^2 / 2 (Parseval)."""
    f = np.asarray(features)
    return f[..., 0] ** 2 + 0.5 * np.sum(f[..., 1:] ** 2, axis=-1)


def offgrid_energy_fraction(x: np.ndarray, features: np.ndarray) -> np.ndarray:
    """Share of the signal's mean square that lies outside the grid bins (0 = all on the grid)."""
    total = np.mean(np.asarray(x, dtype=np.float64) ** 2, axis=-1)
    frac = 1.0 - grid_energy(features) / np.where(total > 0, total, 1.0)
    return np.where(total > 0, np.clip(frac, 0.0, 1.0), 0.0)


def to_complex(features):
    """(DC, c[..., H]) from packed features; numpy or torch."""
    if isinstance(features, torch.Tensor):
        return features[..., 0], torch.complex(features[..., 1::2], features[..., 2::2])
    f = np.asarray(features)
    return f[..., 0], f[..., 1::2] + 1j * f[..., 2::2]


def from_complex(dc, ck) -> np.ndarray:
    """Packed features from a DC value and complex coefficients c_1..c_H (numpy)."""
    dc = np.asarray(dc, dtype=np.float64)
    ck = np.asarray(ck)
    out = np.empty(dc.shape + (2 * ck.shape[-1] + 1,))
    out[..., 0] = dc
    out[..., 1::2] = ck.real
    out[..., 2::2] = ck.imag
    return out


def bin_amplitudes(features, eps: float = 0.0):
    """Amplitude per bin (..., H+1): |DC| then |c_k|; numpy or torch. `eps` (torch) is added under the
    square root, so that the gradient at a zero component is finite."""
    if isinstance(features, torch.Tensor):
        power = features[..., 1::2] ** 2 + features[..., 2::2] ** 2
        ac = torch.sqrt(power + eps if eps else power)
        return torch.cat([features[..., :1].abs(), ac], dim=-1)
    f = np.asarray(features)
    return np.concatenate([np.abs(f[..., :1]), np.hypot(f[..., 1::2], f[..., 2::2])], axis=-1)


def sine_features(harmonics: int, components: list[tuple[int, float, float]], dc: float = 0.0) -> np.ndarray:
    """Packed features of dc + sum A sin(k w0 t + phi) for components (k, A, phi)."""
    f = np.zeros(2 * harmonics + 1)
    f[0] = dc
    for k, a, phi in components:
        if k == 0:
            f[0] += a
            continue
        f[2 * k - 1] += a * np.sin(phi)
        f[2 * k] += -a * np.cos(phi)
    return f


RESOLVED_STANDARD_ERRORS = 3.0  # white noise alone lifts a harmonic's amplitude past this about once in 8 000


def resolved_peak(
    features: np.ndarray,
    features_se: np.ndarray,
    always: int,
    samples_per_period: int,
    threshold: float = RESOLVED_STANDARD_ERRORS,
) -> tuple[float, int, float]:
    """max_t |x(t)| of a periodic signal measured as the mean of several periods' spectra, over the
    harmonics the measurement resolves [the features' unit], how many above `always` it kept [-], and the
    standard error of x at the peak's sample from the kept harmonics' [the features' unit] (the noise of
    the figure, the argmax taken as fixed).

    Harmonics 0..`always` (the grid's) are kept whatever their size; each harmonic above them only where
    its amplitude exceeds `threshold` times its standard error (`features_se`, packed like `features`, the
    spread between the periods over sqrt(periods)): a record's noise spreads over every harmonic up to
    Nyquist, so the max over its samples is mostly the noise, while the content a plant puts above the
    grid stands out of it in a few harmonics.

    Parameters
    ----------
    features : packed features (2K+1,) of the signal, K harmonics [unit]
    features_se : their standard errors (2K+1,) [unit]
    always : the harmonics kept whatever their size (0 <= always <= K) [-]
    samples_per_period : samples of the period synthesised (> 2K) [-]
    threshold : standard errors a harmonic above `always` must exceed [-]
    """
    f = np.asarray(features, dtype=np.float64)
    se = np.asarray(features_se, dtype=np.float64)
    k_max = (f.shape[-1] - 1) // 2
    amplitude, amplitude_se = bin_amplitudes(f), np.hypot(se[1::2], se[2::2])
    keep = np.arange(1, k_max + 1) <= always
    keep |= amplitude[1:] > threshold * amplitude_se
    kept, kept_se = f.copy(), se.copy()
    for packed in (kept, kept_se):
        packed[1::2] *= keep
        packed[2::2] *= keep
    x = synthesise(kept, k_max, samples_per_period)
    at = int(np.argmax(np.abs(x)))
    row = synthesis_matrix(k_max, np.array([2 * np.pi * at / samples_per_period]))[0]  # x[at] = row @ kept
    return float(np.abs(x[at])), int(np.sum(keep[always:])), float(np.sqrt(np.sum((row * kept_se) ** 2)))
