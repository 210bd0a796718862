"""Figures and the markdown report of validate (matplotlib, headless)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .spectral import analyse, bin_amplitudes, synthesis_matrix, to_complex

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
    gains: Any = None  # linear_gains.LocalGains of the headline input, for the Bode plot


def write_figures(folder, f: FigureInputs) -> None:
    """validate's figures, as PNG files in `folder` (the Bode plot when `f.gains` is given)."""
    plt = plain_pyplot()
    for draw in (_input_spectrum, _tracking_time, _tracking_freq, _error, _input):
        draw(plt, folder, f, *_common(f))
    if f.gains is not None:
        _bode(plt, folder, f)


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
    plain = FuncFormatter(lambda x, _: f"{x:g}")  # 500, 0.01, 1e-05: no exponent where none is needed
    target.set_major_formatter(plain)
    lo, hi = getattr(ax, f"get_{axis}lim")()
    # under two decades a single 10^k tick would be the only label: label the minor ticks 2, 3 and 5
    # too (all eight would run into each other below each 10^k)
    some = FuncFormatter(lambda x, _: f"{x:g}" if f"{x:.0e}"[0] in "235" else "")
    target.set_minor_formatter(some if lo > 0 and hi / lo < 100 else NullFormatter())


def legend_outside(ax, entries_of=()) -> None:
    """The legend to the right of the axes, outside them, so it never covers the data. `entries_of`:
    further axes whose entries it lists too, each label once (a row of panels with one legend)."""
    seen = {}
    for a in (ax, *entries_of):
        for handle, label in zip(*a.get_legend_handles_labels(), strict=True):
            seen.setdefault(label, handle)
    ax.legend(
        seen.values(), seen.keys(), loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=8,
        frameon=False,
    )  # fmt: skip


def figure(plt, rows: int, cols: int, size: tuple[float, float], **kw):
    """A figure and its axes (`rows` x `cols`, `size` in inches) whose layout makes room for legends
    outside the axes (constrained layout; tight_layout would cut them off)."""
    return plt.subplots(rows, cols, figsize=size, layout="constrained", **kw)


def save(plt, fig, path) -> None:
    """Write `fig` as a PNG at `path` (120 dpi) and close it."""
    if fig.get_layout_engine() is None:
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
    fig, ax = figure(plt, 1, 1, (9, 3.5))
    for i, n in enumerate(f.names):
        _input_bar(ax, f, n, i, freqs, width)
    ax.set(xlabel="frequency [Hz]", ylabel=f"|U| [{in_unit}]", title=f"Feedforward input spectrum: {f.ref.name}")
    ax.set_xticks(freqs)
    legend_outside(ax)
    save(plt, fig, folder / "input_spectrum.png")


def _tracking_time(plt, folder, f: FigureInputs, t_ss, B, yr, freqs, in_unit, width, m) -> None:
    """Time-domain tracking: reference, plant, surrogate; input below."""
    fig, (a1, a2) = figure(plt, 2, 1, (10, 6), sharex=True)
    a1.plot(t_ss, yr, "k--", lw=2, label="reference (grid part)")
    for i, n in enumerate(f.names):
        a1.plot(t_ss, f.played.y[i, -m:] * f.scale, color=COLORS[n], label=f"plant, {LABELS[n]}")
        ys = B @ np.asarray(f.results[n]["surrogate_y_features"]) * f.scale
        a1.plot(t_ss, ys, color=COLORS[n], ls=":", lw=2, label=f"surrogate, {LABELS[n]}")
        a2.plot(t_ss, f.played.u[i, -m:], color=COLORS[n], label=LABELS[n])
    a1.set(ylabel=f"y [{f.unit}]", title=f"Tracking after steady state: {f.ref.name}")
    legend_outside(a1)
    a2.set(xlabel="t [s] (steady-state window)", ylabel=f"u [{in_unit}]")
    legend_outside(a2)
    save(plt, fig, folder / "tracking_time.png")


def _phase_deg(features: np.ndarray, amplitudes: np.ndarray, floor: float) -> np.ndarray:
    """Phase of each harmonic [deg] (DC: 0 or 180), NaN where the amplitude is below `floor`: the
    phase of a component that is not there is noise, and is not drawn."""
    dc, ck = to_complex(np.asarray(features, dtype=np.float64))
    ph = np.degrees(np.concatenate([[0.0 if dc >= 0 else 180.0], np.angle(ck)]))
    return np.where(amplitudes > floor, ph, np.nan)


