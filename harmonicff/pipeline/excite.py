"""excite: write the recipe's excitation design as files a test rig can play (no simulator needed).

The signals are the same multisines `simulate` integrates (the same design table, bit for bit), one
period each at the rig's sample rate; excitation.json says how long to play them, how long to wait
before recording, and how many periods to record. The folder is outside the store: it goes to a rig.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import math
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import excitation as excitation_mod
from .._version import __version__
from ..errors import UserError
from ..feedforward import require_sample_rate
from ..plants import build_plant
from ..resources import excite_needs, require_resources
from ..rigfiles import EXCITATION_FORMAT, NAME, write_excitation
from ..schemas import Recipe
from ..spectral import bin_amplitudes, synthesise


@dataclass
class ExciteResult:
    """What `excite --export` wrote: the folder, the signals, their rate [Hz] and how long to play them [s]."""

    folder: Path
    signals: int
    rate_hz: float
    samples_per_period: int
    settle_s: float
    play_periods: int
    record_periods: int
    files: int


def settle_time_s(recipe: Recipe, plant) -> float:
    """How long the rig should play before recording: the rig's own figure, or for a simulated plant
    the longest settling simulate allows (solver.max_settle_periods periods)."""
    if recipe.plant.kind == "rig":
        return float(plant.settle_s)
    return recipe.solver.max_settle_periods * recipe.grid.period_s


def default_rate_hz(recipe: Recipe) -> float:
    """The rate the signals are exported at when the rig's is not given: the recipe's recorded samples
    per period [Hz]."""
    return recipe.solver.record_samples_per_period * recipe.grid.f0_hz


LEADING_COLUMNS = ("signal", "combination")  # every design.csv excite writes begins with these


def design_table(des, bins) -> dict[str, np.ndarray]:
    """The excitation design as columns per bin (active, amplitude [input unit], phase [rad]), one row per signal."""
    cols: dict[str, np.ndarray] = dict(zip(LEADING_COLUMNS, (np.arange(des.size), des.combination), strict=True))
    for j, k in enumerate(bins):
        cols[f"active_{k}"] = des.active[:, j].astype(np.int64)
        cols[f"amplitude_{k}"] = des.amplitude[:, j]
        cols[f"phase_rad_{k}"] = des.phase[:, j]
    return cols


def feature_table(features: np.ndarray, bins: list[int]) -> dict[str, np.ndarray]:
    """The design table (design.csv) of arbitrary packed inputs: a bin is active where it carries
    amplitude; amplitude [input unit] and phase [rad] of A sin(k w0 t + phi); DC signed."""
    s = len(features)
    amps = bin_amplitudes(features)
    cols: dict[str, np.ndarray] = dict(
        zip(LEADING_COLUMNS, (np.arange(s), np.full(s, -1, dtype=np.int64)), strict=True)
    )
    for k in bins:
        if k == 0:
            amp, ph = features[:, 0], np.zeros(s)
        else:
            amp, ph = amps[:, k], np.arctan2(features[:, 2 * k - 1], -features[:, 2 * k])
        cols[f"active_{k}"] = (np.abs(amp) > 0).astype(np.int64)
        cols[f"amplitude_{k}"] = amp
        cols[f"phase_rad_{k}"] = ph
    return cols


EXPORT_FILES = ("signals", "inputs.zarr", "design.csv", "excitation.json")


def remove_previous_export(folder: Path) -> None:
    """Remove what an earlier excite wrote into `folder` (so no stale signal of a larger design is left);
    other files are kept. An export cut short (no excitation.json yet) is removed too, but a `signals/`
    holding anything not named signal_NNNNNN.csv, or a design.csv without excite's header, is not
    excite's and is refused: `--force` on the wrong folder (a project's own `signals/`) would delete it."""
    foreign = []
    sig = folder / "signals"
    if sig.is_dir() and not sig.is_symlink():
        foreign += [f"signals/{p.name}" for p in sig.iterdir() if not (p.is_file() and NAME.fullmatch(p.name))]
    design = folder / "design.csv"
    if design.is_file():
        with design.open("rb") as fh:  # its header only: a paper-scale design.csv is hundreds of MB
            if not fh.read(64).startswith(",".join(LEADING_COLUMNS).encode()):
                foreign.append("design.csv")
    if foreign:
        raise UserError(
            f"{folder} holds {', '.join(foreign[:3])}{' …' if len(foreign) > 3 else ''}, which excite did not "
            "write: --force would delete it; choose another folder for the export"
        )
    for name in EXPORT_FILES:
        p = folder / name
        if p.is_symlink() or p.is_file():
            p.unlink()
        elif p.is_dir():
            shutil.rmtree(p)


# A period logged at more samples than this is a mistyped rate (1e8 for 1e3 Hz), not a rig: the disk
# check lets it through while there is room, and the CSVs then take minutes and gigabytes to write.
MAX_SAMPLES_PER_PERIOD = 1_000_000


def export_samples_per_period(recipe: Recipe, rate_hz: float) -> int:
    """Samples per period at the rig's rate [-]; UserError unless whole, above Nyquist and at most
    `MAX_SAMPLES_PER_PERIOD`."""
    require_sample_rate(rate_hz)
    grid, rate = recipe.grid, float(rate_hz)
    n = rate * grid.period_s
    if not math.isfinite(n) or abs(n - round(n)) > 1e-9 * max(n, 1.0):
        lo = max(1, math.floor(n))
        raise UserError(
            f"--rate {rate:g} Hz gives {n:.6g} samples per period of {grid.period_s:g} s; a rig plays a "
            f"period on whole samples: use a multiple of f0 = {grid.f0_hz:g} Hz, e.g. {lo * grid.f0_hz:g} or "
            f"{(lo + 1) * grid.f0_hz:g} Hz"
        )
    n = round(n)
    if n > MAX_SAMPLES_PER_PERIOD:
        raise UserError(
            f"--rate {rate:g} Hz gives {n:,} samples per period of {grid.period_s:g} s, more than "
            f"{MAX_SAMPLES_PER_PERIOD:,}: is the rate mistyped? The grid needs at least "
            f"{(2 * grid.harmonics + 2) * grid.f0_hz:g} Hz"
        )
    if n < 2 * grid.harmonics + 2:
        raise UserError(
            f"--rate {rate:g} Hz gives {n} samples per period: too few for {grid.harmonics} harmonics "
            f"(Nyquist); use at least {(2 * grid.harmonics + 2) * grid.f0_hz:g} Hz"
        )
    return n


def run_excite(
    recipe: Recipe,
    folder: Path,
    *,
    scale: str = "",
    rate_hz: float | None = None,
    fmt: str = "csv",
    force: bool = False,
) -> ExciteResult:
    """Write the excitation files into `folder`; refuses a non-empty folder unless `force`."""
    folder = Path(folder)
    if fmt not in ("csv", "zarr"):
        raise UserError(f"unknown --format {fmt!r}: use csv (one file per signal) or zarr (one table)")
    grid = recipe.grid
    rate = float(rate_hz) if rate_hz is not None else default_rate_hz(recipe)
    n = export_samples_per_period(recipe, rate)
    if folder.exists() and not folder.is_dir():
        raise UserError(f"--export {folder} is a file: give a folder to write the signals into")
    if folder.exists() and any(folder.iterdir()) and not force:
        raise UserError(f"{folder} is not empty: choose a new folder for the export, or pass --force to overwrite")
    mem, disk = excite_needs(recipe.excitation.samples, grid.n_features, len(grid.bins), n)
    require_resources(mem, disk, folder, "excite", fix="lower --samples or --rate")
    des = excitation_mod.design(grid, recipe.excitation)
    return export_features(
        recipe,
        folder,
        des.features(grid.harmonics),
        design_table(des, grid.bins),
        scale=scale,
        rate_hz=rate,
        fmt=fmt,
        force=force,
    )


def refuse_beyond_actuator_limit(recipe: Recipe, u_period: np.ndarray, input_unit: str) -> None:
    """UserError, before anything is written for a rig, if a signal's table (signals, samples) [input
    unit] reaches beyond the generator's actuator limit on peak |u|: harmonicff never has a rig played
    past the limit the user gave. A campaign's and refine's own signals are scaled under it beforehand
    (counted); a design of the user's ranges that crosses it is theirs to change."""
    limit = recipe.generator.peak_input_limit
    if limit is None or len(u_period) == 0:
        return
    peak = np.abs(u_period).max(axis=1)
    over = peak > limit * (1 + 1e-9)
    if over.any():
        raise UserError(
            f"{int(over.sum())} of {len(peak)} signals would reach peak |u| up to {peak.max():.6g} {input_unit}, "
            f"beyond generator.peak_input_limit ({limit:.6g} {input_unit}), the actuator's limit: nothing was "
            f"written. Narrow excitation.ac_amplitude or excitation.max_components (or the DC range) so that "
            f"their sum stays under the limit, or raise the limit if the actuator takes more"
        )


