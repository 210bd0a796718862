"""One input played on a rig as a trial: exported, played through the adapter, imported with every
check, and read back as the measured output spectrum and period. refine's trials on a rig run here.

Each trial keeps its folder (trial_NNN under the refine's run folder) and its import artifact. A
refine killed and started again finds the trials the rig recorded (the same input on the same rig,
rig.json written) and imports them instead of playing them again.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..adapters import MAX_RECORD_PERIODS, RigAdapter, play_on, read_rig_run, recorded_on
from ..errors import UserError
from ..progress import ProgressSink, SilentProgress
from ..rigfiles import read_excitation
from ..schemas import Recipe
from ..spectral import analyse
from ..store import Store
from .common import open_zarr
from .excite import default_rate_hz, export_features, feature_table
from .importing import run_import

DEFAULT_PERIODS = 4  # periods a rig logs per trial unless told: two for drift and noise, two more to average
# A trial measures errors near the grid's limit (hundredths of a millimetre on the EHA). A rig that calls
# the output settled when a period differs from the last by the solver's settle_tol (what training data
# needs) leaves up to a few times that of transient in it (`playback.transient_left`), which refine would
# correct as if it were the plant's steady error; a trial asks the rig to settle to this share of it, the
# tolerance the grid's limits were found at (`examples/class_limit_study.py`).
SETTLE_SHARE = 0.01


def trial_recipe(recipe: Recipe) -> Recipe:
    """The recipe a refine trial exports to the rig (excitation.json: the virtual rig settles by its
    solver, and a rig's own script can read it too): `recipe` with its settle_tol times SETTLE_SHARE."""
    solver = recipe.solver.model_copy(update={"settle_tol": recipe.solver.settle_tol * SETTLE_SHARE})
    return recipe.model_copy(update={"solver": solver})


@dataclass
class RigTrial:
    """What a trial measured: the output spectrum at the grid's harmonics [SI] and each feature's
    standard error from the spread between the analysed periods [SI], the same up to the record's Nyquist
    (`spectrum`, `spectrum_se`: the grid's are their first 2H+1), one period of y averaged over those
    periods [SI] with its times [s], and the rig's account."""

    features: np.ndarray
    features_se: np.ndarray
    y_period: np.ndarray
    t_s: np.ndarray
    rig_seconds: float
    import_key: str
    replayed: bool
    spectrum: np.ndarray
    spectrum_se: np.ndarray


class RigTrials:
    """Plays one input per trial on `adapter` for `recipe`'s grid, in folders under `root`.

    Parameters
    ----------
    periods : whole periods the rig logs and import analyses per trial (>= 2: drift and SNR) [-]
    rate_hz : the rig's sample rate [Hz] (default: the recipe's)
    """

    def __init__(
        self,
        adapter: RigAdapter,
        recipe: Recipe,
        store: Store,
        root: Path,
        *,
        periods: int = DEFAULT_PERIODS,
        rate_hz: float | None = None,
        progress: ProgressSink | None = None,
    ):
        if periods < 2:
            raise UserError(f"--rig-periods must be at least 2 (drift and noise need two), got {periods}")
        if periods > MAX_RECORD_PERIODS:  # the rig's process refuses it too, after the trial was exported
            raise UserError(f"--rig-periods must be at most {MAX_RECORD_PERIODS} per trial, got {periods}")
        self.adapter, self.recipe, self.store, self.root = adapter, recipe, store, Path(root)
        self.periods = periods
        self.rate_hz = float(rate_hz) if rate_hz is not None else default_rate_hz(recipe)
        self.progress = progress or SilentProgress()
        self.rig_seconds = 0.0

    def __call__(self, trial: int, u: np.ndarray) -> RigTrial:
        """Trial `trial` of input u (packed features [input unit]): played, or read back if recorded."""
        folder = self.root / f"trial_{trial:03d}"
        feats = np.ascontiguousarray(np.atleast_2d(u), dtype=np.float64)
        digest = hashlib.sha256(feats.tobytes()).hexdigest()
        recorded = recorded_on(folder, self.adapter) and _exported(folder) == digest
        if recorded:
            run = read_rig_run(folder, self.adapter.name, 0.0)
        else:
            table = feature_table(feats, self.recipe.grid.bins)

            def export() -> None:  # after play_on cleared the old recordings
                export_features(
                    trial_recipe(self.recipe), folder, feats, table, rate_hz=self.rate_hz, record_periods=self.periods,
                    note=f"refine trial {trial}",
                )  # fmt: skip

            run = play_on(self.adapter, folder, prepare=export)
        imp = run_import(
            folder, self.store, recipe=self.recipe, periods=self.periods, progress=self.progress, rig=run.manifest()
        )
        m = imp.metrics
        if m.usable != 1:
            why = "drifting" if m.drifting else "rejected (clipped, gaps or too short)"
            raise UserError(
                f"refine trial {trial}: the rig's recording in {folder} is {why}; nothing was refined from it. "
                f"Check the rig, or log more periods (--rig-periods)"
            )
        g = open_zarr(imp.artifact)
        h, n = self.recipe.grid.harmonics, int(m.samples_per_period)
        periods = g["y"][0].reshape(self.periods, n)
        k = (n - 1) // 2  # every harmonic under the record's Nyquist
        # the record's spectrum is the mean of its periods' spectra, so their spread gives its noise
        se = analyse(periods, k, 1).std(axis=0, ddof=1) / np.sqrt(self.periods)
        spectrum = analyse(g["y"][:1], k, self.periods)[0]
        self.rig_seconds += run.rig_seconds
        t = np.arange(n) * self.recipe.grid.period_s / n
        f = 2 * h + 1
        return RigTrial(
            spectrum[:f], se[:f], periods.mean(axis=0), t, run.rig_seconds, imp.artifact.key, recorded, spectrum, se
        )


def _exported(folder: Path) -> str | None:
    """The digest of the inputs exported into `folder`, or None (no export, or a damaged one)."""
    try:
        meta = read_excitation(folder)
    except UserError:
        return None
    return None if meta is None else meta.get("design_sha256")