def _tracking_freq(plt, folder, f: FigureInputs, t_ss, B, yr, freqs, in_unit, width, m) -> None:
    """Frequency-domain tracking and input: magnitude (left) and phase (right) per harmonic."""
    fig, ((a1, p1), (a2, p2)) = figure(plt, 2, 2, (12, 6), sharex=True)
    wb = 0.8 * f.recipe.grid.f0_hz / (1 + 2 * len(f.names))
    series = [("reference", f.ref.features, -len(f.names) * wb, {"color": "k"})]
    for i, n in enumerate(f.names):
        for what, key, shift, style in (
            ("plant", "y_features", 1, {"color": COLORS[n]}),
            ("surrogate", "surrogate_y_features", 2, {"color": COLORS[n], "alpha": 0.4}),
        ):
            off = (2 * i - len(f.names) + shift) * wb
            series.append((f"{what}, {LABELS[n]}", np.asarray(f.results[n][key]), off, style))
    floor = 1e-2 * float(bin_amplitudes(f.ref.features).max())
    for label, feats, off, style in series:
        amp = bin_amplitudes(feats)
        a1.bar(freqs + off, amp * f.scale, wb, label=label, **style)
        p1.plot(freqs + off, _phase_deg(feats, amp, floor), "o", ms=4, label=label, **style)
    u_floor = 1e-2 * max(float(bin_amplitudes(f.rows[n]).max()) for n in f.names)
    for i, n in enumerate(f.names):
        _input_bar(a2, f, n, i, freqs, width)
        amp = bin_amplitudes(f.rows[n])
        off = (i - (len(f.names) - 1) / 2) * width
        p2.plot(freqs + off, _phase_deg(f.rows[n], amp, u_floor), "o", ms=4, color=COLORS[n], label=LABELS[n])
    fig.suptitle(f"Frequency-domain tracking: {f.ref.name}")
    a1.set(ylabel=f"|Y| [{f.unit}]", title="magnitude")
    p1.set(ylabel="phase of Y [deg]", title="phase (components under 1 % of the largest are not drawn)")
    a2.set(xlabel="frequency [Hz]", ylabel=f"|U| [{in_unit}]")
    p2.set(xlabel="frequency [Hz]", ylabel="phase of U [deg]")
    for ax in (p1, p2):
        ax.set_ylim(-185, 185)
        ax.set_yticks([-180, -90, 0, 90, 180])
        ax.grid(True, alpha=0.3)
    a2.set_xticks(freqs)
    p2.set_xticks(freqs)
    legend_outside(p1)
    legend_outside(p2)
    save(plt, fig, folder / "tracking_freq.png")


def _error(plt, folder, f: FigureInputs, t_ss, B, yr, freqs, in_unit, width, m) -> None:
    """Error in time (whole run, from rest) and frequency (grid and beyond)."""
    fig, (a1, a2) = figure(plt, 2, 1, (10, 6))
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
    legend_outside(a1)
    a2.axvline(f.recipe.grid.harmonics * f.recipe.grid.f0_hz + f.recipe.grid.f0_hz / 2, color="0.5", ls="--", lw=1)
    a2.set(xlabel="frequency [Hz] (dashed: edge of the grid)", ylabel=f"|E| [{f.unit}]")
    plain_log_axis(a2, np.concatenate(bars))
    legend_outside(a2)
    save(plt, fig, folder / "error.png")


def _input(plt, folder, f: FigureInputs, t_ss, B, yr, freqs, in_unit, width, m) -> None:
    """Control input in time and frequency."""
    fig, (a1, a2) = figure(plt, 2, 1, (10, 5))
    for i, n in enumerate(f.names):
        a1.plot(t_ss, f.played.u[i, -m:], color=COLORS[n], label=LABELS[n])
        _input_bar(a2, f, n, i, freqs, width)
    a1.set(xlabel="t [s]", ylabel=f"u [{in_unit}]", title=f"Control input: {f.ref.name}")
    a2.set(xlabel="frequency [Hz]", ylabel=f"|U| [{in_unit}]")
    a2.set_xticks(freqs)
    legend_outside(a1)
    save(plt, fig, folder / "input.png")


