"""validate: play G's input on the physics plant from rest, measure tracking after steady state.

Reports max |e| and RMS e in display units against the reference's grid part (and the full reference
beside it), |E_k| per grid bin, the surrogate's prediction beside the plant, the time-domain MSE over
validation references of the training class, and, for the friction plant and a pure sine, the same
numbers for the analytic regulator-equation input c(v) truncated to the grid.
"""

from __future__ import annotations

import csv
import functools
import json
import math
import time
from pathlib import Path
from typing import Unpack

import numpy as np
import torch
import zarr

from ..feedforward import csv_column
from ..linear_gains import (
    LocalGains,
    bla_of_sums,
    bla_sums,
    finite_difference_gain,
    perturbed_inputs,
    surrogate_local_gain,
)
from ..modelio import load_generator, load_surrogate
from ..objective import feature_weights
from ..plants import build_plant
from ..playback import TRANSIENT_SHARE, Played, last_period_change, play_to_steady, steady_limit, transient_left
from ..polish import polish
from ..progress import ProgressSink, SilentProgress
from ..references import Reference, reference_class_features
from ..report import FigureInputs
from ..results import ClassErrors, ValidateMetrics
from ..schemas import Recipe
from ..spectral import analyse, bin_amplitudes, synthesis_matrix
from ..store import Store, canonical_json
from ..zarrio import label_coordinates
from .common import data_lineage, holds_store
from .lifecycle import StageResult, StageSpec, run_stage
from .task import Task, TaskNames, input_limit_config, resolve_task, task_names

STAGE = "validate"


def tracking_metrics(recipe: Recipe, ref: Reference, played: Played, row: int, spp: int, scale: float) -> dict:
    """Tracking of the played input `row` over the measured window: errors in the display unit, |E_k|
    per bin, the input's figures."""
    v = recipe.validation
    m = v.measure_periods * spp
    t = played.t[-m:]
    y = played.y[row, -m:]
    yr_grid = ref.on_grid(recipe.grid, t)
    yr_full = ref.waveform(t)
    e = y - yr_grid
    h = recipe.grid.harmonics
    fy = analyse(y[None, :], h, v.measure_periods)[0]
    e_bins = bin_amplitudes(fy - ref.features)
    return {
        "max_abs_error": float(np.max(np.abs(e)) * scale),
        "rms_error": float(np.sqrt(np.mean(e**2)) * scale),
        "max_abs_error_full_reference": float(np.max(np.abs(y - yr_full)) * scale),
        "steady_state_change": float(last_period_change(played.y[row], spp)[0] * scale),
        "transient_left": float(transient_left(played.y[row], spp)[0] * scale),
        "error_per_bin": [float(x * scale) for x in e_bins],
        "y_features": fy.tolist(),
        "input_components": int(np.sum(bin_amplitudes(played.u_features[row]) > 1e-12)),
        "input_amplitude_per_bin": bin_amplitudes(played.u_features[row]).tolist(),
        "peak_input": float(np.max(np.abs(played.u[row]))),
        "faults": {k: int(c[row]) for k, c in played.faults.items()},
    }


def analytic_truncated(recipe: Recipe, ref: Reference) -> np.ndarray | None:
    """Grid features of c(v) for a pure sine reference on the friction plant (None otherwise)."""
    if recipe.plant.kind != "friction":
        return None
    amps = bin_amplitudes(ref.features)
    k = int(np.argmax(amps))
    if k == 0 or np.sum(amps > 1e-9 * amps.max()) != 1:
        return None
    a = float(amps[k])
    phase = math.atan2(ref.features[2 * k - 1], -ref.features[2 * k])
    plant = build_plant(recipe.plant)
    n = 8192
    t = np.arange(n) / (n * recipe.grid.f0_hz)
    c = plant.analytic_feedforward(t, a, 2 * math.pi * k * recipe.grid.f0_hz, phase)
    return analyse(c[None, :], recipe.grid.harmonics, 1)[0]