def export_features(
    recipe: Recipe,
    folder: Path,
    features: np.ndarray,
    table: dict[str, np.ndarray],
    *,
    scale: str = "",
    rate_hz: float,
    fmt: str = "zarr",
    force: bool = False,
    note: str = "",
    record_periods: int | None = None,
    u_period: np.ndarray | None = None,
) -> ExciteResult:
    """Write packed input spectra (S, 2H+1) [SI] with their design table as an excitation export at
    `rate_hz` (a whole number of samples per period, checked by the caller); `note` says where the
    signals come from when they are not the recipe's design (a campaign round); `record_periods`: the
    periods the rig should log (default: the solver's); `u_period`: the table to write, one period per
    signal (default: synthesised from the features; a rig that was sent a table keeps it bit for bit)."""
    grid = recipe.grid
    record = record_periods or recipe.solver.record_periods
    n = round(rate_hz * grid.period_s)
    plant = build_plant(recipe.plant)
    u = synthesise(features, grid.harmonics, n) if u_period is None else np.asarray(u_period, dtype=np.float64)
    if u_period is None:
        refuse_beyond_actuator_limit(recipe, u, plant.input_unit)
    settle = settle_time_s(recipe, plant)
    settle_periods = math.ceil(settle / grid.period_s - 1e-9)
    meta = {
        "format": EXCITATION_FORMAT,
        "harmonicff_version": __version__,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "plant": recipe.name,
        "scale": scale,
        "signals": len(features),
        "sample_rate_hz": float(rate_hz),
        "samples_per_period": n,
        "period_s": grid.period_s,
        "settle_s": settle,
        "record_periods": record,
        "play_periods": settle_periods + record,
        "play_s": (settle_periods + record) * grid.period_s,
        "input_unit": plant.input_unit,
        "output_unit": plant.output_unit,
        "files": "signals/signal_NNNNNN.csv (t_s,u)" if fmt == "csv" else "inputs.zarr (u: signals x samples)",
        "how_to_play": (
            "play each signal's period repeatedly for play_periods periods from t = 0; record u and y at "
            "any rate from t >= settle_s to the end (at least record_periods whole periods, more for the "
            "noise estimate); write recording.json and recordings/ as the README says, then "
            "`harmonicff import DIR`"
        ),
        "design_sha256": hashlib.sha256(np.ascontiguousarray(features).tobytes()).hexdigest(),
        "recipe": recipe.model_dump(mode="json"),
    }
    if note:
        meta["design"] = note
    if force:
        remove_previous_export(folder)
    files = write_excitation(folder, meta=meta, design_table=table, u_period=u, rate_hz=rate_hz, fmt=fmt)
    return ExciteResult(folder, len(features), float(rate_hz), n, settle, meta["play_periods"], record, len(files))
