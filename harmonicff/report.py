"""Figures and the markdown report of validate (matplotlib, headless)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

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
    """matplotlib's pyplot, headless, with math text off (names are drawn as typed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # names (references, recipes) are the user's text, never markup: "$\\x{y}$" is drawn as typed
    plt.rcParams["text.parse_math"] = False
    return plt


@dataclass(frozen=True)
class FigureInputs:
    """What validate's figures show: the inputs played on the plant (by name), their results, the
    surrogate's prediction, and the units."""

    recipe: Any
    ref: Any
    played: Any
    names: list[str]
    rows: dict[str, np.ndarray]
    results: dict[str, dict]
    surrogate: Any
    scale: float
    unit: str
    validation: Any
    spp: int


def write_figures(folder, f: FigureInputs) -> None:
    """validate's five figures, as PNG files in `folder`."""
    plt = plain_pyplot()
    for draw in (_input_spectrum, _tracking_time, _tracking_freq, _error, _input):
        draw(plt, folder, f, *_common(f))


def _input_bar(ax, f: FigureInputs, name: str, i: int, freqs, width: float) -> None:
    """The i-th input's |U_k| per harmonic, beside the others'."""
    offset = (i - (len(f.names) - 1) / 2) * width
    ax.bar(freqs + offset, bin_amplitudes(f.rows[name]), width, color=COLORS[name], label=LABELS[name])


