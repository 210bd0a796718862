"""refine: frequency-domain iterative learning control with the learned surrogate's Jacobian.

Start from the validated input for a reference (G, polished through F), then per trial: play the input on
the plant to steady state, measure the output spectrum at the grid bins, and correct the input's
coefficients (on its own bins, inside the envelope) with a damped Gauss-Newton step

    dU = (J^T J + lam diag(J^T J))^-1 J^T (Y_r - Y_measured)     J = dF/dU at the current input,

restricted to the residuals at the input's bins (as many equations as unknowns, so their error can go
to zero). J starts as the surrogate's Jacobian and is corrected after every trial by Broyden's secant
update with the measured change (dU -> dY), so an inexact surrogate slows the first steps only. A trial
that makes the error worse is not kept: the next one halves the step from the best input so far and
restarts J from the surrogate there. No step is longer than half the current input (a trust region).

The plant can differ from the one the surrogate was trained on (`plant_overrides`): that is what the
method must survive on a real rig.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass
from typing import Unpack

import numpy as np
import torch
import zarr
from torch.func import jacrev

from ..adapters import RigAdapter
from ..errors import UserError
from ..modelio import load_generator, load_surrogate
from ..objective import feature_weights
from ..plants import build_plant
from ..playback import play_to_steady
from ..polish import feature_mask, polish
from ..progress import ProgressSink, SilentProgress
from ..recipes import with_plant_overrides
from ..results import RefineMetrics
from ..schemas import Recipe
from ..spectral import analyse, bin_amplitudes, synthesise
from ..store import Store
from ..zarrio import label_coordinates
from .common import holds_store
from .lifecycle import StageResult, StageSpec, run_stage
from .rig_trial import RigTrials
from .task import Task, TaskNames, reference_config, resolve_task, task_names

MAX_TRIALS = 1000
STAGE = "refine"
MATCHES = ("input-bins", "grid")


def measure(recipe: Recipe, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Play inputs (B, F) to steady state; return measured output features (B, F), y over the measured window."""
    v = recipe.validation
    spp = recipe.solver.record_samples_per_period
    p = play_to_steady(recipe, u)
    m = v.measure_periods * spp
    y = p.y[:, -m:]
    return analyse(y, recipe.grid.harmonics, v.measure_periods), y, p.faults


@holds_store
def run_refine(
    store: Store,
    *,
    recipe: Recipe | None = None,
    trials: int = 5,
    damping: float = 1e-3,
    plant_overrides: dict[str, float] | None = None,
    rig: RigAdapter | None = None,
    rig_periods: int = 4,
    sets: int = 1,
    match: str = "input-bins",
    progress: ProgressSink | None = None,
    **names: Unpack[TaskNames],
) -> StageResult:
    """Refine the input for a reference on the plant, or on a rig, trial by trial (module docstring).

    Parameters
    ----------
    recipe : the recipe file that authorises a python plant recorded in the store (None otherwise)
    trials : plant trials after the first [-]
    damping : relative Levenberg-Marquardt damping [-]
    plant_overrides : plant parameters of the played plant that differ from the recipe's [SI]
    rig : play the trials on this rig instead (`adapters`); each trial is an import artifact, and a
        killed refine replays none the rig recorded
    rig_periods : periods the rig logs per trial (>= 2) [-]
    sets : refine this many component sets, those with the lowest J_FF through F, `trials` each, and
        keep the one whose best trial has the lowest max |e| from its measured harmonics [-]
    match : what the trials drive to zero: "input-bins", the error at the input's own bins (as many
        equations as unknowns; the rest of the grid is left as it falls), or "grid", the J_FF measured on
        the plant (weighted least squares over every bin of the grid, `generator.bin_weights`)
    **names : the task (`TaskNames`): `ref_name` or `ref_file`, and `from_key` (the generator whose
        polished input the trials start from; default the newest) or `plant`

    Returns
    -------
    StageResult : the refine artifact, with `RefineMetrics` (errors in the plant's report unit)
    """
    progress = progress or SilentProgress()
    t0 = time.perf_counter()
    if trials < 1:
        raise UserError(f"--trials must be at least 1, got {trials}")
    if trials > MAX_TRIALS:
        raise UserError(f"--trials {trials}: at most {MAX_TRIALS} trials per run (refine again from the result)")
    if not (math.isfinite(damping) and damping >= 0):
        raise UserError(
            f"--damping must be a finite number >= 0 (a relative Levenberg-Marquardt damping), got {damping}"
        )
    if sets < 1:
        raise UserError(f"--sets must be at least 1 (the component sets refined), got {sets}")
    if match not in MATCHES:
        raise UserError(f"--match {match!r}: give one of {', '.join(MATCHES)}")
    if rig is not None and plant_overrides:
        raise UserError("--plant-param changes the simulated plant; a rig is what it is: give one or the other")
    names = task_names(names, "refine")
    task = resolve_task(store, names, recipe=recipe, stage=None if rig is not None else STAGE, allow_refined=False)
    played = with_plant_overrides(task.recipe, plant_overrides or {})
    config = {
        **reference_config(task.reference, names.get("ref_file")),
        "trials": trials,
        "damping": damping,
        "plant": played.plant.model_dump(mode="json"),
        "validation": task.recipe.validation.model_dump(mode="json"),
    }
    if sets > 1:  # one set, matched at its bins, is the refine of every earlier version: its key stays
        config["sets"] = sets
    if match != "input-bins":
        config["match"] = match
    if rig is not None:  # the trials are measurements: the rig and how it logs are what they depend on
        config["rig"] = {**rig.identity(), "periods": rig_periods}
    spec = StageSpec(
        STAGE,
        config,
        {"generator": task.generator.key},
        task.generator.plant,
        task.generator.manifest.get("scale", ""),
        task.recipe.model_dump(mode="json"),
    )
    overrides = plant_overrides or {}
    measure_fn = None
    if rig is not None:
        root = store.root / "rig-runs" / f"refine-{spec.key[:16]}"
        measure_fn = RigTrials(rig, task.recipe, store, root, periods=rig_periods, progress=progress)

    def build(tmp):
        return _refine_into(tmp, task, played, trials, damping, overrides, progress, measure_fn, sets, match)

    return run_stage(store, spec, build, t0)


