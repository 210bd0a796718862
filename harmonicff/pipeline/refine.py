"""refine: frequency-domain iterative learning control with the learned surrogate's Jacobian.

Start from the validated input for a reference (G, polished through F), then per trial: play the input on
the plant to steady state, measure the output spectrum at the grid bins, and correct the input's
coefficients (on its own bins, inside the envelope) with a damped Gauss-Newton step

    dU = (J^T J + lam diag(J^T J))^-1 J^T (Y_r - Y_measured)     J = dF/dU at the current input,

over the residuals at every bin of the grid, weighted as J_FF weights them (`match="grid"`, the default:
the least squares the grid's limits are defined by), or at the input's own bins only
(`match="input-bins"`: as many equations as unknowns, so their error can go to zero while the bins
outside the input's set fall where they do). J starts as the surrogate's Jacobian and is corrected after
every trial by Broyden's secant update with the measured change (dU -> dY), so an inexact surrogate
slows the first steps only (on a rig, weighted by the share of the change that is not the measurements'
noise, `change_share`). A trial that makes the error worse (J_FF measured, or the error at the
input's bins) is not kept: the next one halves the step from the best input so far and restarts J from
the surrogate there. No step is longer than half the current input (a trust region).

On a rig every measured figure carries the logger's noise, and near the grid's limit the residual is
mostly that noise. These rules keep the trials from chasing it (on the plant, where nothing is noise,
they leave the trials as they were): a trial is kept unless it is worse by more than `KEEP_WITHIN_SE`
standard errors of the difference (a lucky low measurement otherwise rejects every trial after it and
halves the step to nothing), and a step is shortened to the share of it that is not the measurement's
noise, and from the first step the noise dominates on to 1/(m+1) at the m-th (`learning_gain`): the
learning gain below 1 with which iterative learning control averages the measurements' noise over the
trials instead of passing each on to the next input.

What refine returns is the trial that tracks best: with `match="grid"`, the one with the lowest max |e|
of all played (the measure the grid's limit is given in), not the last one J_FF kept, since a lower J_FF
can leave a higher peak; with "input-bins", the lowest error at the input's bins. On the plant max |e| is
the time-domain one; on a rig, whose logger noise makes the max over a record's samples mostly the
noise, it is synthesised from the measured harmonics the record resolves: the grid's, and those above it
that stand out of their own noise (`spectral.resolved_peak`), where a plant's content off the grid shows.
On a rig the lowest is returned only where it is lower than the lower of the start and the last trial
kept by more than the noise of the two figures (`returned_trial`): within it, the lowest of many is the
luckiest measurement, while the last one kept is the trials' running average. Where the start and the
last one kept are themselves within that noise of each other, the one with the lower measured J_FF is
the anchor: a peak is one bin's draw, J_FF averages every bin's noise.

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
from ..feedforward import csv_column
from ..modelio import load_generator, load_surrogate
from ..objective import feature_weights, j_ff
from ..plants import build_plant
from ..playback import play_to_steady
from ..polish import feature_mask, polish
from ..progress import ProgressSink, SilentProgress
from ..recipes import with_plant_overrides
from ..report import figure, legend_outside, plain_log_axis, plain_pyplot, save
from ..results import REFINE_MATCHES, RefineMetrics
from ..schemas import Recipe
from ..spectral import analyse, bin_amplitudes, resolved_peak, synthesise
from ..store import Store
from ..zarrio import label_coordinates
from .common import holds_store
from .lifecycle import StageResult, StageSpec, run_stage
from .rig_trial import DEFAULT_PERIODS, RigTrials, trial_recipe
from .task import Task, TaskNames, input_limit_config, resolve_task, task_names

MAX_TRIALS = 1000
STAGE = "refine"
NOISE_FLOOR = 2.0  # a rig trial's error at its bins within this many standard errors of its noise: a warning
TRACKING = "max_abs_error_resolved"  # a trial record's tracking: what the result and the set are picked by
TRACKING_SE = "max_abs_error_resolved_se"  # its standard error, on a rig
KEEP_WITHIN_SE = 2.0  # a rig trial worse by less than this many standard errors of the difference: kept
NOISE_DOMINATED = 0.5  # a rig step whose signal share is under this is mostly the noise (`learning_gain`)


def returned_by(match: str) -> str:
    """The trial record's figure whose lowest value refine returns for `match` (module docstring)."""
    return "max_error_at_input_bins" if match == "input-bins" else TRACKING