def plain_log_axis(ax, values: np.ndarray, axis: str = "y", decades: float = 6.0) -> None:
    """A log axis labelled in plain numbers (mathtext is off, so matplotlib's own 10^k labels would be
    drawn as their TeX source), floored `decades` below the largest value so round-off (1e-17 bars)
    does not stretch it."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v) & (v > 0)]
    getattr(ax, f"set_{axis}scale")("log")
    if v.size:
        top = float(v.max())
        getattr(ax, f"set_{axis}lim")(max(float(v.min()), top * 10.0**-decades) / 2, top * 2)
    target = ax.yaxis if axis == "y" else ax.xaxis
    plain = FuncFormatter(lambda x, _: f"{x:.2g}")
    target.set_major_formatter(plain)
    lo, hi = getattr(ax, f"get_{axis}lim")()
    # under two decades a single 10^k tick would be the only label: label the minor ticks too
    target.set_minor_formatter(plain if lo > 0 and hi / lo < 100 else NullFormatter())


def _save(plt, fig, path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _common(f: FigureInputs):
    """(t of the measured window, the grid's synthesis there, the reference there [display unit], the
    harmonic frequencies [Hz], the input's unit, a bar width, samples in the window)."""
    grid = f.recipe.grid
    h = grid.harmonics
    m = f.validation.measure_periods * f.spp
    t_ss = f.played.t[-m:]
    B = synthesis_matrix(h, 2 * np.pi * grid.f0_hz * t_ss)
    yr = f.ref.on_grid(grid, t_ss) * f.scale
    in_unit = f.played.input_unit  # the plant's own (a Duffing's N, a rig's), not a guess from the kind
    width = 0.8 * grid.f0_hz / max(1, len(f.names))
    return t_ss, B, yr, np.arange(h + 1) * grid.f0_hz, in_unit, width, m


def _input_spectrum(plt, folder, f: FigureInputs, t_ss, B, yr, freqs, in_unit, width, m) -> None:
    """Frequency-domain input: analytic vs data-driven."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for i, n in enumerate(f.names):
        _input_bar(ax, f, n, i, freqs, width)
    ax.set(xlabel="frequency [Hz]", ylabel=f"|U| [{in_unit}]", title=f"Feedforward input spectrum: {f.ref.name}")
    ax.set_xticks(freqs)
    ax.legend()
    _save(plt, fig, folder / "input_spectrum.png")


def _tracking_time(plt, folder, f: FigureInputs, t_ss, B, yr, freqs, in_unit, width, m) -> None:
    """Time-domain tracking: reference, plant, surrogate; input below."""
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a1.plot(t_ss, yr, "k--", lw=2, label="reference (grid part)")
    for i, n in enumerate(f.names):
        a1.plot(t_ss, f.played.y[i, -m:] * f.scale, color=COLORS[n], label=f"plant, {LABELS[n]}")
        ys = B @ np.asarray(f.results[n]["surrogate_y_features"]) * f.scale
        a1.plot(t_ss, ys, color=COLORS[n], ls=":", lw=2, label=f"surrogate, {LABELS[n]}")
        a2.plot(t_ss, f.played.u[i, -m:], color=COLORS[n], label=LABELS[n])
    a1.set(ylabel=f"y [{f.unit}]", title=f"Tracking after steady state: {f.ref.name}")
    a1.legend(fontsize=8)
    a2.set(xlabel="t [s] (steady-state window)", ylabel=f"u [{in_unit}]")
    a2.legend(fontsize=8)
    _save(plt, fig, folder / "tracking_time.png")


def _tracking_freq(plt, folder, f: FigureInputs, t_ss, B, yr, freqs, in_unit, width, m) -> None:
    """Frequency-domain tracking and input."""
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    wb = 0.8 * f.recipe.grid.f0_hz / (1 + 2 * len(f.names))
    a1.bar(freqs - len(f.names) * wb, bin_amplitudes(f.ref.features) * f.scale, wb, color="k", label="reference")
    for i, n in enumerate(f.names):
        a1.bar(
            freqs + (2 * i - len(f.names) + 1) * wb,
            bin_amplitudes(np.asarray(f.results[n]["y_features"])) * f.scale,
            wb,
            color=COLORS[n],
            label=f"plant, {LABELS[n]}",
        )
        a1.bar(
            freqs + (2 * i - len(f.names) + 2) * wb,
            bin_amplitudes(np.asarray(f.results[n]["surrogate_y_features"])) * f.scale,
            wb,
            color=COLORS[n],
            alpha=0.4,
            label=f"surrogate, {LABELS[n]}",
        )
        _input_bar(a2, f, n, i, freqs, width)
    a1.set(ylabel=f"|Y| [{f.unit}]", title=f"Frequency-domain tracking: {f.ref.name}")
    a1.legend(fontsize=8)
    a2.set(xlabel="frequency [Hz]", ylabel=f"|U| [{in_unit}]")
    a2.set_xticks(freqs)
    a2.legend(fontsize=8)
    _save(plt, fig, folder / "tracking_freq.png")


def _error(plt, folder, f: FigureInputs, t_ss, B, yr, freqs, in_unit, width, m) -> None:
    """Error in time (whole run, from rest) and frequency (grid and beyond)."""
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6))
    yr_all = f.ref.on_grid(f.recipe.grid, f.played.t) * f.scale
    hx = min(3 * f.recipe.grid.harmonics, f.spp // 2 - 1)
    bars = []
    for i, n in enumerate(f.names):
        a1.plot(
            f.played.t,
            f.played.y[i] * f.scale - yr_all,
            color=COLORS[n],
            lw=0.8,
            label=f"{LABELS[n]}: max|e| = {f.results[n]['max_abs_error']:.3g} {f.unit} (steady)",
        )
        e_ss = f.played.y[i, -m:] * f.scale - yr
        fe = bin_amplitudes(analyse(e_ss[None, :], hx, f.validation.measure_periods)[0])
        bars.append(fe)
        a2.bar(
            np.arange(hx + 1) * f.recipe.grid.f0_hz + (i - (len(f.names) - 1) / 2) * width,
            fe,
            width,
            color=COLORS[n],
            label=LABELS[n],
        )
    a1.axvspan(f.played.t[-m], f.played.t[-1], color="0.9", label="measured window")
    a1.set(xlabel="t [s]", ylabel=f"e [{f.unit}]", title=f"Tracking error: {f.ref.name}")
    a1.legend(fontsize=8)
    a2.axvline(f.recipe.grid.harmonics * f.recipe.grid.f0_hz + f.recipe.grid.f0_hz / 2, color="0.5", ls="--", lw=1)
    a2.set(xlabel="frequency [Hz] (dashed: edge of the grid)", ylabel=f"|E| [{f.unit}]")
    plain_log_axis(a2, np.concatenate(bars))
    a2.legend(fontsize=8)
    _save(plt, fig, folder / "error.png")


def _input(plt, folder, f: FigureInputs, t_ss, B, yr, freqs, in_unit, width, m) -> None:
    """Control input in time and frequency."""
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5))
    for i, n in enumerate(f.names):
        a1.plot(t_ss, f.played.u[i, -m:], color=COLORS[n], label=LABELS[n])
        _input_bar(a2, f, n, i, freqs, width)
    a1.set(xlabel="t [s]", ylabel=f"u [{in_unit}]", title=f"Control input: {f.ref.name}")
    a2.set(xlabel="frequency [Hz]", ylabel=f"|U| [{in_unit}]")
    a2.set_xticks(freqs)
    a1.legend(fontsize=8)
    _save(plt, fig, folder / "input.png")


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
    """validate's report.md: the tracking table, |E_k| per bin, the class MSE, warnings, the data and the figures."""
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
            f"Validation references ({vr['references']}): time MSE = {vr['time_mse']:.4g} {vr['unit']}², "
            f"frequency MSE = {vr['freq_mse']:.4g} {vr['unit']}²",
        ]
    if m.get("warnings"):
        lines += ["", "**Outside the training class:**"] + [f"- {w}" for w in m["warnings"]]
    lines += ["", data_line(m.get("data") or {})]
    lines += [""] + [f"![{title}](figures/{name}.png)" for name, title in FIGURES]
    path.write_text("\n".join(lines) + "\n")


