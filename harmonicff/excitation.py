"""Excitation design: every combination of active grid components, each filled by a Latin Hypercube.

For each combination of `min_components..max_components` active bins of the grid, a Latin Hypercube over
(amplitude, phase) of each active component (DC has no phase) is scaled to the recipe's ranges. The
design is deterministic from the seed: combination c draws from SeedSequence([seed, c]).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .schemas import Excitation, FrequencyGrid
from .spectral import from_complex


@dataclass(frozen=True)
class Design:
    """The design table: one row per signal; columns over grid bins (DC first)."""

    bins: np.ndarray  # (n_bins,) harmonic index of each column
    combination: np.ndarray  # (S,) index into `combinations`
    combinations: list[tuple[int, ...]]
    active: np.ndarray  # (S, n_bins) bool
    amplitude: np.ndarray  # (S, n_bins) float; DC column holds the signed DC value
    phase: np.ndarray  # (S, n_bins) rad (0 where inactive or DC)

    @property
    def size(self) -> int:
        return int(self.combination.shape[0])

    def features(self, harmonics: int) -> np.ndarray:
        """Packed input spectra (S, 2H+1) of the design's multisines A sin(k w0 t + phi)."""
        s = self.size
        dc = np.zeros(s)
        ck = np.zeros((s, harmonics), dtype=np.complex128)
        for j, k in enumerate(self.bins):
            a = np.where(self.active[:, j], self.amplitude[:, j], 0.0)
            if k == 0:
                dc += a
            else:
                ck[:, k - 1] += a * np.exp(1j * (self.phase[:, j] - np.pi / 2))
        return from_complex(dc, ck)


def combinations(grid: FrequencyGrid, exc: Excitation) -> list[tuple[int, ...]]:
    """All sets of active bins, smallest first, in lexicographic order."""
    out: list[tuple[int, ...]] = []
    for r in range(exc.min_components, exc.max_components + 1):
        out += list(itertools.combinations(grid.bins, r))
    return out


def design(grid: FrequencyGrid, exc: Excitation) -> Design:
    """Design table for the recipe's excitation; `exc.samples` signals spread evenly over combinations."""
    combos = combinations(grid, exc)
    bins = np.array(grid.bins)
    col = {int(k): j for j, k in enumerate(bins)}
    n_c = len(combos)
    per = np.full(n_c, exc.samples // n_c)
    per[: exc.samples % n_c] += 1
    s = exc.samples
    active = np.zeros((s, len(bins)), dtype=bool)
    amp = np.zeros((s, len(bins)))
    phase = np.zeros((s, len(bins)))
    combination = np.repeat(np.arange(n_c), per)
    from scipy.stats import qmc  # here, not at import: scipy.stats costs a CLI command ~1 s to import

    row = 0
    for c, (combo, n) in enumerate(zip(combos, per, strict=True)):
        if n == 0:
            continue
        dims = sum(1 if k == 0 else 2 for k in combo)
        lhs = qmc.LatinHypercube(d=dims, rng=np.random.default_rng(np.random.SeedSequence([exc.seed, c])))
        u01 = lhs.random(int(n))
        d = 0
        rows = slice(row, row + n)
        for k in combo:
            j = col[k]
            active[rows, j] = True
            lo, hi = exc.dc_amplitude if k == 0 else exc.ac_amplitude
            amp[rows, j] = lo + (hi - lo) * u01[:, d]
            d += 1
            if k != 0:
                plo, phi = exc.phase
                phase[rows, j] = plo + (phi - plo) * u01[:, d]
                d += 1
        row += n
    return Design(bins=bins, combination=combination, combinations=combos, active=active, amplitude=amp, phase=phase)