def judged_by(match: str) -> str:
    """The trial record's figure a trial is kept by for `match` (`kept_over`): the error at the input's
    bins with "input-bins", else J_FF measured."""
    return "max_error_at_input_bins" if match == "input-bins" else "j_ff_measured"


def measure(recipe: Recipe, u: np.ndarray, references: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Play inputs (B, F) to steady state (with `references` (B, F) [SI], to the accuracy validate measures
    their max |e| to: `play_to_steady`); return measured output features (B, F), y over the measured window."""
    v = recipe.validation
    spp = recipe.solver.record_samples_per_period
    p = play_to_steady(recipe, u, references)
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
    rig_periods: int | None = None,
    sets: int = 1,
    match: str = "grid",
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
    rig_periods : periods the rig logs per trial (>= 2; default `rig_trial.DEFAULT_PERIODS`, 4); only with
        `rig` [-]
    sets : refine this many component sets, those with the lowest J_FF through F, `trials` each, and
        keep the one whose result tracks best (the lowest max |e|, on a rig over the harmonics it
        resolves) [-]
    match : what the trials drive down: "grid" (default), the J_FF measured on the plant (weighted least
        squares over every bin of the grid, `generator.bin_weights`), returning the trial with the lowest
        max |e|, or "input-bins", the error at the input's own bins (as many equations as unknowns, so it
        can reach zero; the rest of the grid is left as it falls), returning the trial with the lowest
        error there
    **names : the task (`TaskNames`): `ref_name` or `ref_file`, and `from_key` (the generator whose
        polished input the trials start from; default the newest) or `plant`

    Returns
    -------
    StageResult : the refine artifact, with `RefineMetrics` (errors in the plant's report unit)
    """
    progress = progress or SilentProgress()
    t0 = time.perf_counter()
    how = Correction(trials, damping, sets, match)
    if rig is not None and plant_overrides:
        raise UserError("--plant-param changes the simulated plant; a rig is what it is: give one or the other")
    if rig is None and rig_periods is not None:
        raise UserError("--rig-periods sets how many periods a rig logs per trial: give --rig too, or leave it out")
    rig_periods = DEFAULT_PERIODS if rig_periods is None else rig_periods
    names = task_names(names, "refine")
    task = resolve_task(store, names, recipe=recipe, stage=None if rig is not None else STAGE, allow_refined=False)
    played = with_plant_overrides(task.recipe, plant_overrides or {})
    config = {
        **task.reference_config,
        **how.config(),
        "plant": played.plant.model_dump(mode="json"),
        "validation": task.recipe.validation.model_dump(mode="json"),
    }
    if rig is not None:  # the trials are measurements: the rig and how it logs are what they depend on
        settle_tol = trial_recipe(task.recipe).solver.settle_tol  # what each trial asks the rig to settle to
        config["rig"] = {**rig.identity(), "periods": rig_periods, "settle_tol": settle_tol}
    config |= input_limit_config(task.recipe)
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
        return _refine_into(tmp, task, played, how, overrides, progress, measure_fn)

    return run_stage(store, spec, build, t0)


@dataclass(frozen=True)
class Correction:
    """How refine corrects an input: `trials` corrected inputs per component set after the first, the
    relative Levenberg-Marquardt `damping`, how many `sets` are refined, and what the trials `match`
    ("input-bins" or "grid", `run_refine`). Constructing one checks every value (UserError)."""

    trials: int = 5
    damping: float = 1e-3
    sets: int = 1
    match: str = "grid"

    def __post_init__(self):
        if self.trials < 1:
            raise UserError(f"--trials must be at least 1, got {self.trials}")
        if self.trials > MAX_TRIALS:
            raise UserError(
                f"--trials {self.trials}: at most {MAX_TRIALS} trials per run (refine again from the result)"
            )
        if not (math.isfinite(self.damping) and self.damping >= 0):
            raise UserError(
                f"--damping must be a finite number >= 0 (a relative Levenberg-Marquardt damping), got {self.damping}"
            )
        if self.sets < 1:
            raise UserError(f"--sets must be at least 1 (the component sets refined), got {self.sets}")
        if self.match not in REFINE_MATCHES:
            raise UserError(f"--match {self.match!r}: give one of {', '.join(REFINE_MATCHES)}")

    def config(self) -> dict:
        """What the key records: one set matched at its bins is the refine of every version before --sets
        and --match, so `sets` and `match` appear only when they differ from that."""
        extra = {"sets": self.sets} if self.sets > 1 else {}
        if self.match != "input-bins":
            extra["match"] = self.match
        return {"trials": self.trials, "damping": self.damping, **extra}


@dataclass
class Trials:
    """The trials of a refine run: the winning set's bins and the input returned [input unit, packed
    features], the returned trial's record (module docstring), and every trial's record (each names its
    set)."""

    bins: list[int]
    best_u: np.ndarray
    best: dict  # the returned trial's record
    history: list[dict]
    set_results: list[dict]  # per set refined, in the order played: its bins, J_FF through F, best errors


def physics_trials(played: Recipe, reference: np.ndarray):
    """Trials on the physics plant `played` of an input for the `reference` (packed features [SI]):
    (trial, u) -> (Y, y over the measured periods, t [s], extra)."""
    spp = played.solver.record_samples_per_period
    t = np.arange(played.validation.measure_periods * spp) / (spp * played.grid.f0_hz)

    def record(trial: int, u: np.ndarray):
        fy, y, faults = measure(played, u[None, :], reference[None, :])
        return fy[0], y[0], t, {"faults": {k: int(c[0]) for k, c in faults.items()}}

    return record


def rig_trials(trials: RigTrials):
    """Trials on a rig: (trial, u) -> (Y, y averaged over the logged periods, t [s], the rig's account)."""

    def record(trial: int, u: np.ndarray):
        r = trials(trial, u)
        extra = {"rig_seconds": r.rig_seconds, "import": r.import_key, "recorded_before": r.replayed}
        spectrum = {"spectrum": r.spectrum, "spectrum_se": r.spectrum_se}
        return r.features, r.y_period, r.t_s, dict(extra, features_se=r.features_se, **spectrum)

    return record


def rig_tracking(
    spectrum: np.ndarray, spectrum_se: np.ndarray, reference: np.ndarray, samples: int
) -> tuple[float, int, float]:
    """A rig trial's max |e| over the harmonics its record resolves [SI], how many above the grid it
    kept, and the figure's standard error [SI]: the error's spectrum (the record's, `RigTrial.spectrum`,
    less the `reference`'s features on the grid) through `spectral.resolved_peak` with the grid's
    harmonics always kept, over `samples` a period."""
    e = np.array(spectrum, dtype=np.float64)
    e[: len(reference)] -= reference
    return resolved_peak(e, spectrum_se, (len(reference) - 1) // 2, samples)


def noise_figures(residual: np.ndarray, se: np.ndarray, weights: np.ndarray, scale: float) -> dict[str, float]:
    """What the rig's noise makes of a trial's measured J_FF [unit^2]: the share its own noise adds on
    average (`j_ff_noise`, sum_k w_k se_k^2 / n) and the standard error of the figure (`j_ff_se`, to first
    order in the noise and its square: var = sum_k (w_k / n)^2 (4 r_k^2 se_k^2 + 2 se_k^4)), from the
    measured `residual` (reference less measured features) and each feature's standard error `se` [SI]."""
    n = len(residual)
    var = np.sum((weights / n) ** 2 * (4 * residual**2 * se**2 + 2 * se**4))
    return {"j_ff_noise": float(np.sum(weights * se**2) / n) * scale**2, "j_ff_se": float(np.sqrt(var)) * scale**2}


def judged_se(rec: dict, match: str) -> float:
    """The standard error of a trial's judged figure (J_FF measured, or with "input-bins" the error at the
    input's bins) [its unit]; 0 for a trial on the plant."""
    if "noise_at_input_bins" not in rec:
        return 0.0
    return rec["noise_at_input_bins"] if match == "input-bins" else rec["j_ff_se"]


def signal_share(solve: np.ndarray, step: np.ndarray, se_rows: np.ndarray) -> float:
    """What share of a Gauss-Newton step's size is not the noise of the residual it was computed from [-]:
    1 - E|P n|^2 / |d|^2 (at least 0) for the step d = P e, `solve` = P, and noise n of standard errors
    `se_rows` on the residual's rows [its unit]. Only the part of the residual the input's bins can move
    enters the step, so a grid bin the input cannot lower does not pass for signal."""
    return _not_noise(float(np.sum(solve**2 * se_rows[None, :] ** 2)), float(step @ step))


def learning_gain(share: float, averaged: int) -> float:
    """The share of a step refine takes on a rig [-], given the step's `share` of signal (`signal_share`)
    and `averaged`, the steps since the first one the noise dominated (share under NOISE_DOMINATED), this
    one counted (0: none yet): the share itself (a Wiener gain) until then, and from it on 1 / (averaged +
    1), whatever the share: each step then moves the input by its share of the running mean of what the
    noisy measurements ask for (the gain of stochastic iterative learning control). The plant stays what
    it is between trials, so once the residual is the noise it stays the noise, and a share that rises
    again is the noise of its own estimate."""
    return share if averaged == 0 else 1.0 / (averaged + 1)


def change_share(dy: np.ndarray, se_dy: np.ndarray | None) -> float:
    """The share of a measured change `dy` of the residual's rows that is not its noise (`se_dy`, each
    row's standard error [its unit]; None on the plant: 1) [-]: 1 - sum se_dy^2 / |dy|^2, at least 0, the
    weight of Broyden's secant update from it. A change within the noise would write the noise into the
    Jacobian, divided by the step: the shorter the step, the more."""
    return 1.0 if se_dy is None else _not_noise(float(se_dy @ se_dy), float(dy @ dy))


def _not_noise(noise: float, size: float) -> float:
    """1 - noise / size, at least 0 (0 for a size of 0): the share of a squared size that its expected
    noise does not make up [-]."""
    return max(0.0, 1.0 - noise / size) if size > 0 else 0.0


def returned_trial(history: list[dict], current: dict, match: str) -> dict:
    """The trial refine returns of those played (`history`, the first one the start): of the start and
    the `current` input (the last one kept), the one lower in `returned_by(match)`'s figure, unless some
    trial is lower than that by more than KEEP_WITHIN_SE standard errors of the difference, when the
    lowest is returned. On the plant (no noise) that is the lowest of all (the earliest on a tie). On a
    rig, near the grid's limit the trials differ by less than their noise, and the lowest of many is then
    the luckiest measurement rather than the best input; the current input is the trials' running average
    (`learning_gain`), and the start is what the open loop gives (a reference at its limit open loop,
    where refine's steps cannot lower the max |e|, keeps it). Where the start and the current input are
    within KEEP_WITHIN_SE standard errors of each other, the one lower in the figure the trials were kept
    by (`judged_by`) stands for the two (the start on a tie): the peak is one bin's draw of the noise, J_FF
    averages the noise of every bin."""
    key = returned_by(match)
    noise = "noise_at_input_bins" if match == "input-bins" else TRACKING_SE
    start = history[0]
    within = KEEP_WITHIN_SE * math.hypot(start.get(noise, 0.0), current.get(noise, 0.0))
    # where the record cannot tell the two apart by their peaks, the figure they were kept by (docstring)
    tied = within > 0.0 and abs(start[key] - current[key]) <= within
    anchor = min((start, current), key=lambda r: r[judged_by(match) if tied else key])  # the start on a tie
    lowest = min(history, key=lambda r: r[key])  # the earliest on a tie
    se = math.hypot(lowest.get(noise, 0.0), anchor.get(noise, 0.0))
    if se == 0.0 or lowest[key] < anchor[key] - KEEP_WITHIN_SE * se:
        return lowest
    return anchor


def kept_over(rec: dict, best: dict, judged: str, match: str) -> bool:
    """Whether trial `rec` replaces `best`: its judged figure is lower, or higher by less than
    KEEP_WITHIN_SE standard errors of the difference (on the plant: lower)."""
    se = math.hypot(judged_se(rec, match), judged_se(best, match))
    return rec[judged] < best[judged] + KEEP_WITHIN_SE * se


def refine_trials(
    task: Task, played: Recipe, gen, sur, scale: float, how: Correction, progress, measure_fn=None
) -> Trials:
    """Refine the polished inputs of the `how.sets` component sets with the lowest J_FF through F,
    `how.trials` corrected inputs each, on the plant `played` (damped Gauss-Newton with Broyden updates) or on a rig
    through `measure_fn` (`rig_trials`); the set whose returned trial has the lowest max |e| (on a rig
    over the harmonics the record resolves) wins.

    Which set of ≤ N components tracks best is decided by what lies off the set, and the surrogate ranks
    sets by J_FF only as well as it knows the plant there: refining a few sets on the plant itself
    lets the plant decide.
    """
    ref, h = task.reference, task.recipe.grid.harmonics
    weights = feature_weights(h, task.recipe.generator.bin_weights)
    cand = polish(sur, gen, ref.features[None, :], weights, scale, task.recipe.validation.polish_iterations)
    ranked, sets = cand.ranked(0), how.sets
    if sets > len(ranked):
        raise UserError(
            f"--sets {sets}: {ref.name} has {len(ranked)} candidate component set(s) on this grid "
            f"(its own bins plus the others G may use); give --sets {len(ranked)} or fewer"
        )
    measure_fn = measure_fn or physics_trials(played, ref.features)
    count = iter(range(sets * (how.trials + 1)))  # trial numbers run on across sets: one rig folder each
    progress.start(sets * (how.trials + 1), f"refine {ref.name}", unit="trial")
    runs = []
    for i, c in enumerate(ranked[:sets]):
        run = _refine_set(task, (sur, gen, scale), cand.u[c], cand.sets[c], how, weights, measure_fn, count, progress)
        for rec in run.history:
            rec["set"] = i
        runs.append((run, float(cand.j_ff[c])))
    progress.stop()
    # judged on the tracking each set's result gives (on a rig from the harmonics the record resolves: the
    # max over a noisy record's samples is mostly the noise, docs/results/eha/refine_rig.json)
    win, _ = min(runs, key=lambda r: r[0].best[TRACKING])  # the first set on a tie
    keep = ("max_abs_error", "max_abs_error_from_harmonics", TRACKING, "max_error_at_input_bins")
    summary = [{"bins": run.bins, "j_ff": j_ff, **{k: run.best[k] for k in keep}} for run, j_ff in runs]
    history = [rec for run, _ in runs for rec in run.history]
    return Trials(win.bins, win.best_u, win.best, history, summary)


def _refine_set(task: Task, models, u, bins, how: Correction, weights, measure_fn, count, progress) -> Trials:
    """`how.trials` corrections of input u on its component set `bins` (module docstring); `models` is
    (F, G, the report unit's scale), `weights` J_FF's feature weights."""
    sur, gen, scale = models
    trials, damping, match = how.trials, how.damping, how.match
    ref, h = task.reference, task.recipe.grid.harmonics
    mask = feature_mask(bins, h).numpy()
    sqrt_w = np.sqrt(weights.numpy())
    rows = mask if match == "input-bins" else np.ones_like(mask)  # the residuals the step drives to zero
    row_w = sqrt_w if match == "grid" else np.ones_like(sqrt_w)  # J_FF's weights where it is the objective
    judged = judged_by(match)

    def record(u):
        trial = next(count)
        fy, y, t, extra = measure_fn(trial, u)
        yr = ref.on_grid(task.recipe.grid, t)
        e_bins = bin_amplitudes(fy - ref.features) * scale
        e_grid = synthesise((fy - ref.features)[None, :], h, len(t))[0]
        max_e = float(np.max(np.abs(y - yr)) * scale)
        resolved = {TRACKING: max_e}  # on the plant: the time-domain max, noise-free
        se = extra.pop("features_se", None)
        if se is not None:  # a rig's: the noise of each bin's measured amplitude [unit]
            extra |= noise_figures(ref.features - fy, se, weights.numpy(), scale)
            noise = bin_amplitudes(se) * scale
            extra |= {"noise_per_bin": noise.tolist(), "noise_at_input_bins": float(max(noise[k] for k in bins))}
            peak, above, peak_se = rig_tracking(extra.pop("spectrum"), extra.pop("spectrum_se"), ref.features, len(t))
            resolved = {TRACKING: peak * scale, "harmonics_resolved_above_grid": above, TRACKING_SE: peak_se * scale}
        rec = {
            "max_abs_error": max_e,
            "max_abs_error_from_harmonics": float(np.max(np.abs(e_grid)) * scale),
            **resolved,
            "rms_error": float(np.sqrt(np.mean((y - yr) ** 2)) * scale),
            "max_error_at_input_bins": float(max(e_bins[k] for k in bins)),
            "j_ff_measured": float(j_ff(torch.as_tensor(ref.features), torch.as_tensor(fy), weights)) * scale**2,
            "error_per_bin": e_bins.tolist(),
            "input_bins": list(bins),
            "trial": trial,
            **extra,
        }
        return fy, se, rec  # se: each feature's standard error on a rig [SI], None on the plant

    def jac(u):
        J = jacrev(lambda x: sur(x[None, :])[0])(torch.as_tensor(u)).detach().numpy()
        return J[np.ix_(rows, mask)] * row_w[rows, None]

    fy, se, rec = record(u)
    history = [dict(rec, u_features=u.tolist(), step=0.0)]
    progress.advance(1, max_e=rec["max_abs_error"])
    best_u, best_fy, best_se, best = u, fy, se, rec
    step_scale, averaged, current = 1.0, 0, 0  # current: the history's entry of the best input so far
    J = jac(best_u)  # the surrogate's Jacobian at the start ...
    layer = gen.constraint
    for _ in range(trials):
        e = ((ref.features - best_fy) * row_w)[rows]
        JtJ = J.T @ J
        lhs = JtJ + damping * np.diag(np.diag(JtJ)) + 1e-15 * np.eye(len(JtJ))
        d = np.linalg.solve(lhs, J.T @ e)
        gain = 1.0  # on the plant: nothing to average
        if best_se is not None:  # P solved apart from d, so that the plant's steps stay bit for bit
            share = signal_share(np.linalg.solve(lhs, J.T), d, (best_se * row_w)[rows])
            if averaged or share < NOISE_DOMINATED:
                averaged += 1
            gain = learning_gain(share, averaged)
        radius = 0.5 * max(float(np.linalg.norm(best_u[mask])), 1e-12)  # trust region: half the input
        if np.linalg.norm(d) > radius:
            d *= radius / np.linalg.norm(d)
        cand = best_u.copy()
        cand[mask] += step_scale * gain * d
        with torch.no_grad():  # into the envelope, onto the input's bins, then under the actuator limit
            cand = layer.limit_peak(layer.clip(torch.as_tensor(cand[None, :])) * torch.as_tensor(mask))[0].numpy()
        fy, se, rec = record(cand)
        du, dy = (cand - best_u)[mask], ((fy - best_fy) * row_w)[rows]
        se_dy = None if se is None else (np.hypot(best_se, se) * row_w)[rows]  # the change's noise, a rig's
        if float(du @ du) > 0:  # ... corrected by what the plant did (Broyden), by the change's signal share
            J = J + change_share(dy, se_dy) * np.outer(dy - J @ du, du) / float(du @ du)
        improved = kept_over(rec, best, judged, match)
        history.append(dict(rec, u_features=cand.tolist(), step=step_scale * gain, kept=improved))
        progress.advance(1, max_e=rec["max_abs_error"])
        if improved:
            best_u, best_fy, best_se, best = cand, fy, se, rec
            current = len(history) - 1
            step_scale = min(1.0, step_scale * 2)
        else:  # a worse trial: shorter step, and start the Jacobian afresh from the surrogate
            step_scale *= 0.5
            J = jac(best_u)
    result = returned_trial(history, history[current], match)
    return Trials(list(bins), np.asarray(result["u_features"]), result, history, [])


def _refine_into(
    tmp, task: Task, played: Recipe, how: Correction, overrides, progress, rig: RigTrials | None = None
) -> RefineMetrics:
    gen, _ = load_generator(task.generator.file("model.pt"))
    sur, sp = load_surrogate(task.surrogate.file("model.pt"))
    scale, unit = float(sp["display_scale"]), sp["display_unit"]
    measure_fn = rig_trials(rig) if rig is not None else None
    run = refine_trials(task, played, gen, sur, scale, how, progress, measure_fn)
    first, best = run.history[0], run.best
    metrics = RefineMetrics(
        reference=task.reference.name,
        unit=unit,
        trials=how.trials,
        input_bins=run.bins,
        initial_max_abs_error=first["max_abs_error"],
        initial_max_error_at_input_bins=first["max_error_at_input_bins"],
        initial_max_abs_error_from_harmonics=first["max_abs_error_from_harmonics"],
        max_abs_error=best["max_abs_error"],
        max_abs_error_from_harmonics=best["max_abs_error_from_harmonics"],
        initial_max_abs_error_resolved=first[TRACKING],
        max_abs_error_resolved=best[TRACKING],
        result_trial=best["trial"],
        rms_error=best["rms_error"],
        max_error_at_input_bins=best["max_error_at_input_bins"],
        plant_overrides=overrides,
        rig_seconds=None if rig is None else rig.rig_seconds,
        adapter=None if rig is None else rig.adapter.name,
        sets=run.set_results if how.sets > 1 else None,
        match=how.match,
        initial_j_ff_measured=first["j_ff_measured"],
        j_ff_measured=best["j_ff_measured"],
        noise_at_input_bins=best.get("noise_at_input_bins"),
        warnings=[] if rig is None else noise_floor_warnings(best, unit, rig.periods),
    )
    (tmp / "figures").mkdir(parents=True)
    (tmp / "report.json").write_text(
        json.dumps(
            {"metrics": metrics.model_dump(mode="json"), "history": run.history, "u_features": run.best_u.tolist()},
            indent=2,
        )
    )
    input_unit = build_plant(played.plant).input_unit
    _write_outputs(tmp, played, run, unit, task.reference.name, input_unit, how.match)
    return metrics


def noise_floor_warnings(best: dict, unit: str, periods: int) -> list[str]:
    """A warning when the error the best rig trial left at the input's bins is within NOISE_FLOOR times
    the noise of its measurement there (`noise_at_input_bins`, [unit]): the trials then chase the
    logger's noise, and only more logged periods let refine go lower."""
    left, noise = best["max_error_at_input_bins"], best.get("noise_at_input_bins")
    if noise is None or left > NOISE_FLOOR * noise:
        return []
    return [
        f"the error left at the input's bins ({left:.3g} {unit}) is within {NOISE_FLOOR:g}x the rig's "
        f"measurement noise there ({noise:.3g} {unit}, from the spread of the {periods} periods logged per "
        f"trial): the noise, not the model, limits what refine corrects; --rig-periods {4 * periods} "
        f"halves it, at about {4 * periods} periods of rig time a trial"
    ]


def _write_outputs(tmp, recipe: Recipe, run: Trials, unit: str, name: str, input_unit: str, match: str) -> None:
    u, history, returned = run.best_u, run.history, run.best
    spp = recipe.solver.record_samples_per_period
    wave = synthesise(u[None, :], recipe.grid.harmonics, spp)[0]
    with open(tmp / "u.csv", "w", newline="", encoding="utf-8") as fh:
        fh.write(f"t_s,{csv_column('u', input_unit)}\r\n")  # the unit, as export's CSV names it
        w = csv.writer(fh)
        for i, x in enumerate(wave):
            w.writerow([f"{i * recipe.grid.period_s / spp:.9g}", f"{x:.12g}"])
    g = zarr.open_group(str(tmp / "input.zarr"), mode="w")
    g.create_array("u_features", data=u, dimension_names=("feature",)).attrs["unit"] = input_unit
    label_coordinates(g, recipe.grid.f0_hz)
    g.attrs.update(unit=input_unit, packing="[DC, Re1, Im1, ..., ReH, ImH]")
    fig = refine_figure(history, unit, name, match, returned)
    save(plain_pyplot(), fig, tmp / "figures" / "refine.png")
    plain_pyplot().close(fig)


def refine_figure(history: list[dict], unit: str, name: str, match: str, returned: dict | None = None):
    """The refine figure: each trial's errors [unit], a colour per component set when several were
    refined; with `match` "grid" also sqrt(J_FF) measured, the weighted rms the trials lower [unit]; the
    `returned` trial's record (what refine returns) ringed at the figure it was picked by. Returns the
    matplotlib figure (the caller saves and closes it)."""
    from matplotlib.ticker import MaxNLocator

    plt = plain_pyplot()
    fig, ax = figure(plt, 1, 1, (8.5, 4))
    # on a rig the time-domain max is mostly the logger's noise: its harmonics' max |e| goes beside it
    shown = [("max_abs_error", "o-", "max |e| (time domain)")]
    if any("rig_seconds" in h for h in history):
        shown.append(("max_abs_error_from_harmonics", "^-.", "max |e| from the measured harmonics"))
        if all(TRACKING in h for h in history):  # (a report from before it has none)
            shown.append((TRACKING, "v-", "max |e| with the harmonics above the grid the rig resolves"))
    shown.append(("max_error_at_input_bins", "s--", "max |E_k| at the input's bins"))
    if match == "grid":  # what the trials lower, and so which trial is kept
        history = [dict(h, rms_j_ff=math.sqrt(h["j_ff_measured"])) for h in history]
        shown.append(("rms_j_ff", "d:", "sqrt(J_FF) measured (what --match grid lowers)"))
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
    if returned is not None:
        what = "the error at the input's bins" if match == "input-bins" else "the lowest max |e|"
        if any(TRACKING_SE in h for h in history):  # a rig's: `returned_trial`
            what = f"the start or the last kept, unless beaten on {what.removeprefix('the lowest ')} beyond the noise"
        y = returned[returned_by(match)]
        ax.plot([returned["trial"]], [y], "o", ms=13, mfc="none", mec="k", label=f"returned: {what}")
    plain_log_axis(ax, np.array(errors))
    ax.set(xlabel="trial", ylabel=f"error [{unit}]", title=f"refine: {name}")
    ax.grid(True, which="both", alpha=0.3)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # trials are whole numbers
    legend_outside(ax)
    return fig
