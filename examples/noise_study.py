"""Noise study: the test-rig workflow with clean and with noisy measurements, side by side.

For each SNR (and once without noise) it chains the CLI a rig user would run -
excite -> (virtual rig) -> import -> spectra -> fit-surrogate -> fit-generator -> validate - and
tabulates the SNR the import estimated, the surrogate's error against the noise-free plant on fresh
signals, and the tracking errors validate measures on the physics plant.

    python examples/noise_study.py --plant friction --scale laptop --snr 30
    python examples/noise_study.py --plant eha --scale laptop --samples 30000 --snr 30
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

REFS = {"friction": ["sin7deg", "sin10deg"], "eha": ["twoharm", "threeharm", "square45mm"]}
HERE = Path(__file__).resolve().parent


def cli(*args: str) -> str:
    return subprocess.run(["harmonicff", *args], check=True, capture_output=True, text=True).stdout.strip()


def surrogate_error_on_fresh_signals(store: str, sur_key: str, fresh_spectra: str) -> float:
    """MSE (display units^2) of a surrogate against noise-free simulated spectra it never saw."""
    from harmonicff.modelio import load_surrogate
    from harmonicff.pipeline.common import open_zarr
    from harmonicff.store import Store

    st = Store(store)
    model, params = load_surrogate(st.resolve(sur_key).file("model.pt"))
    g = open_zarr(st.resolve(fresh_spectra))
    ok = g["usable"][:]
    with torch.no_grad():
        pred = model(torch.as_tensor(g["U"][:][ok])).numpy()
    return float(np.mean(((pred - g["Y"][:][ok]) * float(params["display_scale"])) ** 2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", default="friction")
    ap.add_argument("--scale", default="laptop")
    ap.add_argument("--samples", type=int, default=None, help="signals (default: the recipe's)")
    ap.add_argument("--snr", type=float, nargs="+", default=[30.0])
    ap.add_argument("--periods", type=int, default=4)
    ap.add_argument("--store", default=".harmonicff")
    ap.add_argument("--work", default="rig_runs", help="folder for the exports and recordings")
    ap.add_argument("--out", default="docs/results")
    a = ap.parse_args()
    st = ["--store", a.store, "--quiet"]
    rcp = ["--plant", a.plant, "--scale", a.scale]
    n = ["--samples", str(a.samples)] if a.samples else []
    # fresh noise-free signals (another design seed) to judge each surrogate against the plant itself
    fresh = cli("simulate", *rcp, "--samples", "2000", "--seed", "12345", *st)
    fresh_spec = cli("spectra", "--from", fresh, *st)
    rows = []
    for snr in [None, *a.snr]:
        tag = "clean" if snr is None else f"snr{snr:g}"
        print(f"== {tag}", file=sys.stderr, flush=True)
        run = Path(a.work) / a.plant / tag
        shutil.rmtree(run, ignore_errors=True)
        cli("excite", *rcp, *n, "--export", str(run), "--format", "zarr")
        rig = [sys.executable, str(HERE / "virtual_rig.py"), str(run), "--periods", str(a.periods)]
        subprocess.run(rig + (["--snr", str(snr)] if snr is not None else []), check=True)
        imp = cli("import", str(run), *st)
        spec = cli("spectra", "--from", imp, *st)
        sur = cli("fit-surrogate", "--from", spec, *rcp, *st)
        gen = cli("fit-generator", "--from", sur, *rcp, *st)
        im = json.loads(cli("show", imp, "--store", a.store))["metrics"]
        row = {
            "data": tag,
            "snr_db_put_in": snr,
            "snr_db_estimated": im["snr_db_y_median"],
            "usable": im["usable"],
            "signals": im["signals"],
            "surrogate_mse_vs_plant": surrogate_error_on_fresh_signals(a.store, sur, fresh_spec),
        }
        for ref in REFS[a.plant]:
            m = json.loads(cli("validate", "--from", gen, "--ref", ref, *st, "--json"))
            row[ref] = m["max_abs_error"]
            row["unit"] = m["unit"]
            row["class_time_mse"] = next(v for k, v in m["validation_references"].items() if k.startswith("time"))
            row["report_data_line"] = m["data"]
        rows.append(row)
    out = Path(a.out) / a.plant
    out.mkdir(parents=True, exist_ok=True)
    (out / "noise.json").write_text(json.dumps(rows, indent=2))
    u = rows[0]["unit"]
    head = ["data", "SNR estimated", "usable", f"surrogate MSE vs plant ({u}²)"]
    head += [f"{r} max abs e ({u})" for r in REFS[a.plant]] + [f"class time MSE ({u}²)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        est = "—" if r["snr_db_estimated"] is None or r["snr_db_put_in"] is None else f"{r['snr_db_estimated']:.1f} dB"
        if r["snr_db_put_in"] is None and r["snr_db_estimated"] is not None:
            est = f"{r['snr_db_estimated']:.0f} dB (noise-free)"
        lines.append(
            f"| {r['data']} | {est} | {r['usable']}/{r['signals']} | {r['surrogate_mse_vs_plant']:.3g} | "
            + " | ".join(f"{r[ref]:.3g}" for ref in REFS[a.plant])
            + f" | {r['class_time_mse']:.3g} |"
        )
    (out / "noise.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
