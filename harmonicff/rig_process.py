"""The virtual rig as a process of its own: play an excitation folder on the physics model, log it.

    python -m harmonicff.rig_process FOLDER [--snr 30] [--rate HZ] [--periods N] [--plant-param a1=30]

It is what `harmonicff acquire --rig virtual` runs, and what a real rig's script replaces. It reads the
exported periods (inputs.zarr or signals/*.csv) and excitation.json, waits settle_s, logs `--periods`
periods of u and y (default: the export's record_periods, 4 if it asks for fewer than 2) at `--rate`
(default: the export's; it need not divide the period), adds white noise to y at `--snr` dB, and
writes recording.json + recordings.zarr into the folder. Last it writes rig.json:
the rig seconds on its own clock (each signal played from rest: settle_s, then the logged periods) and
its description. `--plant-param` makes the rig's plant differ from the recipe's, as a real one does.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
from pathlib import Path

import numpy as np
import zarr

from .adapters import MAX_RECORD_PERIODS, RIG_FORMAT, RIG_JSON, check_snr
from .errors import UserError
from .feedforward import require_sample_rate
from .recipes import plant_params, validate_recipe, with_plant_overrides
from .resources import require_resources, rig_log_needs
from .rigfiles import read_excitation, read_numeric_csv, regular_file, write_text_in
from .spectral import analyse
from .virtual_rig import RECORD_CHUNK, record_to_zarr

DEFAULT_LOGGED_PERIODS = 4


def exported_inputs(folder: Path) -> np.ndarray:
    """One period of u per signal, as the rig would load it (a folder is data: sizes, names and numbers
    are checked, a damaged file is a UserError naming it)."""
    zpath = folder / "inputs.zarr"
    if zpath.is_dir():
        try:
            u = zarr.open_group(str(zpath), mode="r")["u"]
            values = np.asarray(u[:], dtype=np.float64) if u.dtype.kind in "fiu" and u.ndim == 2 else None
        except Exception as exc:  # zarr raises many types for a malformed store
            raise UserError(f"{zpath}: not a readable table of inputs ({type(exc).__name__}: {exc})") from None
        if values is None or 0 in values.shape or not np.isfinite(values).all():
            raise UserError(f"{zpath}/u: must be a finite numeric table (signals, samples)")
        return values
    files = sorted((folder / "signals").glob("signal_*.csv"))
    if not files:
        raise UserError(f"{folder} holds neither inputs.zarr nor signals/signal_NNNNNN.csv")
    periods = [read_numeric_csv(regular_file(f, folder), allow_missing=False) for f in files]
    if any("u" not in p for p in periods) or len({len(p["u"]) for p in periods}) != 1:
        raise UserError(f"{folder}/signals: every file needs a column u of one period, all of one length")
    return np.stack([p["u"] for p in periods])


def logging_plan(meta: dict, periods: int | None) -> tuple[float, int]:
    """(sample rate [Hz], periods logged) from excitation.json, checked as data."""
    rate, record = meta.get("sample_rate_hz"), meta.get("record_periods", 1)
    if isinstance(rate, bool) or not isinstance(rate, int | float) or not (math.isfinite(rate) and rate > 0):
        raise UserError(f"excitation.json: sample_rate_hz must be a finite number > 0 [Hz], got {rate!r:.40}")
    if isinstance(record, bool) or not isinstance(record, int) or not 1 <= record <= MAX_RECORD_PERIODS:
        raise UserError(
            f"excitation.json: record_periods must be a whole number 1..{MAX_RECORD_PERIODS}, got {record!r:.40}"
        )
    if periods is not None and not 1 <= periods <= MAX_RECORD_PERIODS:
        raise UserError(f"--periods must be 1..{MAX_RECORD_PERIODS}, got {periods}")
    return float(rate), periods or logged_periods(record)


def logged_periods(record_periods: int) -> int:
    """Periods a rig logs for an export that asks for `record_periods`: at least 2, because import
    estimates drift and SNR from their spread; an export asking for one (the solver's record_periods)
    gets the default of 4, a campaign's plan what it asks for."""
    return record_periods if record_periods >= 2 else DEFAULT_LOGGED_PERIODS


def play_folder(
    folder: Path,
    *,
    rate_hz=None,
    periods=None,
    snr_db=None,
    seed=0,
    plant_params=None,
    chains: int | str | None = None,
    judge: str = "model",
) -> dict:
    """Play and log every signal of an excitation folder; returns what rig.json says.

    `chains` None: each signal from rest, recorded after the export's settle_s. Else back to back in
    that many chains, each signal recorded as soon as it has settled (the rig's own judgement, checked
    by import's drift test): it costs its own settling, not the worst case. `judge`: that judgement
    from the model's output ("model") or from the noisy output the logger sees ("noisy")."""
    check_snr(snr_db)  # before the folder is read
    meta = read_excitation(folder)
    if meta is None:
        raise UserError(f"{folder} has no excitation.json: give a folder `harmonicff excite --export` wrote")
    recipe = with_plant_overrides(validate_recipe(meta["recipe"], "excitation.json"), plant_params or {})
    feats = analyse(exported_inputs(folder), recipe.grid.harmonics, 1)
    export_rate, periods = logging_plan(meta, periods)
    if rate_hz is not None:
        require_sample_rate(rate_hz)
    rate = rate_hz or export_rate
    settle_s = float(meta["settle_s"])
    chains = chain_count(chains, len(feats))
    per_signal = rate * recipe.grid.period_s * periods  # samples in a signal's log
    memory, disk = rig_log_needs(len(feats), per_signal, min(len(feats), RECORD_CHUNK))
    what = f"the rig's log of {len(feats):,} signals, {periods} periods each at {rate:g} Hz ({per_signal:.3g} samples)"
    require_resources(memory, disk, folder, what, fix="lower --rate or --periods")
    logged = record_to_zarr(
        folder,
        recipe,
        feats,
        rate_hz=rate,
        periods=periods,
        start_s=0.0 if chains else settle_s,
        snr_db=snr_db,
        seed=noise_seed(seed, feats),
        chains=chains,
        judge=judge,
    )
    period = recipe.grid.period_s
    # on the rig's clock: from rest, settle_s and the logged periods; back to back, its own settling
    played = logged.periods_played
    per_signal = (played + periods) * period if chains else np.full(len(feats), settle_s + periods * period)
    run = {
        "format": RIG_FORMAT,
        "rig_seconds": float(per_signal.sum()),
        "signals": len(feats),
        "per_signal_s": per_signal.tolist(),
        "rig": {
            "name": "harmonicff virtual rig",
            "plant": recipe.plant.model_dump(mode="json"),
            "sample_rate_hz": rate,
            "snr_db": snr_db,
            "noise_std_median": float(np.median(logged.noise_std)) if len(feats) else None,
            "playback": f"back to back in {chains} chains" if chains else "one signal at a time from rest",
            "settling_judged_from": "the noisy output" if judge == "noisy" else "the model's output",
        },
    }
    write_text_in(folder, RIG_JSON, json.dumps(run, indent=2))
    return run


def noise_seed(seed: int, features: np.ndarray) -> int:
    """The noise draw of a batch: fresh for every batch a rig plays (as a real rig's noise is), the same
    for the same inputs and seed (a replayed batch is the same data)."""
    digest = hashlib.sha256(np.ascontiguousarray(features, dtype=np.float64).tobytes())
    digest.update(str(int(seed)).encode())
    return int.from_bytes(digest.digest()[:8], "little")


AUTO_CHAIN_LENGTH = 8  # signals per chain at least, with --chains auto
AUTO_MIN_CHAINS = 16


def chain_count(chains: int | str | None, signals: int) -> int | None:
    """Chains the batch is played in: a number, None (from rest), or 'auto': as many chains as keep each at
    least AUTO_CHAIN_LENGTH signals long, and at least AUTO_MIN_CHAINS. A chain is one rig playing back to
    back; the rig seconds are summed over every signal whichever way they are split, and more chains are
    only faster to simulate (each chain starts from rest once)."""
    if chains == "auto":
        return max(AUTO_MIN_CHAINS, math.ceil(signals / AUTO_CHAIN_LENGTH))
    if chains is not None and (isinstance(chains, bool) or not isinstance(chains, int) or chains < 1):
        raise UserError(f"--chains must be a whole number >= 1 or 'auto', got {chains!r}")
    return chains


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="an excitation export (harmonicff excite --export)")
    ap.add_argument("--rate", type=float, default=None, help="logger sample rate [Hz]")
    ap.add_argument("--periods", type=int, default=None, help="periods logged (default: the export's, >= 2)")
    ap.add_argument("--snr", type=float, default=None, help="white noise on y, SNR in dB (default: none)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plant-param", action="append", default=[], help="NAME=VALUE: the rig's plant differs")
    ap.add_argument("--chains", default=None, help="play back to back in N chains, or auto (default: from rest)")
    ap.add_argument(
        "--judge",
        choices=("model", "noisy"),
        default="model",
        help="judge each signal settled from the model's output or, as a rig must, from the noisy output",
    )
    a = ap.parse_args(argv)
    chains = a.chains if a.chains in (None, "auto") else (int(a.chains) if a.chains.isdigit() else a.chains)
    try:
        run = play_folder(
            a.folder,
            rate_hz=a.rate,
            periods=a.periods,
            snr_db=a.snr,
            seed=a.seed,
            plant_params=plant_params(a.plant_param),
            chains=chains,
            judge=a.judge,
        )
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"logged {run['signals']} signals, {run['rig_seconds']:.6g} s of rig time", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
