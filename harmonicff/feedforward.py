"""A designed feedforward: one period of the input for one reference, as a controller plays it.

`Feedforward` holds the input's grid features and what it was made for; `waveform(rate_hz)` samples one
period, and `to_csv`, `to_mat`, `to_c_header` write it for a controller, MATLAB/Simulink or a C table.
`plot()` draws the input and the reference over one period. It reads no store: `harmonicff.design`
(and `harmonicff export`) make one from a generator or a refine artifact.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import UserError
from .references import Reference
from .schemas import FrequencyGrid
from .spectral import synthesis_matrix

MAX_SAMPLES = 1_000_000  # one period; a controller's table is kB, and 1e6 rows is already a 40 MB CSV
SAFE = re.compile(r"[^A-Za-z0-9 _.,:+=()/-]")


def c_comment_text(text: str, limit: int = 120) -> str:
    """Text that is safe inside a C block comment: a fixed alphabet without `*`, newline or `?`, so it
    cannot close the comment, start a directive or form a trigraph."""
    return SAFE.sub("_", str(text))[:limit]


def require_sample_rate(rate_hz: float) -> None:
    """UserError unless `rate_hz` (--rate) is a finite sample rate > 0 [Hz]."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise UserError(f"--rate must be a finite sample rate > 0 [Hz], got {rate_hz}")


# the input's peak over the training inputs' largest above which export warns: the 0.12 % by which
# spectral.peak_amplitudes may read a peak low, and a margin, are not a plant driven beyond its data
PEAK_BEYOND_DATA_WARNED = 1.01
# the actuator limit is kept on 256 samples a period (nets.ConstraintLayer); between them a waveform can
# reach higher, by about 1 - cos(pi k / 256) for harmonic k, and export says so above this share
PEAK_LIMIT_TOLERANCE = 1e-4


def csv_column(name: str, unit: str) -> str:
    """A CSV header cell naming a column and its unit, `name_unit` (u_V, y_mm), quoted as CSV quotes a
    cell when the unit holds a comma or a quote; `name` alone for no unit, or one with a line break or
    another character that is not printable (a python plant's own unit string)."""
    if not unit or not unit.isprintable():
        return name
    cell = f"{name}_{unit}"
    return '"' + cell.replace('"', '""') + '"' if any(c in cell for c in ',"') else cell


