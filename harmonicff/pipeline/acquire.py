"""acquire: harmonicff drives the rig. Export the excitation, have the rig play it through an adapter,
import what it recorded with every check `import` makes, and record the rig time in the manifest.

The result is an import artifact: spectra, fit-surrogate, fit-generator, validate and export work on
it as on simulated data. The batch folder is the campaign's memory: a rerun of the same recipe on the
same rig finds the recordings the rig left there (its rig.json is written last) and imports them without
playing anything again, so a campaign killed during import or training replays nothing. Another rig (or
the virtual rig at another --snr) has a folder of its own and plays the batch itself.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from ..adapters import RIG_JSON, RigAdapter, play_on, read_rig_run, recorded_on, rig_digest
from ..errors import UserError
from ..progress import ProgressSink, SilentProgress
from ..rigfiles import read_excitation
from ..schemas import Recipe
from ..store import Store, canonical_json, folder_label
from .excite import default_rate_hz, export_samples_per_period, run_excite
from .importing import run_import
from .lifecycle import StageResult


def batch_folder(store: Store, recipe: Recipe, adapter: RigAdapter) -> Path:
    """Where a recipe's batch is played on a rig by default: under the store, named by what the batch is
    and by the rig (`adapters.rig_digest`)."""
    digest = hashlib.sha256(canonical_json(recipe.model_dump(mode="json")).encode()).hexdigest()[:16]
    return store.root / "rig-runs" / f"{folder_label(recipe.name)}-{digest}-rig{rig_digest(adapter)}"


def run_acquire(
    recipe: Recipe,
    store: Store,
    adapter: RigAdapter,
    *,
    scale: str = "",
    folder: Path | None = None,
    rate_hz: float | None = None,
    periods: int | None = None,
    progress: ProgressSink | None = None,
) -> StageResult:
    """Play the recipe's excitation on a rig and import the recordings.

    Parameters
    ----------
    recipe : the plant spec (a rig or a plant harmonicff simulates), grid and excitation
    adapter : the rig (`adapters.CommandAdapter`, `adapters.virtual_adapter()`)
    folder : where the batch is exported and recorded (default: `batch_folder`); recordings found there
        are imported only if this rig made them (`adapters.recorded_on`), else the batch is played anew
    rate_hz : the rig's sample rate for the exported signals [Hz] (default: the recipe's)
    periods : whole periods analysed per recording [-] (default: import's)

    Returns
    -------
    StageResult : the import artifact, whose manifest's `rig` holds the adapter, the rig seconds and the
    rig's description, and whose metrics hold `rig_seconds`
    """
    progress = progress or SilentProgress()
    folder = Path(folder) if folder is not None else batch_folder(store, recipe, adapter)
    done = folder / RIG_JSON
    rate = float(rate_hz) if rate_hz is not None else default_rate_hz(recipe)
    export_samples_per_period(recipe, rate)  # a rate the rig cannot play is refused before the folder is cleared
    same = done.is_file() and _same_batch(folder, recipe, rate)
    if same and recorded_on(folder, adapter):
        progress.log(f"acquire: {folder} holds this batch's recordings already; importing them, playing nothing")
        run = read_rig_run(folder, adapter.name, 0.0)
    else:
        if same:
            progress.log(f"acquire: {folder} holds this batch recorded on another rig; this rig plays it anew")
        progress.log(f"acquire: playing {recipe.excitation.samples} signals on the {adapter.name} rig ({folder})")

        def export() -> None:  # after play_on cleared the old recordings: a kill before the play leaves no old rig.json
            run_excite(recipe, folder, scale=scale, rate_hz=rate_hz, fmt="zarr", force=True)

        run = play_on(adapter, folder, prepare=export)
    progress.log(f"acquire: {run.rig_seconds:.6g} s of rig time ({run.rig_seconds / 3600:.3g} h)")
    return run_import(folder, store, recipe=recipe, scale=scale, periods=periods, progress=progress, rig=run.manifest())


def _same_batch(folder: Path, recipe: Recipe, rate_hz: float) -> bool:
    """Whether the folder's excitation.json is this recipe's at this rate (another batch is played anew)."""
    try:
        meta = read_excitation(folder)
    except UserError:  # damaged: export and play again
        return False
    return (
        meta is not None
        and meta.get("recipe") == recipe.model_dump(mode="json")
        and meta.get("sample_rate_hz") == rate_hz
    )