def envelope_check(recipe: Recipe, ref: Reference) -> list[str]:
    """Warnings where the reference lies outside the generator's training class."""
    rc = recipe.generator.references
    amps = bin_amplitudes(ref.features)
    warn = []
    a1 = amps[rc.fundamental]
    lo, hi = rc.amplitude
    if not lo <= a1 <= hi:
        warn.append(f"fundamental amplitude {a1:.4g} is outside the trained range [{lo:.4g}, {hi:.4g}] (SI)")
    allowed = {0 if rc.dc_amplitude != (0.0, 0.0) else -1, rc.fundamental, *rc.extra_harmonics}
    others = [k for k in range(len(amps)) if amps[k] > 1e-9 * amps.max() and k not in allowed]
    if others:
        warn.append(f"reference has content at harmonic(s) {others}, which the training class never had")
    extra = [k for k in range(len(amps)) if amps[k] > 1e-9 * amps.max() and k != rc.fundamental]
    if len(extra) > rc.max_extra:
        warn.append(f"reference has {len(extra)} extra harmonics; the class has at most {rc.max_extra}")
    for k in extra:
        bound = rc.extra_decay * a1 * rc.fundamental / k if k > 0 else None
        if bound is not None and amps[k] > bound * 1.01:  # a square wave sits on the 1/n bound itself
            warn.append(f"harmonic {k} amplitude {amps[k]:.5g} exceeds the class bound {bound:.5g} (SI)")
    n_ref = int(np.sum(amps > 1e-9 * amps.max()))
    if n_ref > recipe.generator.max_components:
        warn.append(
            f"reference has {n_ref} components but generator.max_components = "
            f"{recipe.generator.max_components}: all {n_ref} of the reference's are kept, no extra ones"
        )
    return warn


@holds_store
def run_validate(
    store: Store,
    *,
    recipe: Recipe | None = None,
    progress: ProgressSink | None = None,
    figures: bool = True,
    **names: Unpack[TaskNames],
) -> StageResult:
    """Play the designed input for a reference on the plant and measure tracking after steady state.

    Parameters
    ----------
    recipe : the recipe file that authorises a python plant recorded in the store (None otherwise)
    figures : also write the figures, report.md and report.html (report.json and the metrics are the same
        either way). Without them the artifact is another one, keyed `figures = false`: a later validate
        that wants the figures never finds an artifact without them
    **names : the task (`TaskNames`): `ref_name` or `ref_file`, and `from_key` (a generator, or a refine
        artifact whose input is validated; default the newest generator) or `plant`

    Returns
    -------
    StageResult : the validate artifact, with `ValidateMetrics` (errors in the plant's report unit)
    """
    progress = progress or SilentProgress()
    t0 = time.perf_counter()
    names = task_names(names, "validate")
    task = resolve_task(store, names, recipe=recipe, stage=STAGE)
    spec = StageSpec(
        STAGE,
        validate_config(task, figures),
        validate_parents(task),
        task.generator.plant,
        task.generator.manifest.get("scale", ""),
        task.recipe.model_dump(mode="json"),
    )
    return run_stage(store, spec, lambda tmp: _validate_into(tmp, task, progress, figures), t0)


def validate_config(task: Task, figures: bool = True) -> dict:
    """What a validate artifact of `task` depends on besides its parents: the reference as a key covers it
    (name, features, file digest), the validation settings, and `figures = false` when the figures are
    off (the default's keys as before the flag)."""
    config = {**task.reference_config, "validation": task.recipe.validation.model_dump(mode="json")}
    return config | input_limit_config(task.recipe) | ({} if figures else {"figures": False})