@dataclass
class Trials:
    """The trials of a refine run: the winning set's bins and best input [input unit, packed features],
    its best trial's record, and every trial's record (each names its set)."""

    bins: list[int]
    best_u: np.ndarray
    best: dict  # the best trial's record
    history: list[dict]
    set_results: list[dict]  # per set refined, in the order played: its bins, J_FF through F, best errors


def physics_trials(played: Recipe):
    """Trials on the physics plant `played`: (trial, u) -> (Y, y over the measured periods, t [s], extra)."""
    spp = played.solver.record_samples_per_period
    t = np.arange(played.validation.measure_periods * spp) / (spp * played.grid.f0_hz)

    def record(trial: int, u: np.ndarray):
        fy, y, faults = measure(played, u[None, :])
        return fy[0], y[0], t, {"faults": {k: int(c[0]) for k, c in faults.items()}}

    return record


def rig_trials(trials: RigTrials):
    """Trials on a rig: (trial, u) -> (Y, y averaged over the logged periods, t [s], the rig's account)."""

    def record(trial: int, u: np.ndarray):
        r = trials(trial, u)
        extra = {"rig_seconds": r.rig_seconds, "import": r.import_key, "recorded_before": r.replayed}
        return r.features, r.y_period, r.t_s, extra

    return record


def refine_trials(
    task: Task,
    played: Recipe,
    gen,
    sur,
    scale: float,
    trials: int,
    damping: float,
    progress,
    measure_fn=None,
    sets: int = 1,
    match: str = "input-bins",
) -> Trials:
    """Refine the polished inputs of the `sets` component sets with the lowest J_FF through F, `trials`
    corrected inputs each, on the plant `played` (damped Gauss-Newton with Broyden updates) or on a rig
    through `measure_fn` (`rig_trials`); the set whose best trial has the lowest max |e| synthesised
    from its measured harmonics wins.

    Which set of ≤ N components tracks best is decided by what lies off the set, and the surrogate ranks
    sets by J_FF only as well as it knows the plant there: refining a few sets on the plant itself
    lets the plant decide.
    """
    ref, h = task.reference, task.recipe.grid.harmonics
    weights = feature_weights(h, task.recipe.generator.bin_weights)
    cand = polish(sur, gen, ref.features[None, :], weights, scale, task.recipe.validation.polish_iterations)
    ranked = cand.ranked(0)
    if sets > len(ranked):
        raise UserError(
            f"--sets {sets}: {ref.name} has {len(ranked)} candidate component set(s) on this grid "
            f"(its own bins plus the others G may use); give --sets {len(ranked)} or fewer"
        )
    measure_fn = measure_fn or physics_trials(played)
    count = iter(range(sets * (trials + 1)))  # trial numbers run on across sets: one rig folder each
    progress.start(sets * (trials + 1), f"refine {ref.name}", unit="trial")
    runs = []
    how = (trials, damping, match, weights)
    for i, c in enumerate(ranked[:sets]):
        run = _refine_set(task, sur, gen, scale, cand.u[c], cand.sets[c], how, measure_fn, count, progress)
        for rec in run.history:
            rec["set"] = i
        runs.append((run, float(cand.j_ff[c])))
    progress.stop()
    # judged on the error the measured harmonics give: a rig's noise averages out of them, while the max
    # over a noisy record's samples is mostly the noise (docs/results/eha/refine_rig.json)
    win, _ = min(runs, key=lambda r: r[0].best["max_abs_error_from_harmonics"])  # the first set on a tie
    keep = ("max_abs_error", "max_abs_error_from_harmonics", "max_error_at_input_bins")
    summary = [{"bins": run.bins, "j_ff": j_ff, **{k: run.best[k] for k in keep}} for run, j_ff in runs]
    history = [rec for run, _ in runs for rec in run.history]
    return Trials(win.bins, win.best_u, win.best, history, summary)