def unwrapped_phase_deg(gain: np.ndarray) -> np.ndarray:
    """The phase of complex gains along the harmonics [deg], unwrapped (no 360 degree jumps from one
    harmonic to the next), NaN where the gain is NaN; the first finite one is in (-180, 180]."""
    gain = np.asarray(gain)
    out = np.full(gain.shape, np.nan)
    ok = np.isfinite(gain)
    out[ok] = np.degrees(np.unwrap(np.angle(gain[ok])))
    return out


def _bode(plt, folder, f: FigureInputs) -> None:
    """Bode plot per harmonic: the BLA of the surrogate's data, and at the designed input the local gain
    dY_k/dU_k of the plant (finite differences) and of the surrogate (dF/dU)."""
    from matplotlib.ticker import MultipleLocator

    g = f.gains
    unit = f"{f.unit}/{f.played.input_unit}"
    fig, (am, ap) = figure(plt, 2, 1, (9, 6), sharex=True)
    series = (
        (f"BLA of the surrogate's data ({int(np.max(g.bla_signals))} signals)", g.bla, {"color": "0.3", "ls": "-"}),
        (f"plant, local gain at {LABELS[g.input_name]}", g.plant, {"color": "tab:red", "marker": "o", "ls": ""}),
        (
            f"surrogate dF/dU at {LABELS[g.input_name]}",
            g.surrogate,
            {"color": "tab:blue", "marker": "x", "ls": "", "ms": 8},
        ),
    )
    mags = []
    for label, gain, style in series:
        gain = np.asarray(gain) * f.scale
        mags.append(np.abs(gain))
        am.plot(g.frequency_hz, np.abs(gain), label=label, **style)
        ap.plot(g.frequency_hz, unwrapped_phase_deg(gain), label=label, **style)
    plain_log_axis(am, np.concatenate(mags))
    am.set(ylabel=f"|G_k| [{unit}]", title=f"Gain per harmonic: {f.ref.name}")
    ap.set(xlabel="frequency [Hz]", ylabel="phase of G_k [deg], unwrapped over k")
    ap.yaxis.set_major_locator(MultipleLocator(90))
    ap.set_xticks(g.frequency_hz)
    for ax in (am, ap):
        ax.grid(True, alpha=0.3)
    legend_outside(am)
    save(plt, fig, folder / "bode.png")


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
        + f"{snr_text}), artifact {d['key'][:16]}. The tracking above is of the recipe's plant model, "
        "simulated, not of the rig the recordings came from: `harmonicff refine --rig` measures it there."
    )


FIGURES = (
    ("input_spectrum", "input spectrum"),
    ("tracking_time", "time"),
    ("tracking_freq", "freq"),
    ("error", "error"),
    ("input", "input"),
    ("bode", "Bode: BLA and local gains"),
)


def report_blocks(report: dict) -> list[tuple]:
    """What validate's report says, in order, as blocks that `write_markdown` and `write_html` render:
    ("title", text), ("text", text), ("table", header, rows), ("list", heading, items), ("figures",)."""
    m, u = report["metrics"], report["unit"]
    header = ["input", "max abs e", "RMS e", "max abs e vs full reference", "components"]
    errors = ("max_abs_error", "rms_error", "max_abs_error_full_reference")
    rows = [[n, *(f"{r[k]:.4g} {u}" for k in errors), str(r["input_components"])] for n, r in report["results"].items()]
    blocks: list[tuple] = [
        ("title", f"Validation: {report['reference']['name']}"),
        ("text", report["reference"]["description"]),
        ("table", header, rows),
    ]
    if m.get("settle_periods_played") is not None:
        blocks.append(
            (
                "text",
                f"Measured after {m['settle_periods_played']} periods from rest; the output "
                f"changed by {m['steady_state_change']:.3g} {u} between its last two periods"
                + (
                    f"; the decay of its changes leaves about {m['transient_left']:.3g} {u} of transient."
                    if m.get("transient_left") is not None
                    else "."
                ),
            )
        )
    per_bin = [f"{n}: " + ", ".join(f"{x:.3g}" for x in r["error_per_bin"]) for n, r in report["results"].items()]
    blocks.append(("list", f"Error per grid bin |E_k| ({u}):", per_bin))
    if m.get("validation_references"):
        vr = m["validation_references"]
        blocks.append(
            (
                "text",
                f"Validation references ({vr['references']}): time MSE = {vr['time_mse']:.4g} {vr['unit']}², "
                f"frequency MSE = {vr['freq_mse']:.4g} {vr['unit']}²"
                + ("" if vr.get("unsettled") is None else f"; {vr['unsettled']} not at a steady state"),
            )
        )
    if m.get("warnings"):
        blocks.append(("list", "Warnings:", list(m["warnings"])))
    blocks += [("text", data_line(m.get("data") or {})), ("figures",)]
    return blocks


