"""The Python API: everything the CLI does, as functions that take validated configs and return typed
results, plus what only Python can do (train on arrays in memory, design an input as an object).

    import harmonicff as hff

    recipe, scale = hff.load_recipe("friction", "quick")
    store = hff.Store("runs")
    results = hff.run_all(recipe, store, scale=scale)          # simulate ... validate, each a StageResult
    ff = hff.design(store, ref_name="sin10deg")                 # a Feedforward
    t, u = ff.waveform(1000.0)                                  # one period at 1 kHz [s], [V]
    ff.to_csv("u.csv", 1000.0); ff.to_mat("u.mat", 1000.0); ff.plot()

    fit = hff.fit_surrogate(U, Y, recipe)                       # spectra in memory -> SurrogateFit
    Y_hat = fit.predict(U)

Each `run_*` returns a `StageResult` (`.artifact`, `.cached`, `.seconds`, `.metrics`: the stage's typed
metrics from `harmonicff.results`). Errors in what a user gave are `UserError` (the CLI's exit 2).
"""

# ruff: noqa: F401  (the stage functions are imported to be re-exported: harmonicff._API names them)
from __future__ import annotations

import numpy as np

from ._exports import API as _API
from .devices import require_device
from .errors import UserError
from .feedforward import Feedforward
from .learning import SurrogateFit, TrainingRun, fit_on_arrays
from .pipeline.acquire import run_acquire
from .pipeline.campaign import run_campaign
from .pipeline.excite import run_excite
from .pipeline.export import design, run_export
from .pipeline.generator import run_fit_generator
from .pipeline.importing import run_import
from .pipeline.refine import run_refine
from .pipeline.run import run_all
from .pipeline.simulate import run_simulate
from .pipeline.spectra import run_spectra
from .pipeline.surrogate import MIN_USABLE, require_surrogate_fits, run_fit_surrogate
from .pipeline.validate import run_validate
from .plants import build_plant
from .progress import ProgressSink, SilentProgress
from .schemas import Recipe


def fit_surrogate(
    U: np.ndarray,
    Y: np.ndarray,
    recipe: Recipe,
    *,
    progress: ProgressSink | None = None,
    device: str = "cpu",
) -> SurrogateFit:
    """Train the surrogate F: U_hat -> Y_hat on spectra held in memory (no store, no artifact).

    Parameters
    ----------
    U : (N, 2H+1) input spectra at the recipe's grid [input unit, packed: DC, then cos/sin per harmonic]
    Y : (N, 2H+1) output spectra [SI output unit, packed]
    recipe : its `surrogate` section is the network and training; its plant gives the report unit
    progress : where training reports its epochs (default: silent)
    device : torch device to train on

    Returns
    -------
    SurrogateFit : `.model`, `.predict(U)`, `.metrics` (MSEs in the plant's report unit²), `.envelope`
    """
    try:
        U = np.asarray(U, dtype=np.float64)
        Y = np.asarray(Y, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise UserError(f"U and Y must be arrays of numbers (packed spectra): {exc}") from None
    nf = recipe.grid.n_features
    if U.ndim != 2 or Y.shape != U.shape or U.shape[1] != nf:
        raise UserError(
            f"U and Y must both be (N, {nf}) for this grid ({recipe.grid.harmonics} harmonics, packed); got "
            f"{U.shape} and {Y.shape}"
        )
    bad = int((~np.isfinite(U).all(axis=1) | ~np.isfinite(Y).all(axis=1)).sum())
    if bad:
        raise UserError(f"{bad} row(s) of U or Y hold NaN or inf: drop them first (nothing is dropped for you)")
    if U.shape[0] < MIN_USABLE:
        raise UserError(f"only {U.shape[0]} rows: a surrogate needs at least {MIN_USABLE} (train, validation and test)")
    require_device(device)  # torch's AssertionError for an absent CUDA said nothing of what to do
    require_surrogate_fits(recipe, U.shape[0])
    plant = build_plant(recipe.plant)
    run = TrainingRun(progress or SilentProgress(), device)
    return fit_on_arrays(U, Y, recipe.surrogate, float(plant.display_scale), plant.display_unit, run)


__all__ = list(_API)  # what `harmonicff` re-exports from here (one list, in harmonicff/__init__.py)
