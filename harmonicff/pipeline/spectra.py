"""spectra: DFT over whole recorded periods at the grid bins -> packed U_hat, Y_hat per sample.

Also records, per sample, the share of the output's energy outside the grid and whether the sample is
usable for training (converged, not diverged, finite): flagged samples are kept in the artifact but
excluded downstream, and counted.
"""

from __future__ import annotations

import time
from functools import partial

import numpy as np
import zarr

from ..progress import ProgressSink, SilentProgress
from ..results import SpectraMetrics
from ..spectral import analyse, offgrid_energy_fraction
from ..store import REGISTRY, Store
from ..zarrio import label_coordinates, zarr_array
from .common import holds_store, open_zarr, parent_artifact
from .lifecycle import StageResult, StageSpec, run_stage

PARENT_STAGES = REGISTRY["spectra"].reads  # simulated or imported recordings alike

STAGE = "spectra"
BLOCK = 16384


def feature_names(harmonics: int, f0_hz: float) -> list[str]:
    """Names of the packed features: DC, then Re and Im at each harmonic [Hz]."""
    names = ["DC"]
    for k in range(1, harmonics + 1):
        names += [f"Re {k * f0_hz:g} Hz", f"Im {k * f0_hz:g} Hz"]
    return names


@holds_store
def run_spectra(
    store: Store, *, from_key: str | None = None, plant: str | None = None, progress: ProgressSink | None = None
) -> StageResult:
    """Spectra of a simulate or import artifact (the newest, or `from_key`), at the grid's bins.

    Returns
    -------
    StageResult : the spectra artifact, with `SpectraMetrics` (usable samples, off-grid energy shares)
    """
    progress = progress or SilentProgress()
    t0 = time.perf_counter()
    parent = parent_artifact(store, PARENT_STAGES, from_key, plant)
    src = open_zarr(parent)
    h = int(src.attrs["grid"]["harmonics"])
    periods = int(src.attrs["solver"]["record_periods"])
    spec = StageSpec(
        STAGE,
        {"harmonics": h, "record_periods": periods},
        {parent.stage: parent.key},
        parent.plant,
        parent.manifest.get("scale", ""),
        parent.manifest.get("recipe"),
    )
    return run_stage(store, spec, lambda tmp: _write_spectra(tmp, src, h, periods, progress), t0)


def spectra_block(src: zarr.Group, lo: int, hi: int, h: int, periods: int):
    """Rows lo..hi of a data artifact: (u, y, U, Y, usable), where usable is converged, not diverged,
    finite spectra and, for recordings, not rejected (clipped, long gaps, too short)."""
    u = src["u"][lo:hi]
    y = src["y"][lo:hi]
    fu = analyse(u, h, periods)
    fy = analyse(y, h, periods)
    ok = src["converged"][lo:hi] & ~src["diverged"][lo:hi] & np.isfinite(fy).all(axis=1)
    if "rejected" in src:
        ok &= ~src["rejected"][lo:hi]
    return u, y, fu, fy, ok


def _write_spectra(tmp, src: zarr.Group, h: int, periods: int, progress: ProgressSink) -> SpectraMetrics:
    n = src["y"].shape[0]
    nf = 2 * h + 1
    g = zarr.open_group(str(tmp / "data.zarr"), mode="w")
    new = partial(zarr_array, g, rows_per_chunk=src["y"].chunks[0])
    a_u = new("U", (n, nf), "float64", ("sample", "feature"), unit=src.attrs["input_unit"])
    a_y = new("Y", (n, nf), "float64", ("sample", "feature"), unit=src.attrs["output_unit"])
    a_off = new("offgrid_energy_y", (n,), "float64", ("sample",), note="share of mean square off the grid")
    a_offu = new("offgrid_energy_u", (n,), "float64", ("sample",))
    a_ok = new("usable", (n,), "bool", ("sample",), note="converged, not diverged, finite spectra")
    a_act = new("active", src["active"].shape, "bool", ("sample", "bin"))
    new("bins", src["bins"].shape, "int64", ("bin",), note="harmonic index of each design column (0 = DC)")[:] = src[
        "bins"
    ][:]
    label_coordinates(g, float(src.attrs["grid"]["f0_hz"]))
    progress.start(n, "spectra", unit="samples")
    for lo in range(0, n, BLOCK):
        hi = min(n, lo + BLOCK)
        u, y, fu, fy, ok = spectra_block(src, lo, hi, h, periods)
        a_u[lo:hi] = fu
        a_y[lo:hi] = np.where(np.isfinite(fy), fy, 0.0)
        a_off[lo:hi] = np.where(ok, offgrid_energy_fraction(np.nan_to_num(y), np.nan_to_num(fy)), np.nan)
        a_offu[lo:hi] = offgrid_energy_fraction(u, fu)
        a_ok[lo:hi] = ok
        a_act[lo:hi] = src["active"][lo:hi]
        progress.advance(hi - lo)
    progress.stop()
    ok = a_ok[:]
    off = a_off[:][ok]
    metrics = SpectraMetrics(
        samples=int(n),
        usable=int(ok.sum()),
        excluded=int((~ok).sum()),
        offgrid_energy_y_median=float(np.median(off)) if off.size else None,
        offgrid_energy_y_p99=float(np.quantile(off, 0.99)) if off.size else None,
        offgrid_energy_y_max=float(off.max()) if off.size else None,
    )
    grid = src.attrs["grid"]
    g.attrs.update(
        stage=STAGE,
        grid=grid,
        feature_names=feature_names(h, grid["f0_hz"]),
        input_unit=src.attrs["input_unit"],
        output_unit=src.attrs["output_unit"],
        display_unit=src.attrs["display_unit"],
        display_scale=src.attrs["display_scale"],
        metrics=metrics.model_dump(mode="json"),
        packing="[DC, Re c1, Im c1, ..., Re cH, Im cH]; x = DC + sum Re(c_k e^{j k w0 t})",
    )
    return metrics
