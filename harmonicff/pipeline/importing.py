"""import: measured u(t), y(t) from a rig into an artifact that `spectra` reads like a simulate artifact.

Every recording is conditioned (harmonicff.recording): resampled onto whole periods when the sample rate
does not divide the period, short gaps filled, clipping / long gaps / too-short records rejected, drift
between the analysed periods checked against the noise, and the SNR estimated from the period-to-period
spread. Rejected and drifting recordings stay in the artifact, flagged and counted, and spectra excludes
them. The key is the hash of the recording files, the recipe and the options: same files, cache hit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from ..errors import UserError
from ..plants import build_plant
from ..progress import ProgressSink, SilentProgress
from ..recipes import validate_recipe
from ..recording import condition, lattice
from ..results import ImportMetrics
from ..rigfiles import design_digest, read_design, read_excitation, read_recordings
from ..schemas import Recipe
from ..spectral import analyse, bin_amplitudes
from ..store import Store
from ..zarrio import label_coordinates
from .common import holds_store
from .lifecycle import StageResult, StageSpec, run_stage

STAGE = "import"
DRIFT_SIGMA = 5.0  # noise standard deviations a period-to-period change must exceed to count as drift
PLATEAU_FRACTION = 0.01  # a flat top this long (share of a period) at the extreme is clipping
# the recorded input over the designed one at the excited harmonics (median): outside the first band the
# recording is reported; outside the second it is refused, as a unit or channel mistake no rig makes
INPUT_GAIN_REPORTED = (0.8, 1.25)
INPUT_GAIN_REFUSED = (1 / 3, 3.0)


def import_recipe(folder: Path, recipe: Recipe | None) -> tuple[Recipe, dict | None]:
    """The recipe given on the command line, else the one the excitation export recorded."""
    meta = read_excitation(folder)
    if recipe is not None:
        return recipe, meta
    if meta is None:
        raise UserError(
            f"{folder} has no excitation.json (written by `harmonicff excite --export`): name the plant "
            f"spec with --plant-spec FILE (or --plant NAME)"
        )
    return validate_recipe(meta["recipe"], f"recipe recorded in {folder}/excitation.json"), meta


def _design_rows(design: dict | None, ids: list[int], bins: list[int]):
    """(active, amplitude, phase, combination) rows of the design for the recorded ids, or None."""
    if design is None:
        return None
    need = [f"{c}_{k}" for k in bins for c in ("active", "amplitude", "phase_rad")]
    missing_cols = [c for c in need if c not in design]
    if missing_cols:
        raise UserError(f"design.csv lacks column(s) {missing_cols[:6]} for the grid's bins: wrong folder or recipe?")
    sig = design["signal"].astype(np.int64)
    if len(set(sig.tolist())) != len(sig):
        raise UserError("design.csv names a signal twice: it is not the table excite wrote")
    pos = {int(s): i for i, s in enumerate(sig)}
    missing = [i for i in ids if i not in pos]
    if missing:
        raise UserError(f"recordings name signal(s) {missing[:5]} that design.csv does not hold: wrong folder?")
    rows = np.array([pos[i] for i in ids], dtype=np.int64)
    act = np.stack([design[f"active_{k}"][rows] > 0 for k in bins], axis=1)
    amp = np.stack([design[f"amplitude_{k}"][rows] for k in bins], axis=1)
    ph = np.stack([design[f"phase_rad_{k}"][rows] for k in bins], axis=1)
    return act, amp, ph, design["combination"][rows].astype(np.int64)


def _measured_design(fu: np.ndarray, bins: list[int]):
    """Active bins and sine amplitudes/phases read off the measured input spectra (no design.csv)."""
    amps = bin_amplitudes(fu)[:, bins]
    act = amps > 1e-6 * np.maximum(amps.max(axis=1, keepdims=True), 1e-300)
    ph = np.zeros_like(amps)
    for j, k in enumerate(bins):
        if k:
            ph[:, j] = np.arctan2(fu[:, 2 * k - 1], -fu[:, 2 * k])
    amp = np.where(np.array(bins) == 0, fu[:, :1], amps)
    return act, amp, ph, np.full(len(fu), -1, dtype=np.int64)


@dataclass(frozen=True)
class Layout:
    """How the recordings map onto whole periods of the grid."""

    rate_hz: float  # the recordings' sample rate [Hz]
    native: float  # samples per period at that rate [-] (not whole: resampled)
    whole: bool  # the rate divides the period
    samples_per_period: int  # after resampling [-]
    max_gap: int  # longest run of missing samples filled [samples]
    lattices: list  # per recording, the sample indices on the rate's lattice
    periods: int  # whole periods analysed, the last ones of each record [-]


@holds_store
def run_import(
    folder: Path,
    store: Store,
    *,
    recipe: Recipe | None = None,
    scale: str = "",
    periods: int | None = None,
    max_gap: int | None = None,
    progress: ProgressSink | None = None,
    rig: dict | None = None,
) -> StageResult:
    """Import a recording folder; a cache hit if the same files were imported with the same settings.

    Parameters
    ----------
    folder : a folder with recording.json and recordings/ (or recordings.zarr), e.g. from `excite --export`
    recipe : the plant spec (default: the one excitation.json records)
    periods : whole periods analysed [-] (default: the typical record length)
    max_gap : longest run of missing samples filled [samples] (default: 1 % of a period)
    rig : how the recordings were made (`adapters.RigRun.manifest()`: adapter, rig seconds, the rig's
        description), recorded in the manifest beside the source; not part of the key

    Returns
    -------
    StageResult : the import artifact, with `ImportMetrics` (usable, rejected and drifting recordings, SNR)
    """
    progress = progress or SilentProgress()
    t0 = time.perf_counter()
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"{folder} is not a folder of recordings")
    if max_gap is not None and max_gap < 0:
        raise UserError(f"--max-gap must be >= 0 samples (0: fill nothing), got {max_gap}")
    if periods is not None and periods < 1:
        raise UserError(f"--periods must be at least 1, got {periods}")
    recipe, meta = import_recipe(folder, recipe)
    plant = build_plant(recipe.plant)
    recs = read_recordings(folder, input_unit=plant.input_unit, output_unit=plant.output_unit)
    if recs.ignored:
        progress.log(
            f"ignored {len(recs.ignored)} file(s) in recordings/ not named signal_NNNNNN.csv: "
            + ", ".join(recs.ignored[:5])
        )
    lay = _layout(recs, recipe, periods, max_gap)
    settle_s = _settle_s(meta, plant)
    config = {
        "recipe": recipe.model_dump(mode="json"),
        "files": recs.digests,
        # what import reads besides the recordings: the design table, and excitation.json's settling time
        "design_csv": design_digest(folder),
        "settle_s": settle_s,
        # every setting that changes what import writes is in the key (a changed threshold is a new artifact)
        "options": {
            "periods": lay.periods,
            "max_gap": lay.max_gap,
            "plateau_fraction": PLATEAU_FRACTION,
            "drift_sigma": DRIFT_SIGMA,
        },
    }
    extra = {"source": str(folder.resolve())} | ({"rig": rig} if rig else {})
    spec = StageSpec(STAGE, config, {}, recipe.name, scale, recipe.model_dump(mode="json"), extra=extra)
    rig_seconds = rig.get("rig_seconds") if rig else None
    return run_stage(
        store,
        spec,
        lambda tmp: _import_into(tmp, folder, recipe, plant, recs, lay, settle_s, progress, rig_seconds),
        t0,
    )


def _settle_s(meta: dict | None, plant) -> float:
    """The settling time recordings are checked against [s]: excitation.json's, else the rig plant's."""
    return float(meta["settle_s"]) if meta else float(getattr(plant, "settle_s", 0.0))


MAX_GAP_FRACTION = 0.1  # of a period: the longest run of missing samples a spline may bridge


def _layout(recs, recipe: Recipe, periods: int | None, max_gap: int | None) -> Layout:
    grid = recipe.grid
    rate = recs.rate_hz
    n_native = rate * grid.period_s
    integer = abs(n_native - round(n_native)) < 1e-9 * n_native
    n_out = round(n_native) if integer else recipe.solver.record_samples_per_period
    if n_out < 2 * grid.harmonics + 2:
        raise UserError(
            f"{n_out} samples per period cannot resolve {grid.harmonics} harmonics (Nyquist): record faster than "
            f"{(2 * grid.harmonics + 2) * grid.f0_hz:g} Hz"
        )
    gap = max_gap if max_gap is not None else max(1, int(0.01 * n_native))
    longest = max(1, int(MAX_GAP_FRACTION * n_native))
    if gap > longest:
        raise UserError(
            f"--max-gap {gap} samples is more than a tenth of a period ({longest} of {n_native:g} samples at "
            f"{rate:g} Hz): a cubic spline across a gap that long invents the signal instead of filling it; give "
            f"at most {longest}, or record again"
        )
    idx = []
    for i, t, u in zip(recs.ids, recs.t_s, recs.u, strict=True):
        try:
            idx.append(lattice(t, len(u), rate))
        except ValueError as exc:
            raise UserError(f"recording of signal {i}: {exc}") from None
    whole = [int(np.floor((ix[-1] + 1) / n_native + 1e-9)) - int(np.ceil(ix[0] / n_native - 1e-9)) for ix in idx]
    # default: the typical record length; shorter recordings are rejected as 'short' (and counted)
    p = periods if periods is not None else max(1, int(np.median(whole)))
    if p < 1:
        raise UserError(f"--periods must be at least 1, got {p}")
    if p > max(whole):
        raise UserError(f"--periods {p}: no recording holds more than {max(whole)} whole periods")
    return Layout(rate, n_native, integer, n_out, gap, idx, p)


def _import_into(
    tmp, folder, recipe: Recipe, plant, recs, lay: Layout, settle_s: float, progress, rig_seconds
) -> ImportMetrics:
    """Condition every recording, write data.zarr into `tmp` and return the metrics."""
    grid, sol, p, n_out = recipe.grid, recipe.solver, lay.periods, lay.samples_per_period
    s = len(recs.ids)
    u_out, y_out = np.zeros((s, p * n_out)), np.zeros((s, p * n_out))
    res = []
    progress.start(s, f"import {recipe.name}", unit="rec")
    for j in range(s):
        c = condition(
            lay.lattices[j],
            recs.u[j],
            recs.y[j],
            rate_hz=lay.rate_hz,
            period_s=grid.period_s,
            harmonics=grid.harmonics,
            periods=p,
            samples_per_period=n_out,
            settle_tol=sol.settle_tol,
            max_gap=lay.max_gap,
            plateau_fraction=PLATEAU_FRACTION,
            drift_sigma=DRIFT_SIGMA,
            u_range=recs.u_range,
            y_range=recs.y_range,
        )
        if not c.rejected:
            u_out[j], y_out[j] = c.u, c.y
        res.append(c)
        progress.advance(1)
    progress.stop()
    rejected = np.array([c.rejected != "" for c in res])
    flagged_by_rig = np.isin(np.asarray(recs.ids, dtype=np.int64), recs.unsettled) & ~rejected
    settled = np.array([c.settled for c in res]) & ~rejected & ~flagged_by_rig
    fu = analyse(u_out, grid.harmonics, p)  # the measured input's spectra (spectra redoes this DFT)
    rows = _design_rows(read_design(folder), recs.ids, grid.bins)
    gain = None
    if rows is None:  # no design.csv: read the design off the measured input
        rows = _measured_design(fu, grid.bins)
    else:
        used = ~rejected
        gain = input_gain(fu[used], rows[0][used], rows[1][used], grid.bins)
        _require_plausible_gain(gain, recs.units["u"], plant.input_unit)
    start_s = np.array([(ix[-1] + 1) / lay.rate_hz - p * grid.period_s for ix in lay.lattices])
    metrics = _metrics(res, rejected, settled, flagged_by_rig, lay, start_s, settle_s, recs)
    if rig_seconds is not None:
        metrics["rig_seconds"] = rig_seconds
    metrics["input_gain"] = gain
    metrics["input_gain_off"] = gain is not None and not INPUT_GAIN_REPORTED[0] <= gain <= INPUT_GAIN_REPORTED[1]
    for line in _messages(metrics, lay.rate_hz):
        progress.log(line)
    _write(tmp / "data.zarr", recipe, plant, p, n_out, u_out, y_out, rows, res, rejected, settled, recs, metrics)
    return ImportMetrics(**metrics)


def input_gain(fu: np.ndarray, active: np.ndarray, amplitude: np.ndarray, bins: list[int]) -> float | None:
    """The recorded input's amplitude over the designed one, median over the recordings' excited AC bins
    [-]; None where no recording excites one.

    Parameters
    ----------
    fu : packed input spectra of the recordings (S, 2H+1) [input unit]
    active, amplitude : design.csv's per recording and grid bin (S, len(bins)) [bool, input unit]
    bins : the grid's bins [-]
    """
    measured = bin_amplitudes(fu)[:, bins]
    excited = active & (np.array(bins) > 0) & (amplitude > 0)
    if not excited.any():
        return None
    return float(np.median(measured[excited] / amplitude[excited]))


def _require_plausible_gain(gain: float | None, recorded_unit: str, plant_unit: str) -> None:
    lo, hi = INPUT_GAIN_REFUSED
    if gain is None or lo <= gain <= hi:
        return
    raise UserError(
        f"the recorded input u is {gain:.4g}x the designed one at the excited harmonics (median over the "
        f"recordings; design.csv has the designed amplitudes): a factor like that is a unit or channel mistake "
        f"(57.3: degrees read as radians; 1000: milli-units), not a rig. recording.json says input_unit "
        f"{recorded_unit!r} (the plant's is {plant_unit!r}): correct it or the u column, and import again. "
        f"Imported as it is, the surrogate would learn a gain {gain:.4g}x off, and the feedforward it leads to "
        f"would drive the actuator at {1 / gain:.4g}x what it needs"
    )


def _q(x: np.ndarray, q: float):
    x = x[np.isfinite(x)]
    return float(np.quantile(x, q)) if x.size else None


def _metrics(res, rejected, settled, flagged_by_rig, lay: Layout, start_s, settle_s, recs) -> dict:
    why = [c.rejected for c in res]
    snr_y = np.array([c.snr_db_y for c in res])[~rejected]
    snr_u = np.array([c.snr_db_u for c in res])[~rejected]
    bins = np.array([c.snr_db_bin_y for c in res])[~rejected] if (~rejected).any() else np.zeros((0, 1))
    drift = np.array([c.drift for c in res])[~rejected]
    return {
        "signals": len(res),
        "usable": int(settled.sum()),
        "periods": lay.periods,
        "sample_rate_hz": recs.rate_hz,
        "native_samples_per_period": lay.native,
        "samples_per_period": lay.samples_per_period,
        "resampled": not lay.whole,
        "filled_samples": int(sum(c.filled for c in res if not c.rejected)),
        "recordings_with_filled_samples": int(sum(1 for c in res if c.filled and not c.rejected)),
        "rejected_missing": why.count("missing"),
        "rejected_clipped": why.count("clipped"),
        "rejected_short": why.count("short"),
        "clipped_u": int(sum(c.clipped_u for c in res)),
        "clipped_y": int(sum(c.clipped_y for c in res)),
        "drifting": int((~settled & ~rejected & ~flagged_by_rig).sum()),
        "rig_unsettled": int(flagged_by_rig.sum()),
        "drift_max": _q(drift, 1.0),
        "drift_median": _q(drift, 0.5),
        # a rig that judged each signal's settling itself records from there (its drift is still checked)
        "recorded_before_settle_s": 0 if recs.settled_by_rig else int((start_s < settle_s - 1e-9).sum()),
        "settled_by_rig": recs.settled_by_rig,
        "snr_db_y_median": _q(snr_y, 0.5),
        "snr_db_y_p05": _q(snr_y, 0.05),
        "snr_db_u_median": _q(snr_u, 0.5),
        "snr_db_bin_y_median": [_q(bins[:, k], 0.5) for k in range(bins.shape[1])] if len(bins) else [],
        "units": recs.units,
        "ignored_files": len(recs.ignored),
        "source": recs.source,
    }


def _messages(m: dict, rate: float) -> list[str]:
    # (the count or flag that calls for a line, the line): formatted only where it is said
    lines = [
        ("resampled", lambda: f"resampled: {rate:g} Hz gives {m['native_samples_per_period']:.6g} samples per "
         f"period (not a whole number); cubic-spline interpolated onto {m['samples_per_period']} samples per period"),
        ("filled_samples", lambda: f"filled {m['filled_samples']} missing sample(s) in "
         f"{m['recordings_with_filled_samples']} recording(s)"),
        *((f"rejected_{w}", lambda w=w: f"rejected {m[f'rejected_{w}']} recording(s): {w}")
          for w in ("missing", "clipped", "short")),
        ("input_gain_off", lambda: f"warning: the recorded input is {m['input_gain']:.4g}x the designed one at "
         "the excited harmonics (median): the rig does not play what was designed (amplifier gain, clipping, "
         "saturation?); the surrogate learns from what was recorded"),
        ("drifting", lambda: f"{m['drifting']} recording(s) still drift between the first and last period (max "
         f"{m['drift_max']:.3g}): excluded; wait longer before recording"),
        ("rig_unsettled", lambda: f"{m['rig_unsettled']} recording(s) the rig played to its allowance without "
         f"judging them settled: excluded (recording.json's unsettled); a longer allowance would keep them"),
        ("recorded_before_settle_s", lambda: f"{m['recorded_before_settle_s']} recording(s) analysed from before "
         f"settle_s"),
    ]  # fmt: skip
    out = [line() for key, line in lines if m[key]]
    if m["snr_db_y_median"] is not None:
        out.append(f"estimated SNR of y: median {m['snr_db_y_median']:.1f} dB (5 % below {m['snr_db_y_p05']:.1f} dB)")
    elif m["periods"] < 2:
        out.append("one period per recording: drift and SNR cannot be estimated (record two or more periods)")
    return out


def _write(path, recipe, plant, p, n_out, u, y, rows, res, rejected, settled, recs, metrics) -> None:
    s, m = u.shape
    ch = min(recipe.solver.chunk_size, max(s, 1))
    g = zarr.open_group(str(path), mode="w")
    act, amp, ph, comb = rows

    def arr(name, data, dims, chunked=True, **attrs):
        data = np.asarray(data)
        chunks = (ch,) + data.shape[1:] if chunked else data.shape
        a = g.create_array(name, shape=data.shape, dtype=data.dtype, chunks=chunks, dimension_names=dims)
        a[:] = data
        a.attrs.update(attrs)

    arr("t_s", np.arange(m) * recipe.grid.period_s / n_out, ("time",), False, unit="s")
    arr("u", u, ("sample", "time"), unit=plant.input_unit)
    arr("y", y, ("sample", "time"), unit=plant.output_unit)
    arr("bins", np.array(recipe.grid.bins), ("bin",), False)
    arr("active", act, ("sample", "bin"))
    arr("amplitude", amp, ("sample", "bin"), unit=plant.input_unit)
    arr("phase", ph, ("sample", "bin"), unit="rad")
    arr("combination", comb, ("sample",), note="-1: no design.csv, read off the measured input")
    arr("signal_id", np.array(recs.ids, dtype=np.int64), ("sample",))
    arr("converged", settled, ("sample",), note="not rejected or rig-unsettled, no drift beyond tolerance + noise")
    arr("diverged", np.zeros(s, dtype=bool), ("sample",))
    arr("rejected", rejected, ("sample",), note="clipped, long gap of missing values, or too short")
    arr("settle_change", np.nan_to_num([c.drift for c in res], nan=0.0), ("sample",), unit=plant.output_unit)
    arr("drift_floor", np.nan_to_num([c.drift_floor for c in res], nan=0.0), ("sample",), unit=plant.output_unit)
    arr("filled", np.array([c.filled for c in res], dtype=np.int64), ("sample",), unit="samples")
    arr("clipped_u", np.array([c.clipped_u for c in res]), ("sample",))
    arr("clipped_y", np.array([c.clipped_y for c in res]), ("sample",))
    arr("snr_db_y", np.array([c.snr_db_y for c in res]), ("sample",), unit="dB")
    arr("snr_db_u", np.array([c.snr_db_u for c in res]), ("sample",), unit="dB")
    arr(
        "snr_db_bin_y",
        np.array([c.snr_db_bin_y for c in res]),
        ("sample", "harmonic"),
        unit="dB",
        note="SNR of the period-averaged coefficient of each harmonic 0..H",
    )
    label_coordinates(g, recipe.grid.f0_hz)
    solver = recipe.solver.model_dump(mode="json")
    solver.update(record_periods=p, record_samples_per_period=n_out)
    g.attrs.update(
        stage=STAGE,
        plant=recipe.plant.model_dump(mode="json"),
        grid=recipe.grid.model_dump(mode="json"),
        solver=solver,
        input_unit=plant.input_unit,
        output_unit=plant.output_unit,
        display_unit=plant.display_unit,
        display_scale=plant.display_scale,
        metrics=metrics,
    )
