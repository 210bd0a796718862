"""acquire: harmonicff drives the rig. Export the excitation, have the rig play it through an adapter,
import what it recorded with every check `import` makes, and record the rig time in the manifest.

The result is an import artifact: spectra, fit-surrogate, fit-generator, validate and export work on
it as on simulated data. The batch folder is the campaign's memory: a rerun of the same recipe finds
the recordings the rig left there (its rig.json is written last) and imports them without playing
anything again, so a campaign killed during import or training replays nothing.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from ..adapters import RIG_JSON, RigAdapter, read_rig_run
from ..errors import UserError
from ..progress import ProgressSink, SilentProgress
from ..rigfiles import read_excitation
from ..schemas import Recipe
from ..store import Store, canonical_json
from .excite import default_rate_hz, run_excite
from .importing import run_import
from .lifecycle import StageResult


def batch_folder(store: Store, recipe: Recipe) -> Path:
    """Where a recipe's batch is played by default: under the store, named by what the batch is."""
    digest = hashlib.sha256(canonical_json(recipe.model_dump(mode="json")).encode()).hexdigest()[:16]
    return store.root / "rig-runs" / f"{recipe.name}-{digest}"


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
    folder : where the batch is exported and recorded (default: `batch_folder`)
    rate_hz : the rig's sample rate for the exported signals [Hz] (default: the recipe's)
    periods : whole periods analysed per recording [-] (default: import's)

    Returns
    -------
    StageResult : the import artifact, whose manifest's `rig` holds the adapter, the rig seconds and the
    rig's description, and whose metrics hold `rig_seconds`
    """
    progress = progress or SilentProgress()
    folder = Path(folder) if folder is not None else batch_folder(store, recipe)
    done = folder / RIG_JSON
    rate = float(rate_hz) if rate_hz is not None else default_rate_hz(recipe)
    if done.is_file() and _same_batch(folder, recipe, rate):
        progress.log(f"acquire: {folder} holds this batch's recordings already; importing them, playing nothing")
        run = read_rig_run(folder, adapter.name, 0.0)
    else:
        done.unlink(missing_ok=True)  # a stale account of another batch must not survive the export
        run_excite(recipe, folder, scale=scale, rate_hz=rate_hz, fmt="zarr", force=True)
        progress.log(f"acquire: playing {recipe.excitation.samples} signals on the {adapter.name} rig ({folder})")
        run = adapter.play(folder)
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