def candidate_inputs(task: Task, gen, sur, scale: float, unit: str) -> tuple[dict[str, np.ndarray], dict]:
    """The inputs validated for a task, by name (G alone, G polished, the refined input, the analytic c(v)),
    and what polishing did."""
    recipe, ref, v = task.recipe, task.reference, task.recipe.validation
    with torch.no_grad():
        rows = {"data_driven": gen(torch.as_tensor(ref.features[None, :])).numpy()[0]}
    polish_info = {}
    if v.polish:
        weights = feature_weights(recipe.grid.harmonics, recipe.generator.bin_weights)
        up, jp, sp_ = polish(sur, gen, ref.features[None, :], weights, scale, v.polish_iterations).best()
        rows["data_driven_polished"] = up[0]
        polish_info = {"bins": list(sp_[0]), f"jff_{unit}2": float(jp[0])}
    if task.refined is not None:
        rows["refined"] = np.asarray(json.loads(task.refined.file("report.json").read_text())["u_features"])
    u_an = analytic_truncated(recipe, ref)
    if u_an is not None:
        rows["analytic_truncated"] = u_an
    return rows, polish_info


def class_inputs(recipe: Recipe, gen, sur, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The validation references of the training class (F-features, SI) and G's inputs for them (polished
    through F where validation.polish asks): (R, F) each, R = validation.validation_references."""
    v = recipe.validation
    if not v.validation_references:
        empty = np.zeros((0, recipe.grid.n_features))
        return empty, empty
    rc = recipe.generator.references
    vr = reference_class_features(recipe.grid, rc, v.validation_references, seed=rc.seed + 2000)
    with torch.no_grad():
        uv = gen(torch.as_tensor(vr)).numpy()
    if v.polish:
        weights = feature_weights(recipe.grid.harmonics, recipe.generator.bin_weights)
        uv = polish(sur, gen, vr, weights, scale, v.polish_iterations).best()[0]
    return vr, uv


def class_errors(recipe: Recipe, vr: np.ndarray, pv: Played, scale: float, unit: str) -> ClassErrors:
    """Tracking over the validation references `vr` of the training class, from their inputs played on
    the plant (`pv`, one row per reference)."""
    v = recipe.validation
    spp = recipe.solver.record_samples_per_period
    m = v.measure_periods * spp
    th = 2 * np.pi * recipe.grid.f0_hz * pv.t[-m:]
    yr = vr @ synthesis_matrix(recipe.grid.harmonics, th).T
    ev = (pv.y[:, -m:] - yr) * scale
    fe = (analyse(pv.y[:, -m:], recipe.grid.harmonics, v.measure_periods) - vr) * scale
    change = last_period_change(pv.y, spp)
    return ClassErrors(
        unit=unit,
        time_mse=float(np.mean(ev**2)),
        freq_mse=float(np.mean(fe**2)),
        references=len(vr),
        settle_periods_played=pv.periods - v.measure_periods,
        steady_state_change_max=float(np.max(change) * scale),
        unsettled=int(np.sum(~(change < recipe.solver.settle_tol))),
    )


def steadiness_warnings(
    recipe: Recipe, change_si: float, classes: ClassErrors | None, scale: float, unit: str
) -> list[str]:
    """What validate says when its figures are not of a steady state: the headline output [SI], or some
    of the class references', still changes between the last two periods by settle_tol or more."""
    tol, v = recipe.solver.settle_tol, recipe.validation
    most = steady_limit(recipe) - v.measure_periods
    fix = (
        f"validate played the most periods it plays before measuring ({most}: the larger of "
        f"validation.settle_periods and solver.max_settle_periods); raise validation.settle_periods "
        f"(fit-generator --recipe) and validate again"
    )
    out = []
    if not change_si < tol:
        out.append(
            f"not a steady state: the output still changes by {change_si * scale:.3g} {unit} between the last two "
            f"periods played (solver.settle_tol {tol * scale:.3g} {unit}); {fix}"
        )
    if classes is not None and classes.unsettled:
        out.append(
            f"{classes.unsettled} of {classes.references} class references are not at a steady state (their "
            f"output changes by up to {classes.steady_state_change_max:.3g} {unit} between the last two periods, "
            f"solver.settle_tol {tol * scale:.3g} {unit}): the class MSEs include their transients; {fix}"
        )
    return out


