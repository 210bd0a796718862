"""Data-size study: tracking on the physics plant against the number of simulated signals.

Runs every stage, chained by key, at several data sizes with the same recipe otherwise, then
tabulates and plots the validation metrics, so you can see how much data your own plant will need.

    python examples/data_size_study.py --plant eha --scale laptop --sizes 7500 15000 30000 120000
    python examples/data_size_study.py --plant eha --recipe examples/eha_data_size.toml   # what the README shows
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import harmonicff as hff

REFS = {"friction": ["sin7deg", "sin10deg"], "eha": ["twoharm", "threeharm", "square45mm"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", default="eha")
    ap.add_argument("--scale", default="laptop")
    ap.add_argument("--recipe", default=None, help="a recipe file instead of the built-in one for --plant")
    ap.add_argument("--sizes", type=int, nargs="+", default=[7500, 15000, 30000, 120000])
    ap.add_argument("--store", default=".harmonicff")
    ap.add_argument("--out", default="docs/results")
    a = ap.parse_args()
    store = hff.Store(a.store)
    rows = []
    for n in a.sizes:
        print(f"== {n} signals", file=sys.stderr, flush=True)
        # the learning stages get the recipe explicitly: a cached parent may record another recipe's settings
        recipe, scale = hff.load_recipe(a.recipe or a.plant, a.scale, {"excitation": {"samples": n}})
        sim = hff.run_simulate(recipe, store, scale=scale)
        spec = hff.run_spectra(store, from_key=sim.artifact.key)
        sur = hff.run_fit_surrogate(store, from_key=spec.artifact.key, recipe=recipe)
        gen = hff.run_fit_generator(store, from_key=sur.artifact.key, recipe=recipe)
        row = {"signals": n, "surrogate": sur.summary}
        for ref in REFS[a.plant]:
            m = hff.run_validate(store, from_key=gen.artifact.key, ref_name=ref, recipe=recipe).metrics
            row[ref] = {
                "max_abs_error": m.max_abs_error,
                "max_error_at_input_bins": m.max_error_at_input_bins,
                "unit": m.unit,
            }
            row["class"] = m.validation_references.model_dump() if m.validation_references else {}
        rows.append(row)
    out = Path(a.out) / a.plant
    out.mkdir(parents=True, exist_ok=True)
    (out / "data_size.json").write_text(json.dumps(rows, indent=2))
    unit = rows[0][REFS[a.plant][0]]["unit"]
    head = ["signals", "surrogate val MSE", *[f"{r} max abs e" for r in REFS[a.plant]], "class time MSE"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        val = next((v for k, v in r["surrogate"].items() if k.startswith("val_mse")), float("nan"))
        cls = next((v for k, v in r["class"].items() if k.startswith("time_mse")), float("nan"))
        lines.append(
            f"| {r['signals']:,} | {val:.3g} {unit}² | "
            + " | ".join(f"{r[ref]['max_abs_error']:.3g} {unit}" for ref in REFS[a.plant])
            + f" | {cls:.3g} {unit}² |"
        )
    (out / "data_size.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    from harmonicff.report import figure, legend_outside, plain_log_axis, plain_pyplot, save

    plt = plain_pyplot()
    fig, ax = figure(plt, 1, 1, (9, 4))
    ns = [r["signals"] for r in rows]
    for ref in REFS[a.plant]:
        ax.plot(ns, [r[ref]["max_abs_error"] for r in rows], "o-", label=f"{ref}: max |e|")
    ax.plot(
        ns,
        [next((v for k, v in r["class"].items() if k.startswith("time_mse")), float("nan")) for r in rows],
        "k--s",
        label=f"class time MSE [{unit}²]",
    )
    drawn = [v for line in ax.get_lines() for v in line.get_ydata()]
    plain_log_axis(ax, np.asarray(drawn, dtype=float))
    plain_log_axis(ax, np.asarray(ns, dtype=float), axis="x")
    ax.set(
        xlabel="simulated signals",
        ylabel=f"[{unit}] / [{unit}²]",
        title=f"{a.plant}: tracking on the plant vs data size ({a.scale} scale)",
    )
    ax.grid(True, which="both", alpha=0.3)
    legend_outside(ax)
    save(plt, fig, out / "data_size.png")


if __name__ == "__main__":
    main()
