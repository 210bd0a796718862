"""refine on a noisy rig: what the logger's noise makes of a trial's figures, the learning gain that
averages it over the trials, which trial is kept and which is returned (`harmonicff.pipeline.refine`)."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from harmonicff.modelio import load_generator, load_surrogate
from harmonicff.objective import feature_weights, j_ff
from harmonicff.pipeline import refine as R
from harmonicff.pipeline.task import resolve_task, task_names
from harmonicff.progress import SilentProgress
from harmonicff.recipes import load_recipe

from .conftest import PLANTS


@pytest.mark.parametrize("plant", PLANTS)
def test_a_trials_j_ff_noise_and_standard_error_are_the_mean_and_spread_of_j_ff_over_noisy_measurements(plant):
    """J_FF measured at a residual r plus Gaussian noise of standard errors se, over 200 000 draws: its mean
    is J_FF(r) + j_ff_noise (to 1 %) and its standard deviation j_ff_se (to 3 %), on the plant's own grid,
    bin weights and report scale."""
    rec, _ = load_recipe(plant, "quick")
    h, scale = rec.grid.harmonics, {"friction": 180 / np.pi, "eha": 1e3}[plant]
    w = feature_weights(h, rec.generator.bin_weights).numpy()
    rng = np.random.default_rng(3)
    n = 2 * h + 1
    se = rng.uniform(0.5, 2.0, n) * 1e-4
    r = rng.normal(0, 3e-4, n)
    f = R.noise_figures(r, se, w, scale)
    draws = r + se * rng.normal(size=(200_000, n))
    j = np.sum(w * draws**2, axis=1) / n * scale**2
    assert j.mean() - np.sum(w * r**2) / n * scale**2 == pytest.approx(f["j_ff_noise"], rel=0.01)
    assert j.std() == pytest.approx(f["j_ff_se"], rel=0.03)


def test_the_signal_share_of_a_step_is_one_less_its_noises_mean_square_over_its_own():
    """For a step d = P e computed from a residual with noise of standard errors se, E|P n|^2 over 100 000
    draws of that noise is what signal_share takes off |d|^2 (to 1 %); a step with no noise is all signal,
    one made of noise alone has little (its mean share under 0.2, clipped at 0)."""
    rng = np.random.default_rng(5)
    p, se = rng.normal(size=(4, 9)), rng.uniform(0.5, 2.0, 9)
    d = p @ rng.normal(0, 10, 9)
    noise = np.mean(np.sum((p @ (se[:, None] * rng.normal(size=(9, 100_000)))) ** 2, axis=0))
    assert R.signal_share(p, d, se) == pytest.approx(1 - noise / (d @ d), rel=0.01)
    assert R.signal_share(p, d, np.zeros(9)) == 1.0
    shares = [R.signal_share(p, p @ (se * rng.normal(size=9)), se) for _ in range(2000)]
    assert min(shares) == 0.0 and np.mean(shares) < 0.2


def test_the_learning_gain_makes_the_steps_from_the_first_noise_dominated_one_on_a_running_mean():
    """Until a step's signal share falls under NOISE_DOMINATED a step takes its share; from that step on the
    m-th takes 1/(m+1) whatever its share: the input after m of them (each stepping toward a noisy target
    t_i) is the mean of the input before them and the m targets, to rounding."""
    assert R.learning_gain(0.8, 0) == 0.8 and R.learning_gain(0.3, 0) == 0.3
    assert R.learning_gain(0.3, 1) == 0.5 and R.learning_gain(0.9, 9) == 0.1
    rng = np.random.default_rng(7)
    u0, targets = 1.5, rng.normal(0, 1, 20)
    u = u0
    for m, t in enumerate(targets, start=1):
        u += R.learning_gain(rng.uniform(0, 1), m) * (t - u)
    assert u == pytest.approx(np.mean([u0, *targets]), abs=1e-12)


def _rig_record(j, se, tracking, tracking_se, trial):
    return {
        "j_ff_measured": j,
        "j_ff_se": se,
        "noise_at_input_bins": 0.01,
        "max_error_at_input_bins": 0.05,
        R.TRACKING: tracking,
        R.TRACKING_SE: tracking_se,
        "trial": trial,
    }


def test_a_rig_trial_within_the_noise_of_the_best_is_kept_and_the_returned_one_is_not_a_lucky_measurement():
    """kept_over: on the plant (no noise figures) a trial replaces the best only if its J_FF is lower; on a
    rig one worse by 1.9 standard errors of the difference replaces it, by 2.1 not. returned_trial: the
    lower of the start and the last kept one, unless another trial's tracking is lower than that by more
    than KEEP_WITHIN_SE standard errors of the difference; on the plant the lowest of all."""
    plant_a, plant_b = {"j_ff_measured": 1.0}, {"j_ff_measured": 1.0 + 1e-12}
    assert not R.kept_over(plant_b, plant_a, "j_ff_measured", "grid")
    assert R.kept_over(plant_a, plant_b, "j_ff_measured", "grid")
    best = _rig_record(1.0, 0.3, 0.09, 0.004, 0)
    diff = np.hypot(0.3, 0.4)
    assert R.kept_over(_rig_record(1.0 + 1.9 * diff, 0.4, 0.05, 0.004, 1), best, "j_ff_measured", "grid")
    assert not R.kept_over(_rig_record(1.0 + 2.1 * diff, 0.4, 0.05, 0.004, 1), best, "j_ff_measured", "grid")
    start, current = best, _rig_record(1.0, 0.3, 0.050, 0.003, 5)
    lucky = _rig_record(1.0, 0.3, 0.050 - 1.9 * np.hypot(0.003, 0.004), 0.004, 2)
    assert R.returned_trial([start, lucky, current], current, "grid") is current
    clearly = _rig_record(1.0, 0.3, 0.050 - 2.1 * np.hypot(0.003, 0.004), 0.004, 2)
    assert R.returned_trial([start, clearly, current], current, "grid") is clearly
    at_its_limit = _rig_record(1.0, 0.3, 0.045, 0.004, 0)  # the start lower than the trials' average
    assert R.returned_trial([at_its_limit, lucky, current], current, "grid") is at_its_limit
    on_plant = [{R.TRACKING: 0.3, "trial": 0}, {R.TRACKING: 0.2, "trial": 1}, {R.TRACKING: 0.25, "trial": 2}]
    assert R.returned_trial(on_plant, on_plant[2], "grid") is on_plant[1]


def test_a_start_and_a_last_trial_the_record_cannot_tell_apart_are_told_apart_by_their_measured_j_ff():
    """returned_trial: a start and a last kept trial whose tracking differs by 1.9 standard errors of the
    difference: the one with the lower measured J_FF (the start on equal J_FF); by 2.1: the lower tracking,
    whatever the J_FF; a third trial lower than the J_FF's pick by more than 2 standard errors still wins;
    on the plant (no noise) J_FF does not enter."""
    se = np.hypot(0.003, 0.004)
    start = _rig_record(1.0, 0.01, 0.050, 0.004, 0)
    near = _rig_record(0.8, 0.01, 0.050 + 1.9 * se, 0.003, 5)  # a higher peak within the noise, lower J_FF
    assert R.returned_trial([start, near], near, "grid") is near
    assert R.returned_trial([start, dict(near, j_ff_measured=1.0)], dict(near, j_ff_measured=1.0), "grid") is start
    far = _rig_record(0.8, 0.01, 0.050 + 2.1 * se, 0.003, 5)
    assert R.returned_trial([start, far], far, "grid") is start
    lower_start = dict(start, **{R.TRACKING: 0.050 + 1.9 * se - 0.0001, "j_ff_measured": 0.7})
    assert R.returned_trial([lower_start, near], near, "grid") is lower_start  # its J_FF is lower too
    clearly = _rig_record(1.2, 0.01, 0.050 - 2.1 * np.hypot(0.004, 0.003), 0.003, 3)  # under the start too
    assert R.returned_trial([start, clearly, near], near, "grid") is clearly
    # "input-bins" keeps and returns by the error at the input's bins: J_FF does not enter
    a = dict(start, max_error_at_input_bins=0.050, noise_at_input_bins=0.004)
    b = dict(near, max_error_at_input_bins=0.050 + 1.9 * se, noise_at_input_bins=0.003)
    assert R.returned_trial([a, b], b, "input-bins") is a
    on_plant = [
        {R.TRACKING: 0.3, "j_ff_measured": 2.0, "trial": 0},
        {R.TRACKING: 0.31, "j_ff_measured": 1.0, "trial": 1},
    ]
    assert R.returned_trial(on_plant, on_plant[1], "grid") is on_plant[0]


_FIGURE = st.floats(1e-3, 1.0)
_TRIAL = st.tuples(_FIGURE, st.floats(1e-4, 0.1), _FIGURE, st.floats(1e-4, 0.1))  # J_FF, its se, tracking, its se


@given(trials=st.lists(_TRIAL, min_size=2, max_size=12), current=st.integers(0, 11), octaves=st.integers(-10, 10))
def test_the_returned_trial_is_the_start_the_current_or_one_clearly_lower_and_no_unit_changes_it(
    trials, current, octaves
):
    """returned_trial over random rig histories: what it returns is the start, the current input, or the
    lowest in tracking of all, lower than the start or the current one by more than KEEP_WITHIN_SE
    standard errors of the difference; it is never higher in tracking than the lower of start and current
    by more than KEEP_WITHIN_SE standard errors of their difference; and the same trial is returned with
    every figure in another unit (tracking scaled by c, J_FF by c^2; c a power of 2, so that the scaled
    figures are exact and a comparison on the noise's edge cannot round the other way)."""
    history = [_rig_record(j, jse, tr, trse, i) for i, (j, jse, tr, trse) in enumerate(trials)]
    cur = history[current % len(history)]
    got = R.returned_trial(history, cur, "grid")
    start, k, s, w = history[0], R.TRACKING, R.TRACKING_SE, R.KEEP_WITHIN_SE
    if got is not start and got is not cur:
        assert got[k] == min(h[k] for h in history)
        assert any(got[k] < a[k] - w * math.hypot(got[s], a[s]) for a in (start, cur))
    low = min(start[k], cur[k])
    assert got[k] <= low + w * math.hypot(start[s], cur[s]) + 1e-12
    scale = 2.0**octaves
    scaled = [
        dict(
            h,
            j_ff_measured=h["j_ff_measured"] * scale**2,
            j_ff_se=h["j_ff_se"] * scale**2,
            **{k: h[k] * scale, s: h[s] * scale},
        )
        for h in history
    ]
    assert R.returned_trial(scaled, scaled[cur["trial"]], "grid")["trial"] == got["trial"]


def test_broydens_update_from_a_rig_trial_is_weighted_by_the_changes_signal_share():
    """change_share: 1 - sum se^2 / |dy|^2 of a measured change dy with row standard errors se, at least 0
    (a change the size of its noise carries none); on the plant (no se) 1."""
    se = np.full(4, 0.1)
    assert R.change_share(np.array([0.4, 0, 0, 0]), se) == pytest.approx(1 - 0.04 / 0.16, rel=1e-12)
    assert R.change_share(np.array([0.1, 0.1, 0, 0]), se) == 0.0
    assert R.change_share(np.array([1e-30, 0, 0, 0]), None) == 1.0


def _noisy_refines(store, ref, sigma, seeds, rules_on=True, trials=12):
    """refine_trials on the quick friction plant, each trial's measured features carrying Gaussian noise of
    standard error `sigma` [SI] (and so reported), one run per seed: each returned input's J_FF on the plant
    without noise [report unit^2], and one measurement's own J_FF noise (`noise_figures`)."""
    names = task_names({"ref_name": ref}, "refine")
    task = resolve_task(store, names, recipe=None, stage="refine", allow_refined=False)
    gen, _ = load_generator(task.generator.file("model.pt"))
    sur, sp = load_surrogate(task.surrogate.file("model.pt"))
    scale = float(sp["display_scale"])
    w = feature_weights(task.recipe.grid.harmonics, task.recipe.generator.bin_weights)
    plant = R.physics_trials(task.recipe, task.reference.features)
    n = len(task.reference.features)
    returned = []
    for seed in seeds:
        rng, true = np.random.default_rng(seed), {}

        def measure(trial, u, rng=rng, true=true):
            fy, y, t, extra = plant(trial, u)
            true[trial] = float(j_ff(torch.as_tensor(task.reference.features), torch.as_tensor(fy), w)) * scale**2
            noisy, se = fy + rng.normal(0, sigma, n), np.full(n, sigma)
            spectrum, spectrum_se = np.concatenate([noisy, np.zeros(4)]), np.full(n + 4, sigma)
            return noisy, y, t, dict(extra, features_se=se, spectrum=spectrum, spectrum_se=spectrum_se)

        out = R.refine_trials(
            task, task.recipe, gen, sur, scale, R.Correction(trials, 1e-3, 1, "grid"), SilentProgress(), measure
        )
        returned.append(true[out.best["trial"]])
    one = R.noise_figures(np.zeros(n), np.full(n, sigma), w.numpy(), scale)["j_ff_noise"]
    return np.array(returned), one


@pytest.mark.slow  # 12 refines of 13 trials on the quick friction plant: ~70 s
def test_refine_on_a_noisy_rig_returns_inputs_better_than_one_measurement_resolves(quick_runs, monkeypatch):
    """Noise of 2e-4 rad (0.011 deg) on each measured feature, six seeds, 12 trials: every returned input's
    J_FF on the plant (this reference can be tracked exactly on the quick grid) is under half the J_FF one
    measurement's noise adds, since the learning gain averages the measurements. With the rules off (every
    trial judged as if noise-free, full steps, every change taken into the Jacobian) at least one seed
    returns an input over that: the best so far caught on a lucky measurement and the steps halved to
    nothing after it."""
    st, _, _ = quick_runs["friction"]
    seeds = range(6)
    on, one = _noisy_refines(st, "sin10deg", 2e-4, seeds)
    assert np.all(on < 0.5 * one), (on, one)
    monkeypatch.setattr(R, "KEEP_WITHIN_SE", 0.0)
    monkeypatch.setattr(R, "learning_gain", lambda share, averaged: 1.0)
    monkeypatch.setattr(R, "change_share", lambda dy, se: 1.0)
    off, _ = _noisy_refines(st, "sin10deg", 2e-4, seeds)
    assert np.any(off > 0.5 * one), (off, one)
    assert np.median(on) < np.median(off)


@pytest.mark.parametrize("plant", PLANTS)
def test_a_rig_trial_is_settled_to_the_share_of_the_tolerance_it_asks_the_rig_for(
    quick_runs, tmp_path, plant, monkeypatch
):
    """A refine trial's export asks the rig to settle to SETTLE_SHARE of the solver's settle_tol (its
    excitation.json's recipe), and the virtual rig, played back to back without noise, records the steady
    state the physics model reaches (at a tolerance 10 000 x tighter) to within it: the synthesised max
    |difference| is under 3 x that tolerance (the geometric tail of a period-to-period change), and a
    trial that asked for the solver's own tolerance is more than 5 x farther off."""
    from harmonicff.adapters import virtual_adapter
    from harmonicff.pipeline import rig_trial
    from harmonicff.polish import polish
    from harmonicff.rigfiles import read_excitation
    from harmonicff.spectral import analyse, synthesise
    from harmonicff.virtual_rig import steady_state

    st, rec, _ = quick_runs[plant]
    names = task_names({"ref_name": {"friction": "sin10deg", "eha": "twoharm"}[plant]}, "refine")
    task = resolve_task(st, names, recipe=None, stage="refine", allow_refined=False)
    gen, _ = load_generator(task.generator.file("model.pt"))
    sur, _ = load_surrogate(task.surrogate.file("model.pt"))
    w = feature_weights(rec.grid.harmonics, rec.generator.bin_weights)
    cand = polish(sur, gen, task.reference.features[None, :], w, 1.0, rec.validation.polish_iterations)
    u = cand.u[cand.ranked(0)[0]]  # validate's input: what a refine's first trial plays
    tighter = rec.model_copy(
        update={"solver": rec.solver.model_copy(update={"settle_tol": rec.solver.settle_tol / 1e4})}
    )
    steady = steady_state(tighter, u[None, :], rec.solver.record_samples_per_period, None)
    assert steady.converged.all()
    exact = analyse(steady.y_period, rec.grid.harmonics, 1)
    off, asked = {}, rec.solver.settle_tol * rig_trial.SETTLE_SHARE
    for share in (rig_trial.SETTLE_SHARE, 1.0):
        monkeypatch.setattr(rig_trial, "SETTLE_SHARE", share)
        trials = rig_trial.RigTrials(virtual_adapter(snr_db=None), rec, st, tmp_path / f"share{share:g}", periods=4)
        t = trials(0, u)
        meta = read_excitation(tmp_path / f"share{share:g}" / "trial_000")
        assert meta["recipe"]["solver"]["settle_tol"] == pytest.approx(rec.solver.settle_tol * share, rel=1e-12)
        off[share] = float(np.max(np.abs(synthesise((t.features - exact[0])[None, :], rec.grid.harmonics, 256))))
    assert off[min(off)] < 3 * asked, (off, asked)
    assert off[1.0] > 5 * off[min(off)], (off, asked)