def write_markdown(path, report: dict) -> None:
    """validate's report.md (`report_blocks`), the figures linked from figures/."""
    lines: list[str] = []
    for kind, *body in report_blocks(report):
        if kind == "title":
            lines += [f"# {body[0]}"]
        elif kind == "text":
            lines += [body[0]]
        elif kind == "table":
            header, rows = body
            lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            lines += ["| " + " | ".join(r) + " |" for r in rows]
        elif kind == "list":
            lines += [f"**{body[0]}**", ""] + [f"- {item}" for item in body[1]]
        else:
            lines += [f"![{title}](figures/{name}.png)" for name, title in FIGURES]
        lines.append("")
    path.write_text("\n".join(lines))


def write_html(path, report: dict, figures) -> None:
    """validate's report.html: `report_blocks` in one self-contained file, the figures embedded as
    base64 PNG. Every text from a user (the reference's name and description, warnings) is
    HTML-escaped, so a name cannot inject markup or script."""
    import base64
    import html

    esc = html.escape
    blocks = report_blocks(report)
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>{esc(blocks[0][1])}</title>",
        "<style>body{font-family:sans-serif;max-width:60em;margin:auto}td,th{padding:2px 8px;text-align:right}"
        "img{max-width:100%}</style></head><body>",
    ]
    for kind, *body in blocks:
        if kind == "title":
            parts.append(f"<h1>{esc(body[0])}</h1>")
        elif kind == "text":
            parts.append(f"<p>{esc(body[0])}</p>")
        elif kind == "table":
            header, rows = body
            head = "<tr>" + "".join(f"<th>{esc(h)}</th>" for h in header) + "</tr>"
            cells = "".join("<tr>" + "".join(f"<td>{esc(c)}</td>" for c in r) + "</tr>" for r in rows)
            parts.append(f"<table>{head}{cells}</table>")
        elif kind == "list":
            parts.append(f"<p><b>{esc(body[0])}</b></p><ul>" + "".join(f"<li>{esc(i)}</li>" for i in body[1]) + "</ul>")
        else:
            for name, title in FIGURES:
                png = base64.b64encode((figures / f"{name}.png").read_bytes()).decode()
                parts.append(f"<p><img alt='{esc(title)}' src='data:image/png;base64,{png}'></p>")
    parts.append("</body></html>")
    path.write_text("\n".join(parts) + "\n")


def write_surrogate_figures(folder, history: list[dict], y_true: np.ndarray, y_pred: np.ndarray, unit: str) -> None:
    """fit-surrogate's figures in `folder`: the training curves (standardised train and validation loss
    per epoch, log scale) and a parity plot of F against the data on the test split, per packed feature
    group (DC, the Re parts, the Im parts) [report unit]."""
    plt = plain_pyplot()
    fig, ax = figure(plt, 1, 1, (7.5, 3.6))
    if history:
        epochs = [h["epoch"] for h in history]
        ax.plot(epochs, [h["train"] for h in history], label="train")
        ax.plot(epochs, [h["val"] for h in history], label="validation")
        plain_log_axis(ax, np.array([h[k] for h in history for k in ("train", "val")]))
        best = min(history, key=lambda h: h["val"])
        ax.axvline(best["epoch"], color="0.5", ls=":", lw=1, label=f"best epoch {best['epoch']}")
        ax.set(xlabel="epoch", ylabel="loss (standardised residual MSE)", title="Surrogate training")
        legend_outside(ax)
    else:  # 0 epochs: a prior kept as it is; no curve to draw, and none drawn as if there were
        ax.text(0.5, 0.5, "0 epochs: the prior's network is kept as it is,\nnot trained on these data",
                ha="center", va="center", transform=ax.transAxes)  # fmt: skip
        ax.set_axis_off()
        ax.set(title="Surrogate training")
    save(plt, fig, folder / "training.png")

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
    save(plt, fig, folder / "parity.png")
