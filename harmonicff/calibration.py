"""A rough model's uncertain parameters fitted to what a rig recorded (grey-box calibration).

A campaign's prior is the recipe's plant with the parameters the user named as rough
(`Campaign.prior_params`). Simulated data are cheap, so the prior's surrogate is only as good as those
parameters: here they are fitted to the rig's recordings, so that the model's steady-state output spectra
at the inputs the rig played match the spectra it measured. Least squares over every signal and grid
feature (scipy's trust-region reflective solver), in the logarithm of each parameter, bounded to a factor
`max_ratio` of the user's value either way. Each evaluation plays every input for `PERIODS` periods from
the steady state of the parameters the pass started at (not from rest: a few periods instead of tens),
the same number at every parameter, so the residual is a smooth function of them; a second pass starts
from the steady state at the first one's answer, so what the few periods leave unsettled vanishes as the
fit converges.

The fit can only be as good as the model's structure: what it cannot explain is left in
`PlantCalibration.rms_fitted`, for the rig's data to correct.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .errors import UserError
from .playback import play_from
from .recipes import with_plant_overrides
from .schemas import Recipe
from .spectral import analyse

PERIODS = 3  # periods each evaluation plays from the reference steady state; its last one is compared
PASSES = 2  # fits, each from the steady state at the parameters the one before found
DIFF_STEP = 1e-2  # finite-difference step in log-parameters: well above what settle_tol leaves in Y


@dataclass(frozen=True)
class PlantCalibration:
    """The parameters fitted, and how well the model then explains the recordings.

    Attributes
    ----------
    params : the fitted parameters [SI]
    start : the rough model's values of them [SI]
    rms_start, rms_fitted : rms over signals and features of the model's output spectrum minus the
        recorded one, at `start` and at `params` [SI output unit]
    signals : recordings fitted on
    evaluations : plays of the whole batch the solver asked for
    seconds : wall time of the fit [s]
    at_bound : names of the parameters that ended at their bound (the factor `max_ratio` was too tight,
        or the model cannot explain the rig with them)
    """

    params: dict[str, float]
    start: dict[str, float]
    rms_start: float
    rms_fitted: float
    signals: int
    evaluations: int
    seconds: float
    at_bound: tuple[str, ...] = ()


def calibrate_plant(
    recipe: Recipe,
    start: dict[str, float],
    U: np.ndarray,
    Y: np.ndarray,
    *,
    max_ratio: float = 2.0,
    max_evaluations: int = 60,
) -> PlantCalibration:
    """Fit the plant parameters named in `start` so the model's steady state matches recordings.

    Parameters
    ----------
    recipe : the recipe whose plant (a kind harmonicff simulates) has the other parameters
    start : the rough values of the parameters to fit [SI]; each must be > 0
    U, Y : the recorded input and output spectra (N, 2H+1) [input unit, SI output unit; packed]
    max_ratio : each parameter stays within [value / max_ratio, value * max_ratio]
    max_evaluations : most plays of the batch the fit asks for (scipy counts an iteration's finite-difference
        Jacobian apart: its iterations are capped at what, with len(start) plays a Jacobian, stays under it)

    Returns
    -------
    PlantCalibration : the fitted parameters and the rms misfit before and after [SI output unit]
    """
    from scipy.optimize import least_squares

    names = sorted(start)
    if not names:
        raise UserError("calibration needs at least one parameter of the prior model to fit")
    x0 = np.array([float(start[n]) for n in names])
    if not np.all(np.isfinite(x0)) or np.any(x0 <= 0):
        raise UserError(f"calibration fits parameters > 0 on a log scale; got {dict(zip(names, x0, strict=True))}")
    U, Y = np.asarray(U, dtype=np.float64), np.asarray(Y, dtype=np.float64)
    if U.ndim != 2 or U.shape != Y.shape or len(U) == 0:
        raise UserError(f"calibration needs recorded spectra of one shape (N, 2H+1); got {U.shape} and {Y.shape}")
    t0 = time.perf_counter()
    bound = math.log(max_ratio)
    count = [0]

    def params_at(z: np.ndarray) -> dict[str, float]:
        return {n: float(v) for n, v in zip(names, x0 * np.exp(z), strict=True)}

    def residual_from(x_ref: np.ndarray):
        def residual(z: np.ndarray) -> np.ndarray:
            count[0] += 1
            model = with_plant_overrides(recipe, params_at(z), "--prior-param")
            r = (_spectra_from(model, U, x_ref) - Y).ravel()
            return np.where(np.isfinite(r), r, 1e3 * np.max(np.abs(Y)))  # a diverged play: far from any fit

        return residual

    z = np.zeros(len(names))
    x_ref = None
    r0 = None
    for _ in range(PASSES):  # each pass plays from the steady state at the parameters the last one found
        x_ref = _steady_state(with_plant_overrides(recipe, params_at(z), "--prior-param"), U, x_ref)
        residual = residual_from(x_ref)
        if r0 is None:
            r0 = residual(z)
        left = max_evaluations - count[0]
        if left < len(names) + 1:
            break
        fit = least_squares(
            residual,
            z,
            bounds=(-bound, bound),
            diff_step=DIFF_STEP,
            max_nfev=left // (len(names) + 1),
            x_scale=1.0,
            method="trf",
        )
        z = fit.x
    fitted = with_plant_overrides(recipe, params_at(z), "--prior-param")
    misfit = _spectra_from(fitted, U, _steady_state(fitted, U, x_ref)) - Y
    at_bound = tuple(n for n, v in zip(names, z, strict=True) if abs(abs(v) - bound) < 1e-6)
    return PlantCalibration(
        params=params_at(z),
        start=params_at(np.zeros(len(names))),
        rms_start=float(np.sqrt(np.mean(r0**2))),
        rms_fitted=float(np.sqrt(np.mean(misfit**2))),
        signals=len(U),
        evaluations=count[0],
        seconds=time.perf_counter() - t0,
        at_bound=at_bound,
    )


def _steady_state(recipe: Recipe, U: np.ndarray, x0: np.ndarray | None) -> np.ndarray:
    """The plant's state at the end of a steady period for each input, played from x0 (None: rest) until
    steady (`playback.play_from`; at most `steady_limit(recipe)` periods: what is then left unsettled only
    biases the fit by that much)."""
    return play_from(recipe, U, 2, recipe.solver.record_samples_per_period, x0=x0, until_steady=True)[1]


def _spectra_from(recipe: Recipe, U: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """The output spectra (N, 2H+1) [SI] of inputs U in their last of PERIODS periods played from x0: the
    same number of periods at every parameter, so the residual is a smooth function of them."""
    spp = recipe.solver.record_samples_per_period
    y = play_from(recipe, U, PERIODS, spp, x0=x0)[0].y
    return analyse(y[:, -spp:], recipe.grid.harmonics, 1)
