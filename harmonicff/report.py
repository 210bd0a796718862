"""Figures and the markdown report of validate (matplotlib, headless)."""

from __future__ import annotations

import numpy as np

from .spectral import analyse, bin_amplitudes, synthesis_matrix

COLORS = {
    "data_driven": "tab:blue",
    "data_driven_polished": "tab:green",
    "analytic_truncated": "tab:red",
    "refined": "tab:purple",
}
LABELS = {
    "data_driven": "data-driven (G)",
    "data_driven_polished": "data-driven (G, polished through F)",
    "analytic_truncated": "analytic c(v), truncated",
    "refined": "refined on the plant",
}


def plain_pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # names (references, recipes) are the user's text, never markup: "$\\x{y}$" is drawn as typed
    plt.rcParams["text.parse_math"] = False
    return plt


def write_figures(folder, recipe, ref, played, names, rows, results, surrogate, scale, unit, v, spp):
    plt = plain_pyplot()
    grid = recipe.grid
    h = grid.harmonics
    freqs = np.arange(h + 1) * grid.f0_hz
    m = v.measure_periods * spp
    t_ss = played.t[-m:]
    th = 2 * np.pi * grid.f0_hz * t_ss
    B = synthesis_matrix(h, th)
    yr = ref.on_grid(grid, t_ss) * scale
    in_unit = "V" if recipe.plant.kind == "friction" else "A"
    width = 0.8 * grid.f0_hz / max(1, len(names))

    # 1. frequency-domain input: analytic vs data-driven
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for i, n in enumerate(names):
        ax.bar(
            freqs + (i - (len(names) - 1) / 2) * width, bin_amplitudes(rows[n]), width, label=LABELS[n], color=COLORS[n]
        )
    ax.set(xlabel="frequency [Hz]", ylabel=f"|U| [{in_unit}]", title=f"Feedforward input spectrum: {ref.name}")
    ax.set_xticks(freqs)
    ax.legend()
    fig.tight_layout()
    fig.savefig(folder / "input_spectrum.png", dpi=120)
    plt.close(fig)

    # 2. time-domain tracking: reference, plant, surrogate; input below
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a1.plot(t_ss, yr, "k--", lw=2, label="reference (grid part)")
    for i, n in enumerate(names):
        a1.plot(t_ss, played.y[i, -m:] * scale, color=COLORS[n], label=f"plant, {LABELS[n]}")
        ys = B @ np.asarray(results[n]["surrogate_y_features"]) * scale
        a1.plot(t_ss, ys, color=COLORS[n], ls=":", lw=2, label=f"surrogate, {LABELS[n]}")
        a2.plot(t_ss, played.u[i, -m:], color=COLORS[n], label=LABELS[n])
    a1.set(ylabel=f"y [{unit}]", title=f"Tracking after steady state: {ref.name}")
    a1.legend(fontsize=8)
    a2.set(xlabel="t [s] (steady-state window)", ylabel=f"u [{in_unit}]")
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "tracking_time.png", dpi=120)
    plt.close(fig)

    # 3. frequency-domain tracking and input
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    wb = 0.8 * grid.f0_hz / (1 + 2 * len(names))
    a1.bar(freqs - len(names) * wb, bin_amplitudes(ref.features) * scale, wb, color="k", label="reference")
    for i, n in enumerate(names):
        a1.bar(
            freqs + (2 * i - len(names) + 1) * wb,
            bin_amplitudes(np.asarray(results[n]["y_features"])) * scale,
            wb,
            color=COLORS[n],
            label=f"plant, {LABELS[n]}",
        )
        a1.bar(
            freqs + (2 * i - len(names) + 2) * wb,
            bin_amplitudes(np.asarray(results[n]["surrogate_y_features"])) * scale,
            wb,
            color=COLORS[n],
            alpha=0.4,
            label=f"surrogate, {LABELS[n]}",
        )
        a2.bar(
            freqs + (i - (len(names) - 1) / 2) * width, bin_amplitudes(rows[n]), width, color=COLORS[n], label=LABELS[n]
        )
    a1.set(ylabel=f"|Y| [{unit}]", title=f"Frequency-domain tracking: {ref.name}")
    a1.legend(fontsize=8)
    a2.set(xlabel="frequency [Hz]", ylabel=f"|U| [{in_unit}]")
    a2.set_xticks(freqs)
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "tracking_freq.png", dpi=120)
    plt.close(fig)

    # 4. error in time (whole run, from rest) and frequency (grid and beyond)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6))
    yr_all = ref.on_grid(grid, played.t) * scale
    hx = min(3 * h, spp // 2 - 1)
    for i, n in enumerate(names):
        a1.plot(
            played.t,
            played.y[i] * scale - yr_all,
            color=COLORS[n],
            lw=0.8,
            label=f"{LABELS[n]}: max|e| = {results[n]['max_abs_error']:.3g} {unit} (steady)",
        )
        e_ss = played.y[i, -m:] * scale - yr
        fe = bin_amplitudes(analyse(e_ss[None, :], hx, v.measure_periods)[0])
        a2.bar(
            np.arange(hx + 1) * grid.f0_hz + (i - (len(names) - 1) / 2) * width,
            fe,
            width,
            color=COLORS[n],
            label=LABELS[n],
        )
    a1.axvspan(played.t[-m], played.t[-1], color="0.9", label="measured window")
    a1.set(xlabel="t [s]", ylabel=f"e [{unit}]", title=f"Tracking error: {ref.name}")
    a1.legend(fontsize=8)
    a2.axvline(h * grid.f0_hz + grid.f0_hz / 2, color="0.5", ls="--", lw=1)
    a2.set(xlabel="frequency [Hz] (dashed: edge of the grid)", ylabel=f"|E| [{unit}]", yscale="log")
    a2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "error.png", dpi=120)
    plt.close(fig)

    # 5. control input in time and frequency
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5))
    for i, n in enumerate(names):
        a1.plot(t_ss, played.u[i, -m:], color=COLORS[n], label=LABELS[n])
        a2.bar(
            freqs + (i - (len(names) - 1) / 2) * width, bin_amplitudes(rows[n]), width, color=COLORS[n], label=LABELS[n]
        )
    a1.set(xlabel="t [s]", ylabel=f"u [{in_unit}]", title=f"Control input: {ref.name}")
    a2.set(xlabel="frequency [Hz]", ylabel=f"|U| [{in_unit}]")
    a2.set_xticks(freqs)
    a1.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "input.png", dpi=120)
    plt.close(fig)


