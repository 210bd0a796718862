"""Linear views of a harmonic input-output map: the best linear approximation (BLA) from data, and the
local gain dY_k/dU_k at one input, of the surrogate (autograd) and of the plant (finite differences).

Every gain is complex per harmonic k = 1..H, in output unit per input unit (SI): |G_k| is the
magnitude and angle(G_k) the phase of a Bode plot sampled at the grid's harmonics. A nonlinear map's
2x2 real block (Re, Im of Y_k against Re, Im of U_k) need not be a complex scalar; its complex-linear
part, G = ((a + d) + j (c - b)) / 2 for the block [[a, b], [c, d]], is what a linear system would have,
and is what is reported. DC (k = 0) is a real gain and is left out of a Bode plot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .spectral import to_complex


def best_linear_approximation(U: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The BLA of a data set of periodic inputs and outputs, per harmonic.

    G_k = sum_n Y_k,n conj(U_k,n) / sum_n |U_k,n|^2 over the signals whose input has that harmonic
    (the cross-power over the input's auto-power, the estimate for random-phase multisines).

    Parameters
    ----------
    U, Y : (N, 2H+1) packed spectra [input unit], [output unit]

    Returns
    -------
    gain : (H,) complex [output unit / input unit]; NaN where no signal excites harmonic k
    signals : (H,) int, the signals that excite each harmonic
    """
    return bla_of_sums(*bla_sums(U, Y))


def bla_sums(U: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sums a BLA is made of, (sum Y_k conj U_k, sum |U_k|^2, signals exciting k), each (H,): sums of
    blocks of rows add up to the sums of all of them."""
    _, cu = to_complex(np.asarray(U, dtype=np.float64))
    _, cy = to_complex(np.asarray(Y, dtype=np.float64))
    power = np.abs(cu) ** 2
    return (cy * np.conj(cu)).sum(axis=0), power.sum(axis=0), (power > 0).sum(axis=0)


def bla_of_sums(cross: np.ndarray, power: np.ndarray, signals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(gain, signals) from `bla_sums` (added over blocks); NaN gain where no signal excites k."""
    gain = np.where(power > 0, cross / np.where(power > 0, power, 1.0), np.nan + 0j)
    return gain, np.asarray(signals)


def complex_linear_part(block: np.ndarray) -> np.ndarray:
    """G = ((a + d) + j (c - b)) / 2 of 2x2 blocks [[dRe y/dRe u, dRe y/dIm u], [dIm y/dRe u, dIm y/dIm u]].

    Parameters
    ----------
    block : (..., 2, 2) real

    Returns
    -------
    (...,) complex
    """
    b = np.asarray(block, dtype=np.float64)
    return 0.5 * ((b[..., 0, 0] + b[..., 1, 1]) + 1j * (b[..., 1, 0] - b[..., 0, 1]))


def diagonal_blocks(jacobian: np.ndarray) -> np.ndarray:
    """The (H, 2, 2) blocks of harmonic k's output against harmonic k's input in a packed-feature
    jacobian (2H+1, 2H+1), rows the output's features and columns the input's."""
    j = np.asarray(jacobian, dtype=np.float64)
    h = (j.shape[0] - 1) // 2
    idx = np.array([[2 * k + 1, 2 * k + 2] for k in range(h)])
    return j[idx[:, :, None], idx[:, None, :]]


def surrogate_local_gain(model: torch.nn.Module, u: np.ndarray) -> np.ndarray:
    """dF/dU of a surrogate at the packed input `u` (2H+1,), per harmonic: (H,) complex [SI out/in]."""
    x = torch.as_tensor(np.asarray(u, dtype=np.float64))
    jac = torch.autograd.functional.jacobian(lambda v: model(v[None, :])[0], x)
    return complex_linear_part(diagonal_blocks(jac.detach().numpy()))


def perturbed_inputs(u: np.ndarray, step: float) -> np.ndarray:
    """The inputs a finite-difference gain plays: `u` with `step` added to each AC feature in packed
    order (Re U_1, Im U_1, Re U_2, ...): (2H, 2H+1). `step` [input unit] must be > 0."""
    if not step > 0:
        raise ValueError(f"the finite-difference step must be > 0, got {step}")
    u = np.asarray(u, dtype=np.float64)
    out = np.repeat(u[None, :], u.size - 1, axis=0)
    out[np.arange(u.size - 1), np.arange(1, u.size)] += step
    return out


def finite_difference_gain(y0: np.ndarray, y_perturbed: np.ndarray, step: float) -> np.ndarray:
    """The plant's local gain per harmonic from its responses: `y0` (2H+1,) to u and `y_perturbed`
    (2H, 2H+1) to `perturbed_inputs(u, step)` (packed output spectra): (H,) complex [SI out/in]."""
    y0 = np.asarray(y0, dtype=np.float64)
    jac = ((np.asarray(y_perturbed, dtype=np.float64) - y0[None, :]) / step).T  # (outputs, inputs 1..2H)
    full = np.zeros((y0.size, y0.size))
    full[:, 1:] = jac
    return complex_linear_part(diagonal_blocks(full))


@dataclass(frozen=True)
class LocalGains:
    """What a Bode plot of a designed input shows, per harmonic k = 1..H [SI output / input unit]."""

    frequency_hz: np.ndarray
    bla: np.ndarray
    bla_signals: np.ndarray
    plant: np.ndarray
    surrogate: np.ndarray
    step: float
    input_name: str

    def to_json(self, scale: float) -> dict:
        """Magnitudes in the report's output unit per input unit (`scale`: SI -> report unit) and
        phases in degrees."""

        def finite(x):  # JSON has no NaN: a harmonic no signal excites is null
            return [float(v) if np.isfinite(v) else None for v in x]

        def part(g):
            g = np.asarray(g) * scale
            return {"magnitude": finite(np.abs(g)), "phase_deg": finite(np.degrees(np.angle(g)))}

        return {
            "frequency_hz": np.asarray(self.frequency_hz).tolist(),
            "input": self.input_name,
            "finite_difference_step": self.step,
            "bla": part(self.bla) | {"signals": np.asarray(self.bla_signals).tolist()},
            "plant": part(self.plant),
            "surrogate": part(self.surrogate),
        }
