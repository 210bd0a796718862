"""References: the named ones of the paper, user files (TOML), and the training class G learns on.

A reference is periodic in T0 = 1/f0; on the grid it is a packed feature vector (spectral.py). Named
references are given in display units (deg, mm) and converted to SI here, at the edge.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import qmc

from .errors import UserError
from .schemas import FrequencyGrid, ReferenceClass
from .spectral import analyse, sine_features

DEG = math.pi / 180.0
MM = 1e-3


@dataclass(frozen=True)
class Reference:
    name: str
    features: np.ndarray  # (2H+1,) SI, the reference's grid part
    waveform: callable  # t_s -> y_r(t) SI, the full reference (may have content off the grid)
    description: str

    def on_grid(self, grid: FrequencyGrid, t_s: np.ndarray) -> np.ndarray:
        from .spectral import synthesis_matrix

        return synthesis_matrix(grid.harmonics, 2 * np.pi * grid.f0_hz * t_s) @ self.features


def _sines(grid, name, comps, scale, unit, desc):
    """comps: (amplitude [display], freq [Hz], phase [rad])."""
    ks = [(grid.bin_of(f), a * scale, ph) for a, f, ph in comps]
    feats = sine_features(grid.harmonics, ks)

    def wave(t):
        return sum(a * scale * np.sin(2 * np.pi * f * t + ph) for a, f, ph in comps)

    return Reference(name, feats, wave, desc)


def _square(grid, name, amp_mm, f_hz, phase):
    n = 4096
    t = np.arange(n) / (n * grid.f0_hz)

    def wave(t):
        return amp_mm * MM * np.sign(np.sin(2 * np.pi * f_hz * t + phase))

    return Reference(
        name,
        analyse(wave(t)[None, :], grid.harmonics, 1)[0],
        wave,
        f"{amp_mm:g} sgn(sin(2 pi {f_hz:g} t + {phase / math.pi:g} pi)) mm",
    )


NAMED = {
    "friction": {
        "sin7deg": lambda g: _sines(
            g, "sin7deg", [(7.0, 1.0, 0.25 * math.pi)], DEG, "deg", "7 sin(2 pi t + 0.25 pi) deg"
        ),
        "sin10deg": lambda g: _sines(g, "sin10deg", [(10.0, 1.0, 0.0)], DEG, "deg", "10 sin(2 pi t) deg"),
    },
    "eha": {
        "twoharm": lambda g: _sines(
            g,
            "twoharm",
            [(50.0, 5.0, 0.5 * math.pi), (20.0, 10.0, math.pi)],
            MM,
            "mm",
            "50 sin(10 pi t + 0.5 pi) + 20 sin(20 pi t + pi) mm",
        ),
        "threeharm": lambda g: _sines(
            g,
            "threeharm",
            [(40.0, 5.0, 0.0), (20.0, 10.0, 0.0), (10.0, 20.0, 0.0)],
            MM,
            "mm",
            "40 sin(10 pi t) + 20 sin(20 pi t) + 10 sin(40 pi t) mm",
        ),
        "square45mm": lambda g: _square(g, "square45mm", 45.0, 5.0, 1.2 * math.pi),
    },
}


def named_reference(plant_kind: str, name: str, grid: FrequencyGrid) -> Reference:
    refs = NAMED.get(plant_kind, {})
    if name not in refs:
        raise UserError(
            f"unknown reference {name!r} for plant {plant_kind!r}; valid: {', '.join(refs)} (or --ref-file FILE)"
        )
    return refs[name](grid)


UNITS = {"rad": 1.0, "deg": DEG, "m": 1.0, "mm": MM}


def reference_from_file(path: Path, grid: FrequencyGrid) -> Reference:
    """A TOML reference: `[[component]] amplitude, unit, frequency_hz, phase_rad` or `[samples] unit, values`."""
    try:
        raw = tomllib.loads(Path(path).read_text())
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: malformed TOML ({exc})") from None
    except OSError as exc:
        raise UserError(f"cannot read reference file {path}: {exc.strerror}") from None
    name = raw.get("name", Path(path).stem)
    if "component" in raw:
        comps = []
        for i, c in enumerate(raw["component"]):
            try:
                a, f, ph = float(c["amplitude"]), float(c["frequency_hz"]), float(c.get("phase_rad", 0.0))
                unit = c.get("unit", "rad")
            except (KeyError, TypeError, ValueError) as exc:
                raise UserError(
                    f"{path}: component {i} needs amplitude, unit, frequency_hz, phase_rad ({exc})"
                ) from None
            if not all(map(math.isfinite, (a, f, ph))):
                raise UserError(
                    f"{path}: component {i} has a non-finite value (amplitude {a}, frequency {f}, phase {ph})"
                )
            if unit not in UNITS:
                raise UserError(f"{path}: component {i} unit {unit!r} unknown; use one of {', '.join(UNITS)}")
            try:
                grid.bin_of(f)
            except ValueError as exc:
                raise UserError(f"{path}: component {i}: {exc}") from None
            comps.append((a * UNITS[unit], f, ph))
        if not comps:
            raise UserError(f"{path}: no components given")
        return _sines(grid, name, comps, 1.0, "SI", f"{len(comps)} components from {path}")
    if "samples" in raw:
        s = raw["samples"]
        vals = np.asarray(s.get("values", []), dtype=float)
        unit = s.get("unit", "rad")
        if unit not in UNITS:
            raise UserError(f"{path}: samples unit {unit!r} unknown; use one of {', '.join(UNITS)}")
        if vals.size < 2 * grid.harmonics + 2:
            raise UserError(
                f"{path}: one period needs at least {2 * grid.harmonics + 2} samples to resolve "
                f"{grid.harmonics} harmonics; got {vals.size}"
            )
        if not np.isfinite(vals).all():
            raise UserError(f"{path}: samples contain NaN or inf at index {int(np.flatnonzero(~np.isfinite(vals))[0])}")
        vals = vals * UNITS[unit]
        feats = analyse(vals[None, :], grid.harmonics, 1)[0]
        n = vals.size

        def wave(t):
            idx = np.floor(np.mod(t * grid.f0_hz, 1.0) * n).astype(int) % n
            return vals[idx]

        return Reference(name, feats, wave, f"one period of {n} samples from {path}")
    raise UserError(f"{path}: give [[component]] entries or a [samples] table")


def reference_class_features(
    grid: FrequencyGrid, rc: ReferenceClass, n: int | None = None, seed: int | None = None
) -> np.ndarray:
    """Latin Hypercube draw of the reference class: (n, 2H+1) SI features.

    References are spread evenly over every subset of at most `max_extra` extra harmonics; within a
    subset the fundamental amplitude and phase and each extra's amplitude (U(0, decay A1 k1/k) or the DC
    range) and phase come from one Latin Hypercube.
    """
    n = n or rc.samples
    seed = rc.seed if seed is None else seed
    subsets = [s for r in range(rc.max_extra + 1) for s in itertools.combinations(rc.extra_harmonics, r)]
    per = np.full(len(subsets), n // len(subsets))
    per[: n % len(subsets)] += 1
    out = np.zeros((n, 2 * grid.harmonics + 1))
    row = 0
    for c, (sub, m) in enumerate(zip(subsets, per, strict=True)):
        if m == 0:
            continue
        d = 2 + sum(1 if k == 0 else 2 for k in sub)
        u = qmc.LatinHypercube(d=d, rng=np.random.default_rng(np.random.SeedSequence([seed, c]))).random(int(m))
        a1 = rc.amplitude[0] + (rc.amplitude[1] - rc.amplitude[0]) * u[:, 0]
        ph = rc.phase[0] + (rc.phase[1] - rc.phase[0]) * u[:, 1]
        rows = slice(row, row + m)
        k1 = rc.fundamental
        out[rows, 2 * k1 - 1] = a1 * np.sin(ph)
        out[rows, 2 * k1] = -a1 * np.cos(ph)
        j = 2
        for k in sub:
            if k == 0:
                out[rows, 0] = rc.dc_amplitude[0] + (rc.dc_amplitude[1] - rc.dc_amplitude[0]) * u[:, j]
                j += 1
                continue
            ak = rc.extra_decay * a1 * k1 / k * u[:, j]
            pk = rc.phase[0] + (rc.phase[1] - rc.phase[0]) * u[:, j + 1]
            out[rows, 2 * k - 1] = ak * np.sin(pk)
            out[rows, 2 * k] = -ak * np.cos(pk)
            j += 2
        row += m
    return out