def transient_warnings(recipe: Recipe, tracked: dict, scale: float, unit: str) -> list[str]:
    """A warning when the headline max |e| (`tracked`, `tracking_metrics`' [unit]) may be off by more than
    TRANSIENT_SHARE of itself: validate plays on until it is not (`play_to_steady` with the references),
    up to its most periods; what is left then is this warning."""
    left, max_e = tracked["transient_left"], tracked["max_abs_error"]
    if not left > TRANSIENT_SHARE * max_e:  # NaN (too few periods to tell) says nothing
        return []
    tol = recipe.solver.settle_tol * scale
    return [
        f"max |e| {max_e:.3g} {unit} may be off by up to {left:.3g} {unit}: after the most periods validate "
        f"plays ({steady_limit(recipe) - recipe.validation.measure_periods} before measuring), the output "
        f"still changed by {tracked['steady_state_change']:.3g} {unit} between its last two periods "
        f"(solver.settle_tol {tol:.3g} {unit}), and the decay of its changes leaves that much transient; raise "
        f"validation.settle_periods (fit-generator --recipe) and validate again"
    ]


def validate_parents(task: Task) -> dict[str, str]:
    """The parents of a task's validate artifact: its generator, and its refine artifact if refined."""
    parents = {"generator": task.generator.key}
    if task.refined is not None:
        parents["refine"] = task.refined.key
    return parents


_CLASS_ERRORS: dict[tuple[str, str, str], ClassErrors | None] = {}  # the last few, in this process


def class_errors_of(task: Task, gen, sur, scale: float, unit: str) -> ClassErrors | None:
    """The class errors of a task's generator, its class inputs played in a batch of their own: they depend
    on its generator, surrogate and recipe, not on the reference, so validating several references of one
    generator plays the class once."""
    key = (task.generator.key, task.surrogate.key, canonical_json(task.recipe.model_dump(mode="json")))
    if key not in _CLASS_ERRORS:
        if len(_CLASS_ERRORS) >= 8:
            _CLASS_ERRORS.pop(next(iter(_CLASS_ERRORS)))
        vr, uv = class_inputs(task.recipe, gen, sur, scale)
        _CLASS_ERRORS[key] = (
            class_errors(task.recipe, vr, play_to_steady(task.recipe, uv), scale, unit) if len(vr) else None
        )
    return _CLASS_ERRORS[key]


def refined_elsewhere(task: Task) -> list[str]:
    """A warning when the refined input validated here was refined on another plant than the one validate
    plays (a rig, or the recipe's plant with --plant-param): its trials' errors are not these."""
    if task.refined is None:
        return []
    config = task.refined.manifest.get("config", {})
    if "rig" in config:
        where = f"on the {config['rig'].get('adapter', '')} rig"
    else:
        played = config.get("plant", {})
        ours = task.recipe.plant.model_dump(mode="json")
        changed = sorted(k for k in set(played) | set(ours) if played.get(k) != ours.get(k))
        if not changed:
            return []
        where = "on the plant with " + ", ".join(f"{k}={played.get(k)}" for k in changed[:6])
    return [
        f"the input of refine {task.refined.short} was refined {where}; it is validated here on the recipe's "
        f"plant model, which its trials did not play"
    ]