@dataclass
class Feedforward:
    """The feedforward input for one reference [SI inside].

    Attributes
    ----------
    reference : the reference tracked (its grid features [SI output unit, packed])
    u_features : the input's packed grid features (2H+1,) [input unit]
    grid : the harmonic grid both live on
    input_unit, output_unit : the input's unit and the output's SI unit (e.g. 'V', 'rad')
    display_unit, display_scale : report unit of the output and y[display] = y[SI] * display_scale
    plant : the recipe's name
    source : the artifact the input comes from, 'stage key' (a generator, or a refine)
    metrics : validate's figures for this input and reference ({} if it was never validated)
    data_peak_input : the largest peak |u(t)| among the inputs the surrogate was trained on [input unit]
        (None: a surrogate made before it was recorded): how hard the plant was driven while it was learnt
    peak_limit : the generator's actuator limit on peak |u(t)| [input unit] (None: none given); G, the
        polish and refine keep to it on 256 samples a period
    """

    reference: Reference
    u_features: np.ndarray
    grid: FrequencyGrid
    input_unit: str
    output_unit: str
    display_unit: str
    display_scale: float
    plant: str
    source: str
    metrics: dict = field(default_factory=dict)
    data_peak_input: float | None = None
    peak_limit: float | None = None

    def peak_input(self, rate_hz: float) -> float:
        """max |u| of one period sampled at `rate_hz` [input unit]: the largest value a controller playing
        the table at that rate sends to the actuator."""
        return float(np.max(np.abs(self.waveform(rate_hz)[1])))

    def samples_per_period(self, rate_hz: float) -> int:
        """Samples in one period at `rate_hz` [Hz]; UserError unless a whole number between twice the
        highest grid frequency and MAX_SAMPLES."""
        require_sample_rate(rate_hz)
        g = self.grid
        n = rate_hz * g.period_s
        if n > MAX_SAMPLES:
            raise UserError(
                f"--rate {rate_hz:g} Hz gives {n:.6g} samples per period, more than {MAX_SAMPLES:,}: a controller "
                f"plays one period from a table; use a lower rate"
            )
        if abs(n - round(n)) > 1e-9 * max(n, 1):
            raise UserError(
                f"--rate {rate_hz:g} Hz does not give a whole number of samples per period ({g.period_s:g} s): "
                f"use a multiple of f0 = {g.f0_hz:g} Hz, e.g. {round(max(n, 1)) * g.f0_hz:g} Hz"
            )
        n = int(round(n))
        if n < 2 * g.harmonics + 2:
            raise UserError(
                f"--rate {rate_hz:g} Hz is below twice the highest grid frequency; use at least "
                f"{(2 * g.harmonics + 2) * g.f0_hz:g} Hz"
            )
        return n

    def _basis(self, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
        t = np.arange(self.samples_per_period(rate_hz)) / rate_hz
        return t, synthesis_matrix(self.grid.harmonics, 2 * np.pi * self.grid.f0_hz * t)

    def waveform(self, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
        """One period of the input: (t [s], u [input unit]) at `rate_hz`, t from 0."""
        t, basis = self._basis(rate_hz)
        return t, basis @ self.u_features

    def reference_waveform(self, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
        """One period of the reference's grid part: (t [s], y_ref [SI output unit])."""
        t, basis = self._basis(rate_hz)
        return t, basis @ self.reference.features

    def to_csv(self, path: Path, rate_hz: float) -> Path:
        """Write one period as rows of t [s] and u [input unit] (u to 17 significant digits) under the header
        `t_s,u_<unit>` (`t_s,u_V`), as a CSV reference's `t_s,y_<unit>` names its unit (`csv_column`)."""
        t, u = self.waveform(rate_hz)
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(f"t_s,{csv_column('u', self.input_unit)}\n")
            for ti, x in zip(t, u, strict=True):
                fh.write(f"{ti:.12g},{x:.17g}\n")
        return Path(path)

    def to_mat(self, path: Path, rate_hz: float) -> Path:
        """Write one period as a MATLAB file (scipy.io.savemat, format 5): column vectors t [s],
        u [input unit], y_ref [SI output unit]; scalars rate_hz, f0_hz; strings for the units, the
        plant, the reference and the source; `metrics` a struct of validate's numbers and strings."""
        import scipy.io

        t, u = self.waveform(rate_hz)
        _, y_ref = self.reference_waveform(rate_hz)
        flat = {k: v for k, v in self.metrics.items() if isinstance(v, (int, float, str)) and not isinstance(v, bool)}
        scipy.io.savemat(
            path,
            {
                "t": t[:, None],
                "u": u[:, None],
                "y_ref": y_ref[:, None],
                "u_unit": self.input_unit,
                "y_unit": self.output_unit,
                "rate_hz": float(rate_hz),
                "f0_hz": float(self.grid.f0_hz),
                "plant": self.plant,
                "reference": self.reference.name,
                "source": self.source,
                "metrics": flat,
            },
            do_compression=True,
            oned_as="column",
        )
        return Path(path)

    def to_c_header(self, path: Path, rate_hz: float) -> Path:
        """Write a C header with one period as a `static const float harmonicff_u[]` lookup table."""
        _, u = self.waveform(rate_hz)
        n = len(u)
        body = ",\n  ".join(", ".join(f"{x:.9e}f" for x in u[i : i + 6]) for i in range(0, n, 6))
        source, plant = c_comment_text(self.source), c_comment_text(self.plant)
        Path(path).write_text(
            f"/* Feedforward input from harmonicff ({source}), plant {plant}.\n"
            f" * One period of u(t) [{c_comment_text(self.input_unit, 20)}], {n} samples at {rate_hz:g} Hz "
            f"(period {self.grid.period_s:g} s).\n"
            f" * Play it cyclically, sample k at t = k / {rate_hz:g} s.\n"
            f" * {c_comment_text(self._peak_comment(rate_hz), 200)} */\n"
            f"#ifndef HARMONICFF_U_H\n#define HARMONICFF_U_H\n"
            f"#define HARMONICFF_U_LEN {n}\n#define HARMONICFF_SAMPLE_RATE_HZ {rate_hz:.17g}\n"
            f"static const float harmonicff_u[HARMONICFF_U_LEN] = {{\n  {body}\n}};\n#endif\n"
        )
        return Path(path)

    def peak_warning(self, rate_hz: float) -> str | None:
        """What to say when the input's peak at `rate_hz` is past the actuator limit (`PEAK_LIMIT_TOLERANCE`),
        else when it is beyond every training input's (`PEAK_BEYOND_DATA_WARNED`), else None."""
        peak, unit = self.peak_input(rate_hz), self.input_unit
        if self.peak_limit is not None and peak > self.peak_limit * (1 + PEAK_LIMIT_TOLERANCE):
            return (
                f"this input's peak |u| at {rate_hz:g} Hz ({peak:.6g} {unit}) is {peak / self.peak_limit:.6g}x "
                f"generator.peak_input_limit ({self.peak_limit:.6g} {unit}): the limit is kept on 256 samples a "
                f"period, and between them the waveform reaches a little higher. Lower the limit by that factor "
                f"(fit-generator --recipe) if the actuator's limit is hard"
            )
        ratio = self._over_data(peak)
        if ratio is None or ratio <= PEAK_BEYOND_DATA_WARNED:
            return None
        return (
            f"this input's peak |u| ({peak:.4g} {unit}) is {ratio:.3g}x the largest among the inputs the surrogate "
            f"was trained on ({self.data_peak_input:.4g} {unit}): the plant was never driven this hard while "
            f"harmonicff learnt it. Check the peak against the actuator's limit before playing it; "
            f"generator.peak_input_limit caps G's inputs (fit-generator --recipe)"
        )

    def _over_data(self, peak: float) -> float | None:
        """`peak` [input unit] over the largest peak among the surrogate's training inputs (None: not known)."""
        return None if self.data_peak_input is None else peak / max(self.data_peak_input, 1e-300)

    def _peak_comment(self, rate_hz: float) -> str:
        """The C header's line on the peak: the table's, the actuator limit's, the training inputs'."""
        peak = self.peak_input(rate_hz)
        said = f"Peak abs(u) {peak:.6g} {self.input_unit}"
        if self.peak_limit is not None:
            said += f", generator.peak_input_limit {self.peak_limit:.6g}"
        ratio = self._over_data(peak)
        if ratio is None:
            return said + "."
        return said + f", {ratio:.3g} x the largest among the surrogate training inputs ({self.data_peak_input:.6g})."

    def plot(self, rate_hz: float | None = None):
        """A matplotlib Figure: the input over one period (left axis) and the reference (right axis, in
        the display unit); `rate_hz` defaults to 200 samples per period."""
        import matplotlib.pyplot as plt

        rate = rate_hz or 200 * self.grid.f0_hz
        t, u = self.waveform(rate)
        _, y = self.reference_waveform(rate)
        fig, ax = plt.subplots(figsize=(7, 3.2), constrained_layout=True)
        ax.plot(t, u, color="C0", label=f"u [{self.input_unit}]")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"feedforward u [{self.input_unit}]", color="C0")
        right = ax.twinx()
        right.plot(t, y * self.display_scale, color="C1", ls="--", label=f"reference [{self.display_unit}]")
        right.set_ylabel(f"reference {self.reference.name} [{self.display_unit}]", color="C1")
        err = self.metrics.get("max_abs_error")
        note = f", max |e| on the plant {err:.3g} {self.metrics.get('unit', '')}" if err is not None else ""
        ax.set_title(f"{self.plant}: feedforward for {self.reference.name}{note}", fontsize=10)
        return fig
