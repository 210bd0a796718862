"""A virtual test rig: play an excitation export on the physics model and log it like a rig would.

    harmonicff excite --plant friction --scale quick --export run/ --format zarr
    python examples/virtual_rig.py run/ --snr 30 --periods 4
    harmonicff import run/ && harmonicff spectra && ...

Reads the exported periods (inputs.zarr or signals/*.csv) and excitation.json, waits settle_s, logs
`--periods` periods of u and y at `--rate` (default: the export's rate; it need not divide the period),
adds white noise to y at `--snr` dB, and writes recording.json + recordings.zarr into the same folder.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import zarr

from harmonicff.recipes import validate_recipe
from harmonicff.spectral import analyse
from harmonicff.virtual_rig import record_to_zarr


def exported_inputs(folder: Path) -> np.ndarray:
    """One period of u per signal, as the rig would load it."""
    if (folder / "inputs.zarr").is_dir():
        return zarr.open_group(str(folder / "inputs.zarr"), mode="r")["u"][:]
    files = sorted((folder / "signals").glob("signal_*.csv"))
    return np.stack([np.loadtxt(f, delimiter=",", skiprows=1)[:, 1] for f in files])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="an excitation export (harmonicff excite --export)")
    ap.add_argument("--rate", type=float, default=None, help="logger sample rate [Hz]")
    ap.add_argument("--periods", type=int, default=4, help="periods logged after settle_s")
    ap.add_argument("--snr", type=float, default=None, help="white noise on y, SNR in dB (default: none)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    meta = json.loads((a.folder / "excitation.json").read_text())
    recipe = validate_recipe(meta["recipe"], "excitation.json")
    u = exported_inputs(a.folder)
    feats = analyse(u, recipe.grid.harmonics, 1)
    rate = a.rate or meta["sample_rate_hz"]
    noise = record_to_zarr(
        a.folder, recipe, feats, rate_hz=rate, periods=a.periods, start_s=meta["settle_s"], snr_db=a.snr, seed=a.seed
    )
    print(
        f"logged {len(feats)} signals, {a.periods} periods at {rate:g} Hz after {meta['settle_s']:g} s"
        + (f", noise std median {np.median(noise):.3g} {meta['output_unit']} ({a.snr:g} dB)" if a.snr else ""),
        file=sys.stderr,
    )


if __name__ == "__main__":
    main()