def _validate_into(tmp: Path, task: Task, progress: ProgressSink, figures: bool) -> ValidateMetrics:
    recipe, ref = task.recipe, task.reference
    warnings = envelope_check(recipe, ref)
    for w in warnings:
        progress.log(f"warning: reference {ref.name}: {w}")
    gen, _ = load_generator(task.generator.file("model.pt"))
    sur, sp = load_surrogate(task.surrogate.file("model.pt"))
    scale, unit = float(sp["display_scale"]), sp["display_unit"]
    v = recipe.validation
    spp = recipe.solver.record_samples_per_period
    rows, polish_info = candidate_inputs(task, gen, sur, scale, unit)
    names = list(rows)
    primary = "refined" if task.refined is not None else ("data_driven_polished" if v.polish else "data_driven")
    # the candidates and the headline's finite-difference perturbations in one batch, whether or not the
    # figures are drawn: the two artifacts of a task, with and without figures, measure the same
    step = gain_step(rows[primary])
    candidates = np.stack([rows[n] for n in names])
    probes = perturbed_inputs(rows[primary], step)
    # every candidate measured to TRANSIENT_SHARE of its max |e|; the gains' probes to settle_tol
    references = np.vstack([np.repeat(ref.features[None, :], len(names), 0), np.full_like(probes, np.nan)])
    both = play_to_steady(recipe, np.vstack([candidates, probes]), references)
    played, perturbed = both.rows(slice(0, len(names))), both.rows(slice(len(names), None))
    results = {}
    for i, n in enumerate(names):
        r = tracking_metrics(recipe, ref, played, i, spp, scale)
        with torch.no_grad():
            r["surrogate_y_features"] = sur(torch.as_tensor(rows[n][None, :])).numpy()[0].tolist()
        results[n] = r
    dd, an = results[primary], results.get("analytic_truncated")
    classes = class_errors_of(task, gen, sur, scale, unit)
    unsteady = steadiness_warnings(recipe, dd["steady_state_change"] / scale, classes, scale, unit)
    unsteady += transient_warnings(recipe, dd, scale, unit)
    unsteady += refined_elsewhere(task)
    for w in unsteady:
        progress.log(f"warning: {w}")
    metrics = ValidateMetrics(
        reference=ref.name,
        input=primary,
        network_max_abs_error=results["data_driven"]["max_abs_error"],
        network_max_error_at_input_bins=_max_at_input_bins(results["data_driven"]),
        polish=polish_info,
        unit=unit,
        max_abs_error=dd["max_abs_error"],
        rms_error=dd["rms_error"],
        max_abs_error_full_reference=dd["max_abs_error_full_reference"],
        max_error_at_input_bins=_max_at_input_bins(dd),
        input_components=dd["input_components"],
        warnings=warnings + unsteady,
        outside_training_class=bool(warnings),
        steady_state_change=dd["steady_state_change"],
        transient_left=dd["transient_left"],
        settle_periods_played=played.periods - v.measure_periods,
        analytic_max_abs_error=an["max_abs_error"] if an else None,
        analytic_rms_error=an["rms_error"] if an else None,
        validation_references=classes,
        data=data_lineage(task.root),
    )
    (tmp / "figures").mkdir(parents=True)
    gains = local_gains(task, rows[primary], np.asarray(dd["y_features"]), perturbed, step, primary, sur)
    report = {
        "reference": {"name": ref.name, "description": ref.description, "features": ref.features.tolist()},
        "unit": unit,
        "grid": recipe.grid.model_dump(mode="json"),
        "results": results,
        "metrics": metrics.model_dump(mode="json"),
        "generator": task.generator.key,
        "surrogate": task.surrogate.key,
        "local_gains": gains.to_json(scale),
    }
    (tmp / "report.json").write_text(json.dumps(report, indent=2))
    _write_signals(tmp, recipe, played, names, ref, names.index(primary))
    if figures:
        from ..report import write_figures, write_html, write_markdown

        write_figures(
            tmp / "figures",
            FigureInputs(recipe, ref, played, names, rows, results, sur, scale, unit, v, spp, gains),
        )
        write_markdown(tmp / "report.md", report)
        write_html(tmp / "report.html", report, tmp / "figures")
    return metrics


FD_STEP = 0.01  # finite-difference step of the plant's local gain, as a share of the input's largest |U_k|
BLA_BLOCK = 65536  # spectra rows read at a time for the BLA


def gain_step(u: np.ndarray) -> float:
    """The finite-difference step of the plant's local gain at the packed input `u`: `FD_STEP` of its
    largest harmonic amplitude [input unit]."""
    return FD_STEP * max(float(bin_amplitudes(u)[1:].max()), 1e-12)


