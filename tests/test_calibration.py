"""Grey-box calibration of a rough model: the parameters it fits are the plant's own when the recordings
come from that plant (an exact answer the fit must find from 20 % off), and hostile inputs are refused."""

import numpy as np
import pytest

from harmonicff.calibration import calibrate_plant
from harmonicff.errors import UserError
from harmonicff.playback import play
from harmonicff.recipes import load_recipe, with_plant_overrides
from harmonicff.spectral import analyse, averaged_coefficient_variance

ROUGH = {  # the rig-time study's prior: the parameters that matter 20 % off
    "friction": {"a1": 1.2, "a2": 0.8},
    "eha": {"beta": 0.8, "P_s": 1.2, "C_d": 0.8},
}


def recorded(rec, n: int, seed: int = 0, snr_db: float | None = None, rig=None):
    """n multisine inputs inside the recipe's excitation ranges and the steady output spectra of the
    recipe's plant (or of `rig`'s), and each spectrum's noise variance: with `snr_db`, two logged periods
    of the steady state with white noise at that SNR on each (else one period, no noise, variance 0)."""
    rng = np.random.default_rng(seed)
    h = rec.grid.harmonics
    top = rec.excitation.ac_amplitude[1]
    U = np.zeros((n, 2 * h + 1))
    for k in (1, 2, 3):
        amp, ph = rng.uniform(0.2, 1.0, n) * top / k, rng.uniform(0, 2 * np.pi, n)
        U[:, 2 * k - 1], U[:, 2 * k] = amp * np.cos(ph), amp * np.sin(ph)
    spp = rec.solver.record_samples_per_period
    y = play(rig or rec, U, rec.solver.max_settle_periods, spp, until_steady=True).y[:, -spp:]
    if snr_db is None:
        return U, analyse(y, h, 1), np.zeros_like(U)
    logged = np.tile(y, 2) + rng.normal(size=(n, 2 * spp)) * y.std(axis=1, keepdims=True) / 10 ** (snr_db / 20)
    return U, analyse(logged, h, 2), averaged_coefficient_variance(logged, h, 2)


NEAR_FLOOR = 1.2  # a misfit within this factor of the noise floor: what 6 x 13 noisy residuals can show


def noise_ratio(cal, noise_var) -> float:
    """The calibrated misfit over what the recordings' noise alone gives (a campaign's `rms_noise`)."""
    return cal.rms_fitted / float(np.sqrt(np.mean(noise_var)))


@pytest.mark.parametrize("plant", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_the_plants_own_parameters_are_found_from_20_percent_off(plant):
    rec, _ = load_recipe(plant, "quick")
    U, Y, _ = recorded(rec, 6)
    true = {n: float(getattr(rec.plant, n)) for n in ROUGH[plant]}
    start = {n: true[n] * f for n, f in ROUGH[plant].items()}
    cal = calibrate_plant(rec, start, U, Y)
    for n in true:
        assert cal.params[n] == pytest.approx(true[n], rel=0.01), (n, cal.params[n] / true[n])
    assert cal.rms_fitted < cal.rms_start / 20 and cal.start == start and cal.signals == 6
    assert not cal.at_bound and cal.evaluations >= 1 + len(true)


# a parameter the calibration does not fit, off on the rig: a structure the rough model cannot match
MISMATCH = {"friction": {"alpha3": 1.2}, "eha": {"b_p": 3.0}}


@pytest.mark.parametrize(
    ("plant", "mismatch"),
    [
        ("friction", False),
        pytest.param("friction", True, marks=pytest.mark.slow),  # 40-90 s: a fit that cannot reach the floor
        pytest.param("eha", False, marks=pytest.mark.slow),  # 3-6 min each: the EHA plays stiff
        pytest.param("eha", True, marks=pytest.mark.slow),
    ],
)
def test_a_calibrated_misfit_is_at_the_noise_floor_only_where_the_model_is_the_rigs(plant, mismatch):
    """From 30 dB recordings (two logged periods each) of the plant itself, the fitted model's misfit is
    what their noise alone gives, within the sampling error of 6 x 13 residuals (what a campaign's
    calibration line reports as `rms_noise`). Where the rig's plant differs in a parameter the fit does not
    name (`MISMATCH`), the best fit stays well above that floor: the misfit tells a wrong structure."""
    rec, _ = load_recipe(plant, "quick")
    off = MISMATCH[plant] if mismatch else {}
    rig = with_plant_overrides(rec, {n: f * getattr(rec.plant, n) for n, f in off.items()}, "rig")
    U, Y, noise_var = recorded(rec, 6, snr_db=30.0, rig=rig)
    start = {n: float(getattr(rec.plant, n)) * f for n, f in ROUGH[plant].items()}
    cal = calibrate_plant(rec, start, U, Y)
    ratio = noise_ratio(cal, noise_var)
    assert (ratio > 1.3 * NEAR_FLOOR) if mismatch else (0.8 < ratio < NEAR_FLOOR), ratio
    assert not cal.at_bound


@pytest.mark.slow  # 20 s quiet: a calibration that ends at its bound (the default run keeps the friction fit)
def test_a_bound_too_tight_for_the_plant_is_said():
    rec, _ = load_recipe("friction", "quick")
    U, Y, _ = recorded(rec, 3)
    cal = calibrate_plant(rec, {"a1": rec.plant.a1 * 1.5}, U, Y, max_ratio=1.2, max_evaluations=16)
    assert cal.at_bound == ("a1",) and cal.params["a1"] == pytest.approx(rec.plant.a1 * 1.5 / 1.2, rel=1e-9)
    assert cal.evaluations <= 16  # the plays asked for, Jacobians included


@pytest.mark.parametrize(
    ("start", "shape", "message"),
    [
        ({}, (4, 7), "at least one parameter"),
        ({"a1": -1.0}, (4, 7), "parameters > 0"),
        ({"a1": float("nan")}, (4, 7), "parameters > 0"),
        ({"a1": 300.0}, (0, 7), "one shape"),
        ({"no_such": 1.0}, (4, 7), "unknown plant parameter"),
    ],
)
def test_what_cannot_be_calibrated_is_refused(start, shape, message):
    rec, _ = load_recipe("friction", "quick")
    U = np.zeros(shape)
    with pytest.raises(UserError, match=message):
        calibrate_plant(rec, start, U, U.copy())
