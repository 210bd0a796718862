"""References: the named ones of the paper, user files (TOML or CSV), and the training class G learns on.

A reference is periodic in T0 = 1/f0; on the grid it is a packed feature vector (spectral.py). Named
references are given in display units (deg, mm) and converted to SI here, at the edge.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import UserError
from .recipes import read_text_file, read_toml
from .schemas import FrequencyGrid, ReferenceClass
from .spectral import analyse, sine_features, synthesis_matrix
from .units import factor

DEG = math.pi / 180.0
MM = 1e-3


@dataclass(frozen=True)
class Reference:
    """A periodic reference: its name, its grid features [SI, packed] and, if it has one, its full waveform."""

    name: str
    features: np.ndarray  # (2H+1,) SI, the reference's grid part
    waveform: Callable[[np.ndarray], np.ndarray]  # t_s -> y_r(t) SI, the full reference (may be off the grid)
    description: str

    def on_grid(self, grid: FrequencyGrid, t_s: np.ndarray) -> np.ndarray:
        """The reference's grid part at times `t_s` [s], SI."""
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
    """A named reference of a plant kind (sin10deg, square45mm, ...) on a grid."""
    refs = NAMED.get(plant_kind, {})
    if not refs:
        raise UserError(f"plant kind {plant_kind!r} has no named references ({name!r} given): use --ref-file FILE")
    if name not in refs:
        raise UserError(
            f"unknown reference {name!r} for plant {plant_kind!r}; valid: {', '.join(refs)} (or --ref-file FILE)"
        )
    return refs[name](grid)


def task_reference(plant_kind: str, grid: FrequencyGrid, output_unit: str, ref_name: str | None, ref_file) -> Reference:
    """The reference a stage designs for: a named one of the plant kind, else the user's file (TOML or CSV)."""
    if ref_name is not None:
        return named_reference(plant_kind, ref_name, grid)
    return reference_from_file(ref_file, grid, output_unit)


MAX_AMPLITUDE_SI = 1e6  # rad or m: beyond this a "reference" is a typo, and its squares overflow
MAX_REFERENCE_BYTES = 64 * 2**20
MAX_NAME = 200


def _number(v, what: str) -> float:
    """A finite number from a TOML value (bool and text refused); UserError naming `what`."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise UserError(f"{what} must be a number, got {v!r:.60}")
    v = float(v)
    if not math.isfinite(v):
        raise UserError(f"{what} is non-finite ({v}): give a finite number")
    return v


def reference_name(raw: dict, path: Path) -> str:
    """The reference's name: plain text (no control characters), at most MAX_NAME characters."""
    name = raw.get("name", Path(path).stem)
    if not isinstance(name, str) or not name.strip():
        raise UserError(f"{path}: name must be a non-empty string, got {name!r:.60}")
    if len(name) > MAX_NAME or any(not c.isprintable() for c in name):
        raise UserError(f"{path}: name must be printable text of at most {MAX_NAME} characters")
    return name


REFERENCE_FILE_EXAMPLE = (
    'name = "my_task", [samples] unit = "deg", values = [0.0, 0.31, ...] (one period, evenly sampled), '
    'or [[component]] amplitude = 7.0, unit = "deg", frequency_hz = 1.0, phase_rad = 0.0; or a CSV file '
    "t_s,y_deg of one period"
)


def reference_from_file(path: Path, grid: FrequencyGrid, output_unit: str = "rad") -> Reference:
    """A user's reference file: TOML (`[[component]] amplitude, unit, frequency_hz, phase_rad` or
    `[samples] unit, values`), or a `.csv` of one period (`reference_from_csv`).

    Amplitudes and samples are converted from their unit to the plant's `output_unit` (same dimension
    only). Every malformed value is refused with a UserError naming the file and the field.
    """
    if Path(path).suffix.lower() == ".csv":
        return reference_from_csv(Path(path), grid, output_unit)
    raw = read_toml(Path(path), "reference file", MAX_REFERENCE_BYTES, REFERENCE_FILE_EXAMPLE)
    name = reference_name(raw, path)
    unknown = set(raw) - {"name", "component", "samples", "description"}
    if unknown:
        raise UserError(f"{path}: unknown key(s) {sorted(unknown)}; a reference has name, [[component]] or [samples]")
    if "component" in raw and "samples" in raw:
        raise UserError(f"{path}: give [[component]] entries or a [samples] table, not both")
    if "component" in raw:
        return _components_reference(raw["component"], name, grid, output_unit, path)
    if "samples" in raw:
        s = raw["samples"]
        if not isinstance(s, dict):
            raise UserError(f'{path}: samples must be a table: [samples] unit = "mm", values = [...]')
        extra = set(s) - {"unit", "values"}
        if extra:
            raise UserError(f"{path}: [samples] has unknown key(s) {sorted(extra)}; give unit and values")
        values = s.get("values")
        if not isinstance(values, list) or any(isinstance(v, bool) or not isinstance(v, int | float) for v in values):
            raise UserError(f"{path}: samples.values must be a flat list of numbers (one period, evenly sampled)")
        k = factor(s.get("unit", output_unit), output_unit, f"{path}: samples.unit")
        return _sampled_reference(np.asarray(values, dtype=float), k, name, grid, output_unit, path)
    raise UserError(f"{path}: give [[component]] entries or a [samples] table")