def _refine_set(task: Task, sur, gen, scale, u, bins, how, measure_fn, count, progress) -> Trials:
    """`trials` corrections of input u on its component set `bins` (module docstring); `how` is
    (trials, damping, match, J_FF's feature weights)."""
    trials, damping, match, weights = how
    ref, h = task.reference, task.recipe.grid.harmonics
    mask = feature_mask(bins, h).numpy()
    sqrt_w = np.sqrt(weights.numpy())
    rows = mask if match == "input-bins" else np.ones_like(mask)  # the residuals the step drives to zero
    row_w = sqrt_w if match == "grid" else np.ones_like(sqrt_w)  # J_FF's weights where it is the objective
    judged = "max_error_at_input_bins" if match == "input-bins" else "j_ff_measured"

    def record(u):
        trial = next(count)
        fy, y, t, extra = measure_fn(trial, u)
        yr = ref.on_grid(task.recipe.grid, t)
        e_bins = bin_amplitudes(fy - ref.features) * scale
        e_grid = synthesise((fy - ref.features)[None, :], h, len(t))[0]
        return fy, {
            "max_abs_error": float(np.max(np.abs(y - yr)) * scale),
            "max_abs_error_from_harmonics": float(np.max(np.abs(e_grid)) * scale),
            "rms_error": float(np.sqrt(np.mean((y - yr) ** 2)) * scale),
            "max_error_at_input_bins": float(max(e_bins[k] for k in bins)),
            "j_ff_measured": float(np.mean((sqrt_w * (fy - ref.features) * scale) ** 2)),
            "error_per_bin": e_bins.tolist(),
            "input_bins": list(bins),
            "trial": trial,
            **extra,
        }

    def jac(u):
        J = jacrev(lambda x: sur(x[None, :])[0])(torch.as_tensor(u)).detach().numpy()
        return J[np.ix_(rows, mask)] * row_w[rows, None]

    fy, rec = record(u)
    history = [dict(rec, u_features=u.tolist(), step=0.0)]
    progress.advance(1, max_e=rec["max_abs_error"])
    best_u, best_fy, best = u, fy, rec
    step_scale = 1.0
    J = jac(best_u)  # the surrogate's Jacobian at the start ...
    for _ in range(trials):
        e = ((ref.features - best_fy) * row_w)[rows]
        JtJ = J.T @ J
        d = np.linalg.solve(JtJ + damping * np.diag(np.diag(JtJ)) + 1e-15 * np.eye(len(JtJ)), J.T @ e)
        radius = 0.5 * max(float(np.linalg.norm(best_u[mask])), 1e-12)  # trust region: half the input
        if np.linalg.norm(d) > radius:
            d *= radius / np.linalg.norm(d)
        cand = best_u.copy()
        cand[mask] += step_scale * d
        with torch.no_grad():
            cand = gen.constraint.clip(torch.as_tensor(cand[None, :]))[0].numpy() * mask
        fy, rec = record(cand)
        du, dy = (cand - best_u)[mask], ((fy - best_fy) * row_w)[rows]
        if float(du @ du) > 0:  # ... corrected by what the plant did (Broyden's secant update)
            J = J + np.outer(dy - J @ du, du) / float(du @ du)
        improved = rec[judged] < best[judged]
        history.append(dict(rec, u_features=cand.tolist(), step=step_scale, kept=improved))
        progress.advance(1, max_e=rec["max_abs_error"])
        if improved:
            best_u, best_fy, best = cand, fy, rec
            step_scale = min(1.0, step_scale * 2)
        else:  # a worse trial: shorter step, and start the Jacobian afresh from the surrogate
            step_scale *= 0.5
            J = jac(best_u)
    return Trials(list(bins), best_u, best, history, [])


