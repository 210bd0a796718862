"""spectra: DFT over whole recorded periods at the grid bins -> packed U_hat, Y_hat per sample.

Also records, per sample, the share of the output's energy outside the grid and whether the sample is
usable for training (converged, not diverged, finite): flagged samples are kept in the artifact but
excluded downstream, and counted.
"""

from __future__ import annotations

import time

import numpy as np
import zarr

from ..spectral import analyse, offgrid_energy_fraction
from ..store import STAGE_FORMATS, Store, artifact_key
from .common import NullProgress, Progress, StageResult, holds_store, open_zarr, parent_artifact

PARENT_STAGES = ("simulate", "import")  # spectra reads simulated or imported recordings alike

STAGE = "spectra"
FORMAT = STAGE_FORMATS[STAGE]
BLOCK = 16384


def feature_names(harmonics: int, f0_hz: float) -> list[str]:
    names = ["DC"]
    for k in range(1, harmonics + 1):
        names += [f"Re {k * f0_hz:g} Hz", f"Im {k * f0_hz:g} Hz"]
    return names


@holds_store
def run_spectra(
    store: Store, *, from_key: str | None = None, plant: str | None = None, progress: Progress | None = None
) -> StageResult:
    progress = progress or NullProgress()
    t0 = time.perf_counter()
    parent = parent_artifact(store, PARENT_STAGES, from_key, plant)
    src = open_zarr(parent)
    grid = src.attrs["grid"]
    solver = src.attrs["solver"]
    h = int(grid["harmonics"])
    periods = int(solver["record_periods"])
    config = {"harmonics": h, "record_periods": periods}
    key = artifact_key(STAGE, FORMAT, config, {parent.stage: parent.key})
    with store.lock(STAGE, key):
        hit = store.get(STAGE, key)
        if hit is not None:
            return StageResult(hit, True, time.perf_counter() - t0, hit.manifest.get("metrics", {}))
        tmp = store.temp_folder(STAGE, key)
        store.discard(tmp)
        with store.guard_disk(tmp, keep=False):
            tmp.mkdir(parents=True)
            n = src["y"].shape[0]
            nf = 2 * h + 1
            ch = src["y"].chunks[0]
            g = zarr.open_group(str(tmp / "data.zarr"), mode="w")
            names = feature_names(h, grid["f0_hz"])

            def arr(name, shape, dtype, dims, **attrs):
                a = g.create_array(
                    name, shape=shape, dtype=dtype, chunks=(ch,) + shape[1:], dimension_names=dims, fill_value=0
                )
                a.attrs.update(attrs)
                return a

            a_u = arr("U", (n, nf), "float64", ("sample", "feature"), unit=src.attrs["input_unit"])
            a_y = arr("Y", (n, nf), "float64", ("sample", "feature"), unit=src.attrs["output_unit"])
            a_off = arr("offgrid_energy_y", (n,), "float64", ("sample",), note="share of mean square off the grid")
            a_offu = arr("offgrid_energy_u", (n,), "float64", ("sample",))
            a_ok = arr("usable", (n,), "bool", ("sample",), note="converged, not diverged, finite spectra")
            a_act = arr("active", src["active"].shape, "bool", ("sample", "bin"))
            progress.start(n, "spectra", unit="samples")
            for lo in range(0, n, BLOCK):
                hi = min(n, lo + BLOCK)
                u = src["u"][lo:hi]
                y = src["y"][lo:hi]
                fu = analyse(u, h, periods)
                fy = analyse(y, h, periods)
                ok = src["converged"][lo:hi] & ~src["diverged"][lo:hi] & np.isfinite(fy).all(axis=1)
                if "rejected" in src:  # imported recordings: clipped, long gaps, too short
                    ok &= ~src["rejected"][lo:hi]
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
            metrics = {
                "samples": int(n),
                "usable": int(ok.sum()),
                "excluded": int((~ok).sum()),
                "offgrid_energy_y_median": float(np.median(off)) if off.size else None,
                "offgrid_energy_y_p99": float(np.quantile(off, 0.99)) if off.size else None,
                "offgrid_energy_y_max": float(off.max()) if off.size else None,
            }
            g.attrs.update(
                stage=STAGE,
                grid=grid,
                feature_names=names,
                input_unit=src.attrs["input_unit"],
                output_unit=src.attrs["output_unit"],
                display_unit=src.attrs["display_unit"],
                display_scale=src.attrs["display_scale"],
                metrics=metrics,
                packing="[DC, Re c1, Im c1, ..., Re cH, Im cH]; x = DC + sum Re(c_k e^{j k w0 t})",
            )
            manifest = {
                "plant": parent.plant,
                "scale": parent.manifest.get("scale", ""),
                "config": config,
                "parents": {parent.stage: parent.key},
                "recipe": parent.manifest.get("recipe"),
                "metrics": metrics,
            }
            art = store.commit(STAGE, key, tmp, manifest)
    return StageResult(art, False, time.perf_counter() - t0, metrics)