def _components_reference(comps_raw, name: str, grid: FrequencyGrid, output_unit: str, path) -> Reference:
    """A reference of `[[component]]` entries (amplitude, unit, frequency_hz, phase_rad)."""
    if not isinstance(comps_raw, list) or not all(isinstance(c, dict) for c in comps_raw):
        raise UserError(f"{path}: component must be an array of tables ([[component]] entries)")
    comps = []
    for i, c in enumerate(comps_raw):
        where = f"{path}: component {i}"
        extra = set(c) - {"amplitude", "unit", "frequency_hz", "phase_rad"}
        if extra or "amplitude" not in c or "frequency_hz" not in c:
            raise UserError(
                f"{where} needs amplitude, unit, frequency_hz, phase_rad"
                + (f" (unknown: {sorted(extra)})" if extra else "")
            )
        a = _number(c["amplitude"], f"{where}: amplitude")
        f = _number(c["frequency_hz"], f"{where}: frequency_hz")
        ph = _number(c.get("phase_rad", 0.0), f"{where}: phase_rad")
        k = factor(c.get("unit", output_unit), output_unit, f"{where}: unit")
        if abs(a * k) > MAX_AMPLITUDE_SI:
            raise UserError(f"{where}: amplitude {a:g} is beyond {MAX_AMPLITUDE_SI:g} {output_unit}")
        try:
            grid.bin_of(f)
        except ValueError as exc:
            raise UserError(f"{where}: {exc}") from None
        comps.append((a * k, f, ph))
    if not comps:
        raise UserError(f"{path}: no components given")
    return _sines(grid, name, comps, 1.0, "SI", f"{len(comps)} components from {path}")


def _sampled_reference(
    vals: np.ndarray, k: float, name: str, grid: FrequencyGrid, output_unit: str, path, what: str = "samples"
) -> Reference:
    """A reference of one period of evenly spaced samples `vals` [their unit], `k` their unit's factor to
    `output_unit`; the waveform holds each sample until the next."""
    if vals.size < 2 * grid.harmonics + 2:
        raise UserError(
            f"{path}: one period needs at least {2 * grid.harmonics + 2} samples to resolve "
            f"{grid.harmonics} harmonics; got {vals.size}"
        )
    if not np.isfinite(vals).all():
        raise UserError(f"{path}: {what} contain NaN or inf at index {int(np.flatnonzero(~np.isfinite(vals))[0])}")
    if np.max(np.abs(vals)) * k > MAX_AMPLITUDE_SI:
        raise UserError(f"{path}: {what} reach {np.max(np.abs(vals)):g}, beyond {MAX_AMPLITUDE_SI:g} {output_unit}")
    vals = vals * k
    feats = analyse(vals[None, :], grid.harmonics, 1)[0]
    n = vals.size

    def wave(t):
        idx = np.floor(np.mod(t * grid.f0_hz, 1.0) * n).astype(int) % n
        return vals[idx]

    return Reference(name, feats, wave, f"one period of {n} samples from {path}")


# a plain decimal number: float() alone also takes "nan", "inf", "1_000" and surrounding blanks
CSV_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")
CSV_HEADER = re.compile(r"y_(.+)")
CSV_TIME_TOL = 1e-6  # relative: times written to 12 digits keep far inside it, a wrong step does not


def reference_from_csv(path: Path, grid: FrequencyGrid, output_unit: str = "rad") -> Reference:
    """A reference as a CSV of one period: a header `t_s,y_<unit>` (e.g. `t_s,y_deg`, `t_s,y_mm`), then rows
    of time [s] and value, evenly spaced from t = 0, the period's end (t = 1/f0) left out; named after the
    file (`reference_name`: printable, at most MAX_NAME characters).

    Parameters
    ----------
    path : the .csv file (UTF-8, at most MAX_REFERENCE_BYTES)
    grid : the harmonic grid the reference must be periodic on (its period 1/f0 [s])
    output_unit : the plant's output unit, which the values are converted to [e.g. 'rad', 'm']

    Returns
    -------
    Reference : as a TOML `[samples]` file of the same values gives, bit for bit
    """
    text = read_text_file(path, "reference file", MAX_REFERENCE_BYTES)
    text = text.removeprefix("\ufeff")  # the byte-order mark spreadsheet programs put before UTF-8 CSV
    # blank lines are passed over; every message names the line of the file itself
    lines = [(i, ln.strip()) for i, ln in enumerate(text.splitlines(), start=1) if ln.strip()]
    if not lines:
        raise UserError(f"{path}: empty; a CSV reference is a header t_s,y_<unit> and one period of rows")
    head = [c.strip() for c in lines[0][1].split(",")]
    unit_match = CSV_HEADER.fullmatch(head[1]) if len(head) == 2 and head[0] == "t_s" else None
    if unit_match is None:
        raise UserError(
            f"{path}: the header is {lines[0][1][:80]!r}; a CSV reference starts with t_s,y_<unit>, e.g. t_s,y_deg"
        )
    k = factor(unit_match.group(1), output_unit, f"{path}: the unit of {head[1]}")
    rows = []
    for i, ln in lines[1:]:
        cells = [c.strip() for c in ln.split(",")]
        if len(cells) != 2 or not all(CSV_NUMBER.fullmatch(c) for c in cells):
            raise UserError(f"{path}: line {i} is {ln[:80]!r}; each row is two plain numbers, t_s and the value")
        rows.append((float(cells[0]), float(cells[1])))
    t, vals = np.array(rows, dtype=float).reshape(-1, 2).T
    line_of = [i for i, _ in lines[1:]]
    if not np.isfinite(t).all():
        raise UserError(f"{path}: a time overflows at line {line_of[int(np.flatnonzero(~np.isfinite(t))[0])]}")
    _check_one_period(t, grid.period_s, path, line_of)
    return _sampled_reference(vals, k, reference_name({}, path), grid, output_unit, path, "the values")