def local_gains(task: Task, u: np.ndarray, y: np.ndarray, perturbed: Played, step: float, name: str, sur) -> LocalGains:
    """The Bode view of a designed input `u` (packed, input unit) whose steady output on the plant has the
    grid features `y` [SI]: the BLA of the surrogate's training data, and the local gain dY_k/dU_k at `u`
    of the surrogate (autograd) and of the plant (one-sided finite differences from `perturbed`,
    `perturbed_inputs(u, step)` played in the same batch as `u`)."""
    recipe, v = task.recipe, task.recipe.validation
    h, spp = recipe.grid.harmonics, recipe.solver.record_samples_per_period
    ys = analyse(perturbed.y[:, -v.measure_periods * spp :], h, v.measure_periods)
    if task.spectra is not None:
        bla, n = _bla_of(task.spectra.key, str(task.spectra.file("data.zarr")))
    else:  # a surrogate made from arrays in memory: no data set to take a BLA of
        bla, n = np.full(h, np.nan + 0j), np.zeros(h, dtype=np.int64)
    return LocalGains(
        frequency_hz=np.arange(1, h + 1) * recipe.grid.f0_hz,
        bla=bla,
        bla_signals=n,
        plant=finite_difference_gain(y, ys, step),
        surrogate=surrogate_local_gain(sur, u),
        step=step,
        input_name=name,
    )


@functools.lru_cache(maxsize=8)  # an artifact never changes: several references of one generator read it once
def _bla_of(key: str, path: str) -> tuple[np.ndarray, np.ndarray]:
    """`best_linear_approximation` of a spectra artifact's usable rows (`key`, at `path`), block by block."""
    g = zarr.open_group(path, mode="r")
    blocks = []
    for lo in range(0, g["U"].shape[0], BLA_BLOCK):
        ok = g["usable"][lo : lo + BLA_BLOCK]
        blocks.append(bla_sums(g["U"][lo : lo + BLA_BLOCK][ok], g["Y"][lo : lo + BLA_BLOCK][ok]))
    return bla_of_sums(*(np.sum(parts, axis=0) for parts in zip(*blocks, strict=True)))


def _max_at_input_bins(r: dict) -> float:
    return max(e for e, a in zip(r["error_per_bin"], r["input_amplitude_per_bin"], strict=True) if a > 1e-12)


def _write_signals(tmp: Path, recipe: Recipe, played: Played, names: list[str], ref: Reference, row: int) -> None:
    """u.csv: one period of the headline input (the one the metrics describe); signals.zarr: every input played."""
    spp = recipe.solver.record_samples_per_period
    t1 = played.t[:spp]
    with open(tmp / "u.csv", "w", newline="", encoding="utf-8") as fh:
        fh.write(f"t_s,{csv_column('u', played.input_unit)}\r\n")  # the unit, as export's CSV names it
        w = csv.writer(fh)
        for t, u in zip(t1, played.u[row, :spp], strict=True):
            w.writerow([f"{t:.9g}", f"{u:.12g}"])
    g = zarr.open_group(str(tmp / "signals.zarr"), mode="w")
    g.create_array("t_s", data=played.t, dimension_names=("time",))
    g.create_array("u", data=played.u, dimension_names=("input", "time"))
    g.create_array("y", data=played.y, dimension_names=("input", "time"))
    g.create_array("y_ref", data=ref.on_grid(recipe.grid, played.t), dimension_names=("time",))
    g.create_array("u_features", data=played.u_features, dimension_names=("input", "feature"))
    g["u"].attrs["unit"] = played.input_unit
    g["y"].attrs["unit"] = g["y_ref"].attrs["unit"] = played.output_unit
    label_coordinates(g, recipe.grid.f0_hz)
    g.attrs.update(
        headline=names[row],
        inputs=names,
        units={"t_s": "s", "u": played.input_unit, "y": played.output_unit},
    )