def data_line(d: dict) -> str:
    """One sentence on the training data: simulated, or imported with its estimated SNR and defects."""
    if not d:
        return "Training data: unknown (the data artifact is no longer in the store)."
    if d["source"] == "simulate":
        return (
            f"Training data: simulated ({d.get('signals')} signals, {d.get('flagged', 0)} flagged), "
            f"artifact {d['key'][:16]}."
        )
    snr = d.get("snr_db_y_median")
    snr_text = (
        f"estimated SNR of y {snr:.1f} dB (median; 5 % of recordings below {d.get('snr_db_y_p05'):.1f} dB)"
        if snr is not None
        else "SNR not estimated (one period per recording)"
    )
    defects = [
        f"{d[k]} {label}"
        for k, label in (
            ("rejected_clipped", "clipped"),
            ("rejected_missing", "with long gaps"),
            ("rejected_short", "too short"),
            ("drifting", "drifting"),
        )
        if d.get(k)
    ]
    return (
        f"Training data: imported recordings ({d.get('usable')} usable of {d.get('signals')}; "
        + (", ".join(defects) + " excluded; " if defects else "")
        + (f"{d['filled_samples']} missing samples filled; " if d.get("filled_samples") else "")
        + ("resampled onto whole periods; " if d.get("resampled") else "")
        + f"{snr_text}), artifact {d['key'][:16]}."
    )


def write_markdown(path, report: dict) -> None:
    m = report["metrics"]
    u = report["unit"]
    lines = [
        f"# Validation: {report['reference']['name']}",
        "",
        report["reference"]["description"],
        "",
        "| input | max abs e | RMS e | max abs e vs full reference | components |",
        "|---|---|---|---|---|",
    ]
    for n, r in report["results"].items():
        lines.append(
            f"| {n} | {r['max_abs_error']:.4g} {u} | {r['rms_error']:.4g} {u} | "
            f"{r['max_abs_error_full_reference']:.4g} {u} | {r['input_components']} |"
        )
    lines += ["", "Error per grid bin |E_k| (" + u + "):", ""]
    for n, r in report["results"].items():
        lines.append(f"- {n}: " + ", ".join(f"{x:.3g}" for x in r["error_per_bin"]))
    if m.get("validation_references"):
        vr = m["validation_references"]
        lines += [
            "",
            f"Validation references ({vr['references']}): "
            + ", ".join(f"{k} = {v:.4g}" for k, v in vr.items() if k != "references"),
        ]
    if m.get("warnings"):
        lines += ["", "**Outside the training class:**"] + [f"- {w}" for w in m["warnings"]]
    lines += ["", data_line(m.get("data") or {})]
    lines += [
        "",
        "![input spectrum](figures/input_spectrum.png)",
        "![time](figures/tracking_time.png)",
        "![freq](figures/tracking_freq.png)",
        "![error](figures/error.png)",
        "![input](figures/input.png)",
    ]
    path.write_text("\n".join(lines) + "\n")