def _refine_into(
    tmp,
    task: Task,
    played: Recipe,
    trials: int,
    damping: float,
    overrides,
    progress,
    rig: RigTrials | None = None,
    sets: int = 1,
    match: str = "input-bins",
) -> RefineMetrics:
    gen, _ = load_generator(task.generator.file("model.pt"))
    sur, sp = load_surrogate(task.surrogate.file("model.pt"))
    scale, unit = float(sp["display_scale"]), sp["display_unit"]
    measure_fn = rig_trials(rig) if rig is not None else None
    run = refine_trials(task, played, gen, sur, scale, trials, damping, progress, measure_fn, sets, match)
    first, best = run.history[0], run.best
    metrics = RefineMetrics(
        reference=task.reference.name,
        unit=unit,
        trials=trials,
        input_bins=run.bins,
        initial_max_abs_error=first["max_abs_error"],
        initial_max_error_at_input_bins=first["max_error_at_input_bins"],
        initial_max_abs_error_from_harmonics=first["max_abs_error_from_harmonics"],
        max_abs_error=best["max_abs_error"],
        max_abs_error_from_harmonics=best["max_abs_error_from_harmonics"],
        rms_error=best["rms_error"],
        max_error_at_input_bins=best["max_error_at_input_bins"],
        plant_overrides=overrides,
        rig_seconds=None if rig is None else rig.rig_seconds,
        adapter=None if rig is None else rig.adapter.name,
        sets=run.set_results if sets > 1 else None,
        match=match,
        initial_j_ff_measured=first["j_ff_measured"],
        j_ff_measured=best["j_ff_measured"],
    )
    (tmp / "figures").mkdir(parents=True)
    (tmp / "report.json").write_text(
        json.dumps(
            {"metrics": metrics.model_dump(mode="json"), "history": run.history, "u_features": run.best_u.tolist()},
            indent=2,
        )
    )
    input_unit = build_plant(played.plant).input_unit
    _write_outputs(tmp, played, run.best_u, run.history, unit, task.reference.name, input_unit)
    return metrics


def _write_outputs(
    tmp, recipe: Recipe, u: np.ndarray, history: list[dict], unit: str, name: str, input_unit: str
) -> None:
    spp = recipe.solver.record_samples_per_period
    wave = synthesise(u[None, :], recipe.grid.harmonics, spp)[0]
    with open(tmp / "u.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "u"])
        for i, x in enumerate(wave):
            w.writerow([f"{i * recipe.grid.period_s / spp:.9g}", f"{x:.12g}"])
    g = zarr.open_group(str(tmp / "input.zarr"), mode="w")
    g.create_array("u_features", data=u, dimension_names=("feature",)).attrs["unit"] = input_unit
    label_coordinates(g, recipe.grid.f0_hz)
    g.attrs.update(unit=input_unit, packing="[DC, Re1, Im1, ..., ReH, ImH]")
    from matplotlib.ticker import MaxNLocator

    from ..report import figure, legend_outside, plain_log_axis, plain_pyplot, save

    plt = plain_pyplot()
    fig, ax = figure(plt, 1, 1, (8.5, 4))
    # on a rig the time-domain max is mostly the logger's noise: its harmonics' max |e| goes beside it
    shown = [("max_abs_error", "o-", "max |e| (time domain)")]
    if any("rig_seconds" in h for h in history):
        shown.append(("max_abs_error_from_harmonics", "^-.", "max |e| from the measured harmonics"))
    shown.append(("max_error_at_input_bins", "s--", "max |E_k| at the input's bins"))
    errors = [[h[k] for h in history] for k, _, _ in shown]
    played_sets = sorted({h.get("set", 0) for h in history})
    for i in played_sets:
        mine = [h for h in history if h.get("set", 0) == i]
        tr = [h["trial"] for h in mine]
        bins = f" (bins {', '.join(map(str, mine[0]['input_bins']))})" if len(played_sets) > 1 else ""
        color = None
        for key, style, label in shown:
            line = ax.plot(tr, [h[key] for h in mine], style, color=color, label=label + bins)[0]
            color = line.get_color() if bins else None  # several sets: one colour per set
    plain_log_axis(ax, np.array(errors))
    ax.set(xlabel="trial", ylabel=f"error [{unit}]", title=f"refine: {name}")
    ax.grid(True, which="both", alpha=0.3)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # trials are whole numbers
    legend_outside(ax)
    save(plt, fig, tmp / "figures" / "refine.png")
    plt.close(fig)