def _check_one_period(t: np.ndarray, period_s: float, path, line_of: list[int]) -> None:
    """UserError unless the times t [s] (row r at the file's line line_of[r]) are evenly spaced from 0 and
    cover one period of `period_s`."""
    if t.size < 2:
        raise UserError(f"{path}: {t.size} row(s); one period of evenly spaced rows is needed")
    dt = t[1] - t[0]
    if abs(t[0]) > CSV_TIME_TOL * period_s or dt <= 0:
        raise UserError(f"{path}: the times must rise evenly from t_s = 0; they start {t[0]:g}, {t[1]:g}")
    steps = np.diff(t)
    bad = np.flatnonzero(np.abs(steps - dt) > CSV_TIME_TOL * dt)
    if bad.size:
        j = int(bad[0])
        raise UserError(
            f"{path}: the times are not evenly spaced: {t[j]:.12g} to {t[j + 1]:.12g} s at line {line_of[j + 1]} "
            f"against a step of {dt:.12g} s; resample the reference onto an even step"
        )
    n = t.size
    if abs((n - 1) * dt - period_s) <= CSV_TIME_TOL * period_s:
        raise UserError(
            f"{path}: the last row is t_s = {t[-1]:.12g}, the period's end ({period_s:g} s), which is the first "
            f"row again: leave it out"
        )
    if abs(n * dt - period_s) > CSV_TIME_TOL * period_s:
        raise UserError(
            f"{path}: {n} rows {dt:.12g} s apart span {n * dt:.12g} s; the grid's period is {period_s:g} s "
            f"(f0 = {1 / period_s:g} Hz): give one period"
        )


def arcsine_quantile(u: np.ndarray) -> np.ndarray:
    """The arcsine law's quantile on [0, 1], (1 - cos(pi u)) / 2: uniform u in, points that crowd both ends
    of the interval out, with density 1 / (pi sqrt(x (1 - x))) (the Chebyshev nodes' law)."""
    return 0.5 * (1.0 - np.cos(np.pi * u))


def reference_class_features(
    grid: FrequencyGrid,
    rc: ReferenceClass,
    n: int | None = None,
    seed: int | None = None,
    density: str = "uniform",
) -> np.ndarray:
    """Latin Hypercube draw of the reference class: (n, 2H+1) SI features.

    References are spread evenly over every subset of at most `max_extra` extra harmonics; within a
    subset the fundamental amplitude and phase and each extra's amplitude (U(0, decay A1 k1/k) or the DC
    range) and phase come from one Latin Hypercube. With `density = "arcsine"` every amplitude
    coordinate (the fundamental's, each extra's share of its bound, the DC) goes through
    `arcsine_quantile` first, so the class's edges (its largest and smallest references, each extra at
    its bound) are drawn more often; phases stay uniform (a circle has no edge).
    """
    if density not in ("uniform", "arcsine"):
        raise ValueError(f"density must be 'uniform' or 'arcsine', got {density!r}")
    n = n or rc.samples
    seed = rc.seed if seed is None else seed
    subsets = [s for r in range(rc.max_extra + 1) for s in itertools.combinations(rc.extra_harmonics, r)]
    per = np.full(len(subsets), n // len(subsets))
    per[: n % len(subsets)] += 1
    out = np.zeros((n, 2 * grid.harmonics + 1))
    from scipy.stats import qmc  # here, not at import: scipy.stats costs a CLI command ~1 s to import

    row = 0
    for c, (sub, m) in enumerate(zip(subsets, per, strict=True)):
        if m == 0:
            continue
        d = 2 + sum(1 if k == 0 else 2 for k in sub)
        u = qmc.LatinHypercube(d=d, rng=np.random.default_rng(np.random.SeedSequence([seed, c]))).random(int(m))
        if density == "arcsine":  # the amplitude coordinates: the fundamental's (0), then each extra's first
            cols, j = [0], 2
            for k in sub:
                cols.append(j)
                j += 1 if k == 0 else 2
            u[:, cols] = arcsine_quantile(u[:, cols])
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