FIGURES = (
    ("input_spectrum", "input spectrum"),
    ("tracking_time", "time"),
    ("tracking_freq", "freq"),
    ("error", "error"),
    ("input", "input"),
)


def write_html(path, report: dict, figures) -> None:
    """validate's report.html: the same content as report.md in one self-contained file, the figures
    embedded as base64 PNG. Every text from a user (the reference's name and description, warnings) is
    HTML-escaped, so a name cannot inject markup or script."""
    import base64
    import html

    m, u = report["metrics"], report["unit"]
    esc = html.escape
    rows = "".join(
        f"<tr><td>{esc(n)}</td><td>{r['max_abs_error']:.4g} {esc(u)}</td><td>{r['rms_error']:.4g} {esc(u)}</td>"
        f"<td>{r['max_abs_error_full_reference']:.4g} {esc(u)}</td><td>{r['input_components']}</td></tr>"
        for n, r in report["results"].items()
    )
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>Validation: {esc(report['reference']['name'])}</title>",
        "<style>body{font-family:sans-serif;max-width:60em;margin:auto}td,th{padding:2px 8px;text-align:right}"
        "img{max-width:100%}</style></head><body>",
        f"<h1>Validation: {esc(report['reference']['name'])}</h1><p>{esc(report['reference']['description'])}</p>",
        "<table><tr><th>input</th><th>max abs e</th><th>RMS e</th><th>max abs e vs full reference</th>"
        f"<th>components</th></tr>{rows}</table>",
    ]
    if m.get("validation_references"):
        vr = m["validation_references"]
        parts.append(
            f"<p>Validation references ({vr['references']}): time MSE = {vr['time_mse']:.4g} {esc(vr['unit'])}², "
            f"frequency MSE = {vr['freq_mse']:.4g} {esc(vr['unit'])}²</p>"
        )
    if m.get("warnings"):
        parts.append("<p><b>Outside the training class:</b></p><ul>")
        parts += [f"<li>{esc(w)}</li>" for w in m["warnings"]]
        parts.append("</ul>")
    parts.append(f"<p>{esc(data_line(m.get('data') or {}))}</p>")
    for name, title in FIGURES:
        png = (figures / f"{name}.png").read_bytes()
        parts.append(f"<p><img alt='{esc(title)}' src='data:image/png;base64,{base64.b64encode(png).decode()}'></p>")
    parts.append("</body></html>")
    path.write_text("\n".join(parts) + "\n")


def write_surrogate_figures(folder, history: list[dict], y_true: np.ndarray, y_pred: np.ndarray, unit: str) -> None:
    """fit-surrogate's figures in `folder`: the training curves (standardised train and validation loss
    per epoch, log scale) and a parity plot of F against the data on the test split, per packed feature
    group (DC, the Re parts, the Im parts) [report unit]."""
    plt = plain_pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    epochs = [h["epoch"] for h in history]
    ax.plot(epochs, [h["train"] for h in history], label="train")
    ax.plot(epochs, [h["val"] for h in history], label="validation")
    plain_log_axis(ax, np.array([h[k] for h in history for k in ("train", "val")]))
    best = min(history, key=lambda h: h["val"])
    ax.axvline(best["epoch"], color="0.5", ls=":", lw=1, label=f"best epoch {best['epoch']}")
    ax.set(xlabel="epoch", ylabel="loss (standardised residual MSE)", title="Surrogate training")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    _save(plt, fig, folder / "training.png")

    fig, axes = plt.subplots(1, 3, figsize=(10, 3.6))
    groups = (("DC", y_true[:, :1], y_pred[:, :1]), ("Re c_k", y_true[:, 1::2], y_pred[:, 1::2]))
    groups += (("Im c_k", y_true[:, 2::2], y_pred[:, 2::2]),)
    for ax, (name, t, p) in zip(axes, groups, strict=True):
        lim = float(max(np.abs(t).max(), np.abs(p).max(), 1e-12)) * 1.05
        ax.plot([-lim, lim], [-lim, lim], color="0.6", lw=1)
        ax.plot(t.ravel(), p.ravel(), ".", ms=2, alpha=0.5)
        rms = float(np.sqrt(np.mean((p - t) ** 2)))
        ax.set(xlabel=f"plant [{unit}]", ylabel=f"surrogate [{unit}]", title=f"{name}: RMS error {rms:.3g} {unit}")
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
    fig.suptitle(f"Surrogate against the data on the test split ({len(y_true)} signals)", fontsize=10)
    _save(plt, fig, folder / "parity.png")
